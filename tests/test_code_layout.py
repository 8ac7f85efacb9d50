"""The shape of the code: no import cycle among the modules of ``ecu`` and ``plant_hil`` (module-level,
function-level and ``if TYPE_CHECKING:`` imports alike, read with ``ast``: a cycle that only the type checker
follows still ties two modules together), no module longer than 500 lines, no C line over 120 columns."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("ecu", "plant_hil")
MAX_LINES = 500


def _modules() -> dict[str, Path]:
    """Dotted name -> file of every module of the packages (a package is its ``__init__``)."""
    out: dict[str, Path] = {}
    for pkg in PACKAGES:
        for f in sorted((REPO / pkg).rglob("*.py")):
            parts = list(f.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = f
    return out


def _imports(tree: ast.AST, module: str, is_package: bool) -> list[tuple[str, str | None, int]]:
    """(module, imported name or None, line) for every import in the tree at any depth (function bodies and
    ``if TYPE_CHECKING:`` blocks included). Relative imports are made absolute."""
    found: list[tuple[str, str | None, int]] = []

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.Import):
            found.extend((a.name, None, node.lineno) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_package else module.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                pkg = ".".join(base + ([node.module] if node.module else []))
            else:
                pkg = node.module or ""
            found.extend((pkg, a.name, node.lineno) for a in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return found


def import_graph() -> dict[str, dict[str, int]]:
    """module -> {project module it imports: first line}. ``from X import Y`` is an edge to X.Y when that is a
    module of ours, else to X (whose ``__init__`` defines Y)."""
    mods = _modules()
    graph: dict[str, dict[str, int]] = {m: {} for m in mods}
    for mod, path in mods.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        for pkg, name, line in _imports(tree, mod, path.name == "__init__.py"):
            target = f"{pkg}.{name}" if name is not None and f"{pkg}.{name}" in mods else pkg
            if target in mods and target != mod:
                graph[mod].setdefault(target, line)
    return graph


def find_cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """One concrete cycle per strongly connected component of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    sccs: list[list[str]] = []
    counter = [0]

    def strong(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                sccs.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return [_cycle_in(graph, set(c), c[0]) for c in sccs]


def _cycle_in(graph: dict[str, dict[str, int]], comp: set[str], start: str) -> list[str]:
    """A shortest path start -> ... -> start inside the component (breadth first)."""
    prev: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v]):
                if w not in comp:
                    continue
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(prev[path[-1]])
                    return [start] + path[::-1][1:] + [start] if len(path) > 1 else [start, v, start]
                if w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    return [start]


def _describe(graph: dict[str, dict[str, int]], cycle: list[str]) -> str:
    mods = _modules()
    hops = [f"{a} ({mods[a].relative_to(REPO)}:{graph[a][b]})" for a, b in zip(cycle, cycle[1:])]
    return " -> ".join(hops + [cycle[-1]])


def test_the_scanner_sees_function_level_imports_and_cycles():
    src = "import os\n\ndef f():\n    from pkg import b\n"
    assert ("pkg", "b", 4) in _imports(ast.parse(src), "pkg.a", False)
    rel = _imports(ast.parse("from . import b\nfrom .c import d\n"), "pkg.sub.a", False)
    assert ("pkg.sub", "b", 1) in rel and ("pkg.sub.c", "d", 2) in rel
    assert ("pkg.sub", "x", 1) in _imports(ast.parse("from . import x\n"), "pkg.sub", True)
    guarded = _imports(ast.parse("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import pkg.b\n"), "pkg.a",
                       False)
    assert ("pkg.b", None, 3) in guarded
    g = {"a": {"b": 1}, "b": {"c": 2}, "c": {"a": 3}, "d": {"a": 1}}
    assert find_cycles(g) == [["a", "b", "c", "a"]]
    assert find_cycles({"a": {"b": 1}, "b": {}}) == []


def test_no_import_cycle_in_ecu_and_plant_hil():
    graph = import_graph()
    assert sum(map(len, graph.values())) > 100, "the scanner found almost no imports: it is broken"
    cycles = find_cycles(graph)
    assert not cycles, "import cycles (module (file:line of the import) -> ...):\n" + "\n".join(
        _describe(graph, c) for c in cycles)


