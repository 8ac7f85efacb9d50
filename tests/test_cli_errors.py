"""Every error a user can cause ends in one line naming the file or option, exit 2 (bad input) or 1 (environment),
never a traceback; ``--debug`` / ``ABS_HIL_DEBUG=1`` shows the traceback. The matrix fails before any simulation
runs, except the full-disk cases (a size-limited file: RLIMIT_FSIZE in the child)."""

from __future__ import annotations

import os
import resource
import subprocess
import sys
from pathlib import Path

import cantools
import pytest

from ecu.comms import codec, dbc
from plant_hil.cli.main import main

PY = sys.executable
TRACEBACK = "Traceback (most recent call last)"


# ------------------------------------------------------------------------------------------- bad DBC files
def _db():
    return cantools.database.load_file(str(dbc.DEFAULT_DBC_PATH), database_format="dbc", strict=True)


def _unparseable(path: Path) -> str:
    path.write_text("VERSION \"\"\nBO_ this is not a frame\n")
    return "cannot parse"


def _missing_frame(path: Path) -> str:
    db = _db()
    name = codec.frame_names()[1]  # a frame the codec needs, whichever the contract lists
    db.messages.remove(db.get_message_by_name(name))
    path.write_text(db.as_dbc_string())
    return name


def _renamed_signal(path: Path) -> str:
    db = _db()
    msg = db.get_message_by_name(codec.frame_names()[0])
    msg.signals[-1].name += "Renamed"
    path.write_text(db.as_dbc_string())
    return msg.signals[-1].name


def _no_cycle_time(path: Path) -> str:
    db = _db()
    msg = db.get_message_by_name(codec.frame_names()[-1])
    msg.dbc.attributes.pop("GenMsgCycleTime", None)
    msg.cycle_time = None
    path.write_text(db.as_dbc_string())
    return "GenMsgCycleTime"


def _absent(path: Path) -> str:
    return "not found"


BAD_DBCS = {"unparseable": _unparseable, "missing_frame": _missing_frame, "renamed_signal": _renamed_signal,
            "no_cycle_time": _no_cycle_time, "absent": _absent}


@pytest.fixture
def contract_reset():
    codec.reset_cache()
    yield
    codec.reset_cache()


def _one_error_line(err: str, prog: str) -> str:
    assert TRACEBACK not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"{prog}: error: "), err
    return lines[0]


def test_the_good_contract_survives_the_round_trip(tmp_path, monkeypatch, contract_reset):
    """The bad files below differ from the packaged one by one change: a rewritten good file passes."""
    good = tmp_path / "good.dbc"
    good.write_text(_db().as_dbc_string())
    monkeypatch.setenv("ABS_DBC", str(good))
    codec.reset_cache()
    codec.check_contract()


@pytest.mark.parametrize("kind", sorted(BAD_DBCS))
@pytest.mark.parametrize("command", [["run", "paper", "--lockstep"], ["run", "paper"]])
def test_a_bad_dbc_is_one_line_before_any_process(kind, command, tmp_path, monkeypatch, capsys, contract_reset):
    path = tmp_path / "bad.dbc"
    needle = BAD_DBCS[kind](path)
    monkeypatch.setenv("ABS_DBC", str(path))
    codec.reset_cache()
    assert main([*command, "--bus", "unixdgram", "--out", str(tmp_path / "out")]) == 2
    line = _one_error_line(capsys.readouterr().err, "abs-hil run")
    assert str(path) in line and needle in line, line
    assert not (tmp_path / "out" / "ecu").exists()  # refused before the nodes started


@pytest.mark.parametrize("prog", [["-m", "ecu", "--mode", "lockstep", "--bus", "virtual"],
                                  ["-m", "plant_hil", "paper", "--mode", "lockstep", "--bus", "virtual"]])
def test_the_nodes_report_a_bad_dbc_in_one_line(prog, tmp_path):
    path = tmp_path / "bad.dbc"
    _unparseable(path)
    env = dict(os.environ, ABS_DBC=str(path))
    r = subprocess.run([PY, *prog, "--out", str(tmp_path / "o")], env=env, capture_output=True, text=True,
                       timeout=60)
    name = "abs-ecu" if prog[1] == "ecu" else "abs-vehicle"
    assert r.returncode == 2, r.stderr
    assert str(path) in _one_error_line(r.stderr, name)


# ------------------------------------------------------------------------------------------- the matrix
def _spec(tmp: Path) -> Path:
    p = tmp / "tiny.toml"
    p.write_text('name = "tiny"\ncontrollers = ["acm"]\n[[base]]\nscenario = "paper"\n'
                 '[[axis]]\npath = "link.command_path.delay_ms"\nvalues = [0.0, 1.0]\n')
    return p


