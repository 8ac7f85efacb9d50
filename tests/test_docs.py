"""The documentation a user reads: README's limits (length, width, no dates, work-item numbers or commit hashes),
every link of README and docs/ pointing at a file (and heading) that exists, and the shell blocks marked runnable
(tools/doc_blocks.py) valid bash whose commands exist; the fast ones are run."""

from __future__ import annotations

import contextlib
import importlib.util
import re
import shutil
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"

_spec = importlib.util.spec_from_file_location("doc_blocks", REPO / "tools" / "doc_blocks.py")
assert _spec is not None and _spec.loader is not None
doc_blocks = importlib.util.module_from_spec(_spec)
sys.modules["doc_blocks"] = doc_blocks
_spec.loader.exec_module(doc_blocks)

MAX_LINES, MAX_COLUMNS = 250, 120
DATE = re.compile(r"\b20[0-9]{2}-[0-9]{2}-[0-9]{2}\b")
WORK_ITEM = re.compile(r"\b(issue|ticket|PR|pull request)s? #?[0-9]+", re.IGNORECASE)
# A word of 7-40 hex digits with at least one letter and one digit: how a commit hash is written.
HASH = re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b")
LINK = re.compile(r"\]\(([^)\s]+)\)")


def test_readme_is_short_and_narrow():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= MAX_LINES, f"README.md has {len(lines)} lines (at most {MAX_LINES})"
    wide = [f"README.md:{n}: {len(line)} columns" for n, line in enumerate(lines, 1) if len(line) > MAX_COLUMNS]
    assert not wide, "\n".join(wide)


def test_readme_tells_no_history():
    found = []
    for n, line in enumerate(README.read_text(encoding="utf-8").splitlines(), 1):
        for pattern, what in ((DATE, "a date"), (WORK_ITEM, "a work-item number"), (HASH, "a commit hash")):
            m = pattern.search(line)
            if m:
                found.append(f"README.md:{n}: {what} {m.group(0)!r}")
    assert not found, "\n".join(found) + "\n(history belongs in CHANGELOG.md, dated figures in docs/performance.md)"


def test_docs_pages_tell_no_history():
    """Dates and commits belong to CHANGELOG.md and the dated rows of docs/performance.md, nowhere else in docs/."""
    found = []
    for page in sorted((REPO / "docs").glob("*.md")):
        if page.name == "performance.md":
            continue
        for n, line in enumerate(page.read_text(encoding="utf-8").splitlines(), 1):
            for pattern in (DATE, WORK_ITEM, HASH):
                m = pattern.search(line)
                if m:
                    found.append(f"docs/{page.name}:{n}: {m.group(0)!r}")
    assert not found, "\n".join(found)


def test_history_patterns_can_fail():
    # (built from parts, so that a grep for dates and work items over tests/ finds none here)
    assert DATE.search("measured on " + "-".join(["2026", "12", "16"])) and WORK_ITEM.search("before issue" + " 11")
    assert HASH.search("at commit 413a26d") and not HASH.search("the 0.2 model, 1000000 points, deadbeef")


def github_anchor(heading: str) -> str:
    """The id GitHub gives a Markdown heading: lower case, punctuation but '-' and '_' dropped, spaces to '-'."""
    text = re.sub(r"[`*]", "", heading.strip().lower())
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    out, fenced = set(), False
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and line.startswith("#"):
            out.add(github_anchor(line.lstrip("#")))
    return out


def broken_links(page: Path) -> list[str]:
    bad = []
    for n, line in enumerate(page.read_text(encoding="utf-8").splitlines(), 1):
        for target in LINK.findall(line):
            if re.match(r"[a-z]+:", target):
                continue  # https:, mailto: ...
            file_part, _, anchor = target.partition("#")
            dest = (page.parent / file_part).resolve() if file_part else page
            where = f"{page.name}:{n}: {target}"
            if not dest.exists():
                bad.append(f"{where}: no such file")
            elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                bad.append(f"{where}: no heading #{anchor} in {dest.name}")
    return bad


def test_readme_links_every_docs_page_and_each_exists():
    text = README.read_text(encoding="utf-8")
    assert not broken_links(README), "\n".join(broken_links(README))
    unlinked = [p.name for p in sorted((REPO / "docs").glob("*.md")) if f"docs/{p.name}" not in text]
    assert not unlinked, f"docs pages README does not link: {unlinked}"


def test_docs_links_resolve():
    bad = [msg for page in [*sorted((REPO / "docs").glob("*.md")), REPO / "CHANGELOG.md"] for msg in broken_links(page)]
    assert not bad, "\n".join(bad)


def test_link_check_can_fail(tmp_path):
    (tmp_path / "a.md").write_text("# A page\n\n## The vcan guest\n", encoding="utf-8")
    page = tmp_path / "b.md"
    page.write_text("[ok](a.md#the-vcan-guest) [gone](c.md) [no heading](a.md#nowhere) [web](https://x.org/)\n",
                    encoding="utf-8")
    bad = broken_links(page)
    assert len(bad) == 2 and "c.md: no such file" in bad[0] and "no heading #nowhere" in bad[1], bad
    assert github_anchor('Braking at the peak: `slip_target = "peak"`') == "braking-at-the-peak-slip_target--peak"