def test_no_module_over_500_lines():
    long = {str(p.relative_to(REPO)): n for p in _modules().values()
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines: " + ", ".join(f"{k} ({v})" for k, v in sorted(long.items()))


def test_no_c_source_line_over_the_house_width():
    """The C kernels keep the Python's width (pyproject's ruff line-length), which no formatter enforces on C."""
    width = 120
    sources = [f for pkg in PACKAGES for ext in ("*.c", "*.h") for f in sorted((REPO / pkg).rglob(ext))]
    assert len(sources) > 10, "no C source found: the check is broken"
    wide = [f"{f.relative_to(REPO)}:{i}" for f in sources for i, line in enumerate(f.read_text().splitlines(), 1)
            if len(line) > width]
    assert not wide, f"C lines over {width} columns: {wide}"


def _tracked_files() -> list[str]:
    import shutil
    import subprocess

    import pytest

    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout (an unpacked sdist): nothing is tracked")
    out = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True, timeout=60)
    return out.stdout.splitlines()


def test_no_build_output_is_tracked():
    files = _tracked_files()
    assert len(files) > 100, "git ls-files listed almost nothing: the check is broken"
    built = [f for f in files if f.endswith((".so", ".pyd", ".o", ".dylib", ".dll")) or f.startswith(("build/", "dist/"))]
    assert not built, f"build outputs tracked by git (setup.py makes them; .gitignore keeps them out): {built}"


def test_the_c_kernels_sit_in_native_subpackages_beside_their_python_references():
    """Every C source of the packages is PACKAGE/_native/NAME.c, a package with an ``__init__`` that names the
    references, and setup.py builds exactly those (as PACKAGE._native.NAME)."""
    c_files = [f for f in _tracked_files() if f.endswith(".c") and f.startswith(PACKAGES)]
    assert c_files, "no C kernel found: the check is broken"
    outside = [f for f in c_files if Path(f).parent.name != "_native"]
    assert not outside, f"C kernels outside a _native/ subpackage: {outside}"
    for f in c_files:
        init = REPO / Path(f).parent / "__init__.py"
        assert init.exists() and Path(f).name in init.read_text(), f"{init} does not name {Path(f).name}"
    setup_src = (REPO / "setup.py").read_text()
    tree = ast.parse(setup_src)
    kernels = next(ast.literal_eval(n.value) for n in ast.walk(tree) if isinstance(n, ast.Assign)
                   and any(isinstance(t, ast.Name) and t.id == "KERNELS" for t in n.targets))
    built = sorted(f"{pkg.replace('.', '/')}/_native/{name}.c" for pkg, names in kernels.items() for name in names)
    assert built == sorted(c_files), f"setup.py KERNELS {built} != the C files {sorted(c_files)}"


def test_the_sdist_ships_every_header_a_kernel_includes(tmp_path):
    """A wheel built from the sdist compiles the kernels: every file a kernel's C source (or a header of it)
    includes by quotes is in the sdist. setup.py builds the kernels as optional extensions, so a missing header
    would not fail the install but leave the user on the Python references."""
    import re
    import subprocess
    import sys
    import tarfile

    tracked = [f for f in _tracked_files() if f.startswith(PACKAGES)]
    sources = [f for f in tracked if f.endswith((".c", ".h"))]
    assert any(f.endswith(".h") for f in sources), "no kernel header found: the check is broken"
    needed = set()
    for f in sources:
        for name in re.findall(r'^\s*#\s*include\s+"([^"]+)"', (REPO / f).read_text(), flags=re.M):
            needed.add((Path(f).parent / name).as_posix())
    assert needed, "no quoted include found: the check is broken"
    assert needed <= set(tracked), f"included but not tracked: {sorted(needed - set(tracked))}"
    src = tmp_path / "src"
    for f in _tracked_files():  # the checkout as committed, not its build outputs
        (src / f).parent.mkdir(parents=True, exist_ok=True)
        (src / f).write_bytes((REPO / f).read_bytes())
    proc = subprocess.run([sys.executable, "setup.py", "-q", "sdist", "-d", str(tmp_path / "dist")], cwd=src,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (sdist,) = (tmp_path / "dist").glob("*.tar.gz")
    with tarfile.open(sdist) as tar:
        shipped = {n.split("/", 1)[1] for n in tar.getnames() if "/" in n}
    missing = sorted(needed - shipped)
    assert not missing, f"{sdist.name} lacks headers its kernels include (MANIFEST.in): {missing}"