#: (id, argv with {tmp} for the test's folder, exit code, a word the message must contain)
OUTS = [("/proc/x", "/proc/x"), ("file/sub", "{tmp}/file/sub"), ("dangling", "{tmp}/dangling")]
OUT_COMMANDS = {
    "run": ["run", "paper", "--lockstep", "--bus", "unixdgram"],
    "simulate": ["simulate", "paper"],
    "compare": ["compare", "paper"],
    "sweep": ["sweep", "latency", "--serial"],
    "jitter": ["jitter", "ice", "--seconds", "1"],
    "sweep-latency": ["sweep-latency", "paper"],
}
MATRIX = [(f"{cmd} --out {oid}", [*argv, "--out", out], 2, "--out")
          for cmd, argv in OUT_COMMANDS.items() for oid, out in OUTS]
MATRIX += [
    ("run unknown scenario", ["run", "nosuch", "--out", "{tmp}/o"], 2, "nosuch"),
    ("simulate unknown scenario", ["simulate", "nosuch", "--out", "{tmp}/o"], 2, "nosuch"),
    ("compare unknown scenario", ["compare", "nosuch", "--out", "{tmp}/o"], 2, "nosuch"),
    ("jitter unknown scenario", ["jitter", "nosuch", "--out", "{tmp}/o"], 2, "nosuch"),
    ("bench unknown scenario", ["bench", "nosuch"], 2, "nosuch"),
    ("sweep unknown spec", ["sweep", "nosuch", "--out", "{tmp}/o"], 2, "nosuch"),
    ("sweep-latency unknown scenario", ["sweep-latency", "nosuch", "--out", "{tmp}/o"], 2, "nosuch"),
    ("run unknown fault file", ["run", "paper", "--faults", "nosuch", "--out", "{tmp}/o"], 2, "nosuch"),
    ("soak unknown scenario", ["soak", "--scenario", "nosuch", "--minutes", "0.01", "--out", "{tmp}/o"], 2, "nosuch"),
    ("soak unknown fault file", ["soak", "--faults", "nosuch", "--minutes", "0.01", "--out", "{tmp}/o"], 2, "nosuch"),
    ("replay unknown log", ["replay", "{tmp}/nosuch.log"], 2, "nosuch.log"),
    ("replay unknown config", ["replay", "{tmp}/bus.log", "--config", "nosuch"], 2, "nosuch"),
    ("replay bad tolerance", ["replay", "{tmp}/bus.log", "--torque-tol-nm", "-1"], 2, "--torque-tol-nm"),
    ("view unknown folder", ["view", "{tmp}/nosuch", "--viewer", "none"], 2, "nosuch"),
    ("dashboard unknown log", ["dashboard", "--from-log", "{tmp}/nosuch.log", "--out", "{tmp}/o"], 2, "nosuch"),
    ("run unknown bus interface", ["run", "paper", "--bus", "bogus:x", "--out", "{tmp}/o"], 2, "--bus"),
    ("run refused bus interface", ["run", "paper", "--bus", "udp_multicast", "--out", "{tmp}/o"], 2, "--bus"),
    ("run remote bus off loopback", ["run", "paper", "--bus", "remote:ws://192.0.2.1:1/", "--out", "{tmp}/o"], 2,
     "loopback"),
    ("sweep zero workers", ["sweep", "{tmp}/tiny.toml", "--workers", "0", "--out", "{tmp}/o"], 2, "--workers"),
    ("run bad scenario field", ["run", "{tmp}/badfield.toml", "--out", "{tmp}/o"], 2, "max_time_s"),
    ("simulate not TOML", ["simulate", "{tmp}/file", "--out", "{tmp}/o"], 2, "file"),
]


def _prepare(tmp: Path) -> None:
    (tmp / "file").write_text("not a folder, not TOML = = =\n")
    (tmp / "dangling").symlink_to(tmp / "gone" / "away")
    (tmp / "bus.log").write_text("(0.000000) can0 0C0#0000000000000000\n")
    (tmp / "badfield.toml").write_text('name = "bad"\n[run]\nmax_time_s = -1.0\n')
    _spec(tmp)


@pytest.mark.parametrize("case", MATRIX, ids=[c[0] for c in MATRIX])
def test_bad_input_is_one_line(case, tmp_path, capsys):
    _, argv, code, word = case
    _prepare(tmp_path)
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main(argv) == code
    line = _one_error_line(capsys.readouterr().err, f"abs-hil {argv[0]}")
    assert word in line, line


def test_the_matrix_has_at_least_30_bad_inputs():
    assert len(MATRIX) + 2 * len(BAD_DBCS) + 2 >= 30


