"""The shell blocks of README.md and docs/*.md that are marked runnable: list, check or run them.

A fenced block whose info string is ``sh runnable`` is a command a user pastes as written at the repository root.
Extra words after ``runnable`` say who runs it:

* ``fast``: it takes a few seconds, so ``tests/test_docs.py`` runs it as well as checking it;
* ``setup``: the install and test commands that ``.ci/run`` runs itself; checked, never run from here.

Checking a block means: ``bash -n`` accepts it, and every simple command in it names something that exists:
``abs-hil`` and ``abs-ecu`` command lines parse with the real argument parsers, ``python -m MODULE`` finds the
module, ``python FILE`` and pytest's path arguments name files of the checkout.

    .venv/bin/python tools/doc_blocks.py --list      # every runnable block, where it is
    .venv/bin/python tools/doc_blocks.py --check     # check them all (what tests/test_docs.py does)
    .venv/bin/python tools/doc_blocks.py --run       # run every block but the setup ones, in order, from here

``--run`` runs each block with ``bash -e`` at the repository root (their outputs go to ``runs/``, which git
ignores) and stops at the first that fails, printing it.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
FENCE = re.compile(r"^```(\S*)(.*)$")
OPERATORS = {"&&", "||", ";", "|", "&", ";;"}
#: Standard commands a block may use besides the project's own (checked with shutil.which, or a shell builtin).
SHELL_BUILTINS = {"export", "cd", "wait", "kill", "true", "false", "set", "unset"}
STANDARD = {"sleep", "head", "tail", "cat", "echo", "mkdir", "ls", "rm", "cp", "sudo", "modprobe", "ip", "git",
            "dask"}
#: The console scripts the project installs (abs-plant: the earlier name of abs-vehicle).
COMMANDS = {"abs-hil", "abs-ecu", "abs-vehicle", "abs-plant"}


@dataclass(frozen=True)
class Block:
    path: Path  # relative to the repository root
    line: int  # 1-based line of the opening fence
    words: tuple[str, ...]  # the info string's words after ``runnable``
    text: str

    @property
    def where(self) -> str:
        return f"{self.path}:{self.line}"


def doc_files(root: Path = REPO) -> list[Path]:
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


def blocks(path: Path, root: Path = REPO) -> Iterator[Block]:
    """Every fenced block of ``path`` whose info string starts with ``sh runnable``."""
    lines = path.read_text(encoding="utf-8").splitlines()
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m or not m.group(1):
            i += 1
            continue
        start, info = i, [m.group(1), *m.group(2).split()]
        i += 1
        body = []
        while i < len(lines) and not lines[i].startswith("```"):
            body.append(lines[i])
            i += 1
        i += 1  # the closing fence
        if info[:2] == ["sh", "runnable"]:
            yield Block(path.relative_to(root), start + 1, tuple(info[2:]), "\n".join(body) + "\n")


def all_blocks(root: Path = REPO) -> list[Block]:
    return [b for f in doc_files(root) for b in blocks(f, root)]


def simple_commands(text: str) -> list[list[str]]:
    """The block's simple commands as word lists (continuations joined, comments dropped, split at ; & | && ||)."""
    joined = text.replace("\\\n", " ")
    out: list[list[str]] = []
    for line in joined.splitlines():
        lex = shlex.shlex(line, posix=True, punctuation_chars=True)
        lex.whitespace_split = True
        lex.commenters = "#"
        cmd: list[str] = []
        for tok in lex:
            if tok in OPERATORS:
                if cmd:
                    out.append(cmd)
                cmd = []
            else:
                cmd.append(tok)
        if cmd:
            out.append(cmd)
    return out


def _parse(build_parser, argv: list[str], prog: str) -> str | None:
    import contextlib
    import io

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            build_parser().parse_args(argv)
    except SystemExit as exc:
        if exc.code not in (0, None):
            return f"{prog} {shlex.join(argv)}: {err.getvalue().strip().splitlines()[-1]}"
    return None