def test_runnable_blocks_exist():
    found = doc_blocks.all_blocks()
    where = {b.path.as_posix() for b in found}
    assert "README.md" in where and len(where) >= 5, where
    setup = [b for b in found if "setup" in b.words]
    assert len(setup) == 2, "README's two commands are the setup blocks"


def test_runnable_blocks_are_valid_and_name_existing_commands():
    problems = [msg for b in doc_blocks.all_blocks() for msg in doc_blocks.check_block(b)]
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("text, wrong", [
    (".venv/bin/abs-hil runn paper\n", "invalid choice"),
    (".venv/bin/abs-hil run paper --lockstp\n", "unrecognized arguments"),
    (".venv/bin/abs-hil diag --bus x reed slip\n", "invalid choice"),
    (".venv/bin/abs-ecu --buss x\n", "unrecognized arguments"),
    (".venv/bin/python -m plant_hil.nodes.no_such_node\n", "no such module"),
    (".venv/bin/python bench/no_such_bench.py\n", "no such file"),
    (".venv/bin/python -m pytest examples/no_such_tests\n", "no such file"),
    ("cd /tmp && frobnicate-the-bus --now\n", "no such command"),
    ("abs-hil run paper --lockstep\n", "write .venv/bin/abs-hil"),
    ("for x in; do\n", "bash -n"),
])
def test_block_check_can_fail(text, wrong):
    block = doc_blocks.Block(Path("x.md"), 1, (), text)
    problems = doc_blocks.check_block(block)
    assert any(wrong in p for p in problems), problems


def test_setup_blocks_are_what_ci_runs():
    """README's two commands are the ones .ci/run runs on a fresh machine (its pip adds only quiet flags)."""
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8")
    install, tests = [b for b in doc_blocks.all_blocks() if "setup" in b.words]
    pip = next(c for c in doc_blocks.simple_commands(install.text) if c[0].endswith("/pip"))
    ci_pip = next(c for c in doc_blocks.simple_commands(ci) if c[0].endswith("/pip"))
    assert [w for w in ci_pip if w not in ("-q", "--disable-pip-version-check")] == pip
    assert tests.text.strip() in ci


@pytest.mark.parametrize("block", [b for b in doc_blocks.all_blocks() if "fast" in b.words], ids=lambda b: b.where)
def test_fast_blocks_run(block, tmp_path):
    """A fast block runs as written, in a folder that has the checkout's venv and nothing else it could write to."""
    (tmp_path / ".venv").symlink_to(Path(sys.prefix), target_is_directory=True)
    if shutil.which("bash") is None:
        pytest.skip("no bash")
    proc = doc_blocks.run_block(block, tmp_path, timeout_s=60)
    assert proc.returncode == 0, f"{block.where}:\n{block.text}\n{proc.stdout}\n{proc.stderr}"


def test_a_failing_block_returns_at_once_and_its_background_jobs_are_killed(tmp_path):
    """A block that fails while a server it started in the background still holds its output open: the run
    reports the failure when bash ends, not at the timeout, and the server is gone with the block."""
    import time

    pid_file = tmp_path / "server.pid"
    text = f"sleep 300 & echo $! > {pid_file}\necho started\nfalse\n"
    block = doc_blocks.Block(Path("docs/x.md"), 1, (), text)
    t0 = time.monotonic()
    proc = doc_blocks.run_block(block, tmp_path, timeout_s=120)
    assert time.monotonic() - t0 < 30 and proc.returncode == 1 and proc.stdout == "started\n"
    stat = Path(f"/proc/{pid_file.read_text().strip()}/stat")
    deadline = time.monotonic() + 10
    while stat.exists() and time.monotonic() < deadline:  # killed; gone once init has reaped it
        with contextlib.suppress(FileNotFoundError):
            if stat.read_text().split()[2] == "Z":
                break
        time.sleep(0.05)
    with contextlib.suppress(FileNotFoundError):
        assert stat.read_text().split()[2] == "Z"


def test_a_block_over_its_time_is_killed_and_reported(tmp_path):
    block = doc_blocks.Block(Path("docs/x.md"), 1, (), "echo begun\nsleep 300\n")
    proc = doc_blocks.run_block(block, tmp_path, timeout_s=1)
    assert proc.returncode == 124 and proc.stdout == "begun\n" and "still running after 1 s" in proc.stderr


def test_readme_first_hil_test_passes(tmp_path):
    """The tour's first HIL test, saved as README says, passes through the installed plugin."""
    import subprocess

    code = re.search(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), re.S)
    assert code, "README has no python block (the tour's first HIL test)"
    (tmp_path / "my_tests").mkdir()
    (tmp_path / "my_tests" / "test_first.py").write_text(code.group(1), encoding="utf-8")
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "my_tests"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and " passed" in proc.stdout, proc.stdout + proc.stderr