@pytest.mark.parametrize("how", ["flag-after", "flag-before", "env"])
def test_debug_lets_the_exception_through(how, tmp_path, monkeypatch):
    from ecu.typed_config import ConfigError

    argv = ["run", "nosuch", "--out", str(tmp_path / "o")]
    if how == "flag-after":
        argv.append("--debug")
    elif how == "flag-before":
        argv.insert(0, "--debug")
    else:
        monkeypatch.setenv("ABS_HIL_DEBUG", "1")
    with pytest.raises(ConfigError):
        main(argv)


# ------------------------------------------------------------------------------------------- packaged names
def test_sweep_takes_a_packaged_spec_name_to_the_end(tmp_path, monkeypatch, capsys):
    """`abs-hil sweep latency`: the packaged file is copied to DIR/spec.toml (the name is not a path)."""
    from plant_hil.sweep import engine
    from plant_hil.sweep.engine import SweepRun

    def fake(spec, out, **kw):  # the points are another test's: here the end of the command
        return SweepRun(total=10, skipped=10, duplicates=0, ran=0, failed=0, wall_s=0.0, workers=1, dashboard=None,
                        batch=1)

    monkeypatch.setattr(engine, "run_sweep", fake)
    assert main(["sweep", "latency", "--serial", "--no-report", "--no-progress", "--out", str(tmp_path / "s")]) == 0
    from plant_hil import data

    assert (tmp_path / "s" / "spec.toml").read_text() == data.sweep_path("latency").read_text()


# ------------------------------------------------------------------------------------------- a full disk
def _limit_file_size(n_bytes: int):
    def pre() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (n_bytes, n_bytes))

    return pre


@pytest.mark.parametrize("argv,prog", [
    (["simulate", "paper", "--no-figures"], "abs-hil simulate"),
    (["sweep", "{tmp}/tiny.toml", "--serial", "--no-progress", "--no-report"], "abs-hil sweep"),
    (["run", "paper", "--lockstep", "--bus", "unixdgram", "--no-figures"], "abs-hil run"),
], ids=["simulate", "sweep", "run-lockstep"])
def test_a_full_disk_is_one_line_exit_1(argv, prog, tmp_path):
    _spec(tmp_path)
    out = tmp_path / "out"
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv] + ["--out", str(out)]
    r = subprocess.run([PY, "-m", "plant_hil.cli.main", *argv], capture_output=True, text=True, timeout=300,
                       preexec_fn=_limit_file_size(16 << 10))
    assert r.returncode == 1, r.stderr
    assert TRACEBACK not in r.stderr, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if ": error: " in ln]
    assert len(errors) == 1 and r.stderr.strip().endswith(errors[0]), r.stderr  # the progress lines come before
    line = _one_error_line(errors[0], prog)
    assert "File too large" in line or "No space" in line or "too large" in line, line
    assert not any(p.name.startswith(".") and p.name.endswith(".lock") for p in out.iterdir())


def test_the_recorder_reports_a_full_disk_apart_from_a_lost_bus(tmp_path):
    """A log that cannot be written is exit 4 with the file named, not 'bus lost' (exit 3)."""
    import signal
    import time

    from ecu.comms.bus import open_bus

    chan = f"{tmp_path}/bus"
    rec = subprocess.Popen([PY, "-m", "plant_hil.nodes.bus_recorder", "--bus", f"unixdgram:{chan}", "--out",
                            str(tmp_path / "rec"), "--ready-file", str(tmp_path / "ready")], stderr=subprocess.PIPE,
                           text=True, preexec_fn=_limit_file_size(4096))
    try:
        deadline = time.monotonic() + 30
        while not (tmp_path / "ready").exists():
            assert rec.poll() is None and time.monotonic() < deadline, rec.stderr.read() if rec.stderr else ""
            time.sleep(0.01)
        import can

        bus = open_bus(f"unixdgram:{chan}?tx_block_s=2")
        try:
            for i in range(2000):  # ~100 kB of log lines: far past the 4 kB limit
                bus.send(can.Message(arbitration_id=0x123, data=bytes([i & 0xFF] * 8), is_extended_id=False))
                if rec.poll() is not None:
                    break
        finally:
            bus.shutdown()
        try:
            _, err = rec.communicate(timeout=5)  # it stops on the failed write by itself
        except subprocess.TimeoutExpired:
            rec.send_signal(signal.SIGTERM)
            _, err = rec.communicate(timeout=30)
    finally:
        if rec.poll() is None:
            rec.kill()
            rec.wait()
    assert rec.returncode == 4, err
    assert TRACEBACK not in err and "cannot write the bus log" in err and "File too large" in err, err