def check_command(words: list[str], root: Path = REPO) -> str | None:
    """None if the simple command names something that exists, else what is wrong."""
    while words and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*=.*", words[0]):
        words = words[1:]  # VAR=value prefixes
    if not words:
        return None
    name, args = Path(words[0]).name, words[1:]
    if words[0].startswith(".venv/bin/") and name not in {"python", "pip", *COMMANDS}:
        return f"{words[0]}: not a command this project installs"
    if name in COMMANDS and words[0] != f".venv/bin/{name}":
        # README's set-up does not activate the venv: at the repository root the command is .venv/bin/NAME
        return f"{words[0]}: write .venv/bin/{name} (the venv of README's set-up is not on PATH)"
    if name == "abs-hil":
        from plant_hil.cli.main import build_parser

        return _parse(build_parser, args, "abs-hil")
    if name == "abs-ecu":
        from ecu.__main__ import build_parser as ecu_parser

        return _parse(ecu_parser, args, "abs-ecu")
    if name in {"python", "python3"}:
        return _check_python(args, root)
    if name == "pip" or name in SHELL_BUILTINS:
        return None
    if name in STANDARD or shutil.which(name):
        return None
    return f"{words[0]}: no such command"


def _check_python(args: list[str], root: Path) -> str | None:
    if not args:
        return None
    if args[0] == "-c":
        try:
            compile(args[1], "<-c>", "exec")
        except (SyntaxError, IndexError) as exc:
            return f"python -c: {exc}"
        return None
    if args[0] == "-m":
        if len(args) < 2:
            return "python -m: no module"
        module = args[1]
        if importlib.util.find_spec(module.split(".")[0]) is None or importlib.util.find_spec(module) is None:
            return f"python -m {module}: no such module"
        if module == "pytest":
            for a in args[2:]:
                if not a.startswith("-") and "/" in a and not (root / a.split("::")[0]).exists():
                    return f"pytest {a}: no such file or folder"
        return None
    if not (root / args[0]).is_file():
        return f"python {args[0]}: no such file"
    return None


def check_block(block: Block, root: Path = REPO) -> list[str]:
    """What is wrong with a runnable block (empty if nothing)."""
    problems = []
    syntax = subprocess.run(["bash", "-n"], input=block.text, capture_output=True, text=True)
    if syntax.returncode != 0:
        problems.append(f"{block.where}: bash -n: {syntax.stderr.strip()}")
    for words in simple_commands(block.text):
        bad = check_command(words, root)
        if bad:
            problems.append(f"{block.where}: {bad}")
    return problems


def run_block(block: Block, cwd: Path, timeout_s: float) -> subprocess.CompletedProcess[str]:
    """Run ``block`` with ``bash -e`` in a process group of its own, its output in files: when bash ends (or
    after ``timeout_s``, exit status 124 as timeout(1) gives) whatever it left running in the background is
    killed with the group, so a failing block's server cannot hold the result back by keeping a pipe open."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(["bash", "-e", "-c", block.text], cwd=cwd, stdout=out, stderr=err, text=True,
                                start_new_session=True)
        try:
            code = proc.wait(timeout=timeout_s)
            note = ""
        except subprocess.TimeoutExpired:
            code, note = 124, f"\ndoc_blocks: {block.where} still running after {timeout_s:g} s: killed\n"
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        out.seek(0)
        err.seek(0)
        return subprocess.CompletedProcess(proc.args, code, out.read(), err.read() + note)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--list", action="store_true")
    g.add_argument("--check", action="store_true")
    g.add_argument("--run", action="store_true", help="run every block but the setup ones, at the repository root")
    p.add_argument("--timeout-s", type=float, default=600.0, help="bound on each block")
    a = p.parse_args(argv)
    found = all_blocks()
    if a.list:
        for b in found:
            print(f"{b.where:32} {' '.join(b.words) or '-':8} {b.text.splitlines()[0]}")
        return 0
    if a.check:
        problems = [msg for b in found for msg in check_block(b)]
        print("\n".join(problems) or f"{len(found)} runnable blocks: all check")
        return 1 if problems else 0
    for b in found:
        if "setup" in b.words:
            continue
        print(f"doc_blocks: {b.where}", flush=True)
        proc = run_block(b, REPO, a.timeout_s)
        if proc.returncode != 0:
            print(f"doc_blocks: {b.where} failed (exit {proc.returncode}):\n{b.text}\n--- stdout\n{proc.stdout}"
                  f"\n--- stderr\n{proc.stderr}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
