"""pytest plugin of the ABS HIL rig (entry point ``pytest11``: ``abs_hil``), active wherever the package is
installed: a user's own test folder needs no conftest.py and no code of ours.

Command line::

    --abs-bus SPEC            bus for every rig (default: the rig's default, as `abs-hil run`; virtual = in-process)
    --abs-mode MODE           lockstep (default; simulated time, deterministic) | realtime (wall time)
    --abs-controller KIND     acm (default) | acs
    --abs-ecu-override FILE   TOML with [controller] / [safety] laid over every ECU's calibration (a changed or
                              deliberately broken build; the vehicle keeps the scenario's values)
    --abs-inconclusive WHAT   skip (default) | fail: a real-time check the rig's own timing cannot support
                              (plant_hil.testing.rt_timing) is a skip whose reason starts with "inconclusive:",
                              counted in the terminal summary and the JUnit report; or a failure (a dedicated bench)

Fixtures:

* ``abs_rig(scenario, **RigConfig fields)`` -> a started :class:`~plant_hil.testing.rig.Rig`; every rig of a
  test is closed after it (pass or fail, also on Ctrl-C), and its monitors are checked when the test body
  passed: violations fail the test with the offending frames' times.
* ``abs_replay(log, **replay kwargs)`` -> :class:`~plant_hil.testing.replay.ReplayResult`, on the session's bus.
* ``abs_bus`` (session): the bus host the rigs share (one bus server per session where the bus needs one).
* ``abs_settings``: the options above.

Markers: ``@pytest.mark.abs_bus("socketcan:vcan0")`` runs a test's rigs on that bus (with the ``vcan`` marker
it is skipped where there is no vcan0); ``@pytest.mark.abs_mode("realtime")`` fixes the mode of a test.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

VCAN_SYS = Path("/sys/class/net/vcan0")


@dataclasses.dataclass(frozen=True)
class AbsSettings:
    bus: str | None
    mode: str
    controller: str
    ecu_overrides: dict
    ecu_override_path: Path | None
    ecu_build: str | None = None  # [ecu] build = "module:Class" in the override file: another ECU build


def pytest_addoption(parser) -> None:
    g = parser.getgroup("abs-hil", "ABS HIL rig (plant_hil.testing)")
    g.addoption("--abs-bus", default=None, metavar="SPEC",
                help="bus for the rigs: the rig's default (as `abs-hil run`), remote, socketcan:vcan0, virtual")
    g.addoption("--abs-mode", default="lockstep", choices=("lockstep", "realtime"),
                help="lockstep: simulated time, deterministic (default); realtime: wall time")
    g.addoption("--abs-controller", default="acm", choices=("acs", "acm"), help="ECU controller (default acm)")
    g.addoption("--abs-ecu-override", default=None, metavar="FILE",
                help="TOML with [controller]/[safety] laid over every ECU's calibration")
    g.addoption("--abs-inconclusive", default="skip", choices=("skip", "fail"),
                help="real time: a check the rig's own timing cannot support is a skip ('inconclusive: ...', "
                     "default) or a failure")


def pytest_configure(config) -> None:
    config.addinivalue_line("markers", "abs_bus(spec): run this test's rigs on the given bus")
    config.addinivalue_line("markers", "abs_mode(mode): run this test's rigs in 'lockstep' or 'realtime'")
    config.addinivalue_line("markers", "vcan: needs a real SocketCAN vcan0 (skipped where there is none)")
    config.addinivalue_line("markers", "requirement(*ids): the requirement IDs a test verifies (JUnit properties)")


INCONCLUSIVE = "inconclusive:"


def _inconclusive(item, exc) -> None:
    """A check the rig's timing cannot support: a skip naming the stall and the window, or (--abs-inconclusive
    fail) a failure; recorded as the test's abs_verdict property either way."""
    item.user_properties.append(("abs_verdict", "inconclusive"))
    if item.config.getoption("--abs-inconclusive") == "fail":
        pytest.fail(str(exc), pytrace=False)
    pytest.skip(str(exc))


@pytest.hookimpl(wrapper=True)
def pytest_runtest_setup(item):
    """Requirement IDs as properties; a fixture's check that is inconclusive makes the test so."""
    from plant_hil.testing.rt_timing import Inconclusive

    for m in item.iter_markers("requirement"):
        for req in m.args:
            item.user_properties.append(("requirement", str(req)))
    try:
        return (yield)
    except Inconclusive as exc:
        _inconclusive(item, exc)


def pytest_terminal_summary(terminalreporter) -> None:
    n = [r for r in terminalreporter.stats.get("skipped", ())
         if isinstance(r.longrepr, tuple) and str(r.longrepr[2]).startswith(("Skipped: " + INCONCLUSIVE, INCONCLUSIVE))]
    if n:
        terminalreporter.write_sep("-", f"abs-hil: {len(n)} inconclusive (the rig's own timing; see rt_timing)")
        for r in n:
            terminalreporter.write_line(f"INCONCLUSIVE {r.nodeid}: {str(r.longrepr[2]).removeprefix('Skipped: ')}")


def _settings(config) -> AbsSettings:
    """The options, checked: a bad one is a pytest usage error naming the option and what was expected."""
    path = config.getoption("--abs-ecu-override")
    overrides: dict = {}
    build = None
    if path:
        overrides = _load_override(Path(path))
        build = overrides.pop("ecu", {}).get("build")
        if build and build.partition(":")[0].endswith(".py") and not Path(build.partition(":")[0]).is_absolute():
            build = str((Path(path).parent / build).resolve())  # relative to the override file
        if build:
            from ecu.app import EcuApplication
            from ecu.app4w import FourWheelEcuApplication
            from plant_hil.testing.rig_config import RigError, load_ecu_build

            try:
                load_ecu_build(build, (EcuApplication, FourWheelEcuApplication))
            except RigError as exc:
                raise pytest.UsageError(f"--abs-ecu-override {path}: [ecu] build: {exc}") from None
    bus = config.getoption("--abs-bus")
    if bus is not None:
        _check_bus(bus)
    return AbsSettings(bus, config.getoption("--abs-mode"), config.getoption("--abs-controller"), overrides,
                       Path(path) if path else None, build)


def _load_override(p: Path) -> dict:
    """The override file's tables, each field checked against the ECU's calibration (names, types, ranges)."""
    from ecu.config import load_controller_config
    from ecu.safety import SafetyConfig
    from ecu.typed_config import ConfigError, from_mapping, load_toml

    opt = f"--abs-ecu-override {p}"
    if not p.is_file():
        raise pytest.UsageError(f"{opt}: no such file (expected a TOML file with [controller], [safety], [abs], "
                                "[ecu])")
    try:
        doc = load_toml(p)
    except ConfigError as exc:
        raise pytest.UsageError(f"{opt}: expected {exc.expected}") from None
    unknown = set(doc) - {"controller", "safety", "abs", "ecu"}
    if unknown:
        raise pytest.UsageError(f"{opt}: only [controller], [safety], [abs] (four-channel ECU) and [ecu] tables, "
                                f"got {sorted(unknown)}")
    ecu = doc.get("ecu", {})
    if not isinstance(ecu, dict) or set(ecu) - {"build"} or not isinstance(ecu.get("build", ""), str):
        raise pytest.UsageError(f"{opt}: [ecu] takes one field, build = \"module:Class\" or \"file.py:Class\", "
                                f"got {ecu!r}")
    try:
        load_controller_config(doc.get("controller", {}), source=f"{opt} [controller]")
        from_mapping(SafetyConfig, doc.get("safety", {}), source=f"{opt} [safety]")
        if "abs" in doc:
            from ecu.config4w import load_four_channel_config

            load_four_channel_config(doc["abs"], source=f"{opt} [abs]")
    except ConfigError as exc:
        raise pytest.UsageError(str(exc)) from None
    return doc


def _check_bus(spec: str) -> None:
    """--abs-bus: a spec the rig can open (a bus the rig creates itself, a bare remote/unixdgram/virtual, is
    checked by name only)."""
    from ecu.comms.bus import open_bus, resolve_bus_spec, shutdown_quietly

    try:
        parsed = resolve_bus_spec(spec)
        if spec in ("remote", "unixdgram") or parsed.interface == "virtual":
            return
        shutdown_quietly(open_bus(spec))
    except Exception as exc:  # noqa: BLE001 - whatever the interface raises, the option is what the user fixes
        raise pytest.UsageError(f"--abs-bus {spec}: cannot open it ({exc}); expected a bus spec such as "
                                f"virtual, unixdgram, remote, remote:URL or socketcan:vcan0") from None


def pytest_sessionstart(session) -> None:
    """Bad options fail the session at its start, before any test runs."""
    config = session.config
    if config.getoption("--abs-ecu-override") or config.getoption("--abs-bus") is not None:
        config._abs_settings = _settings(config)


def pytest_collection_modifyitems(config, items) -> None:
    for item in items:
        if not {"abs_rig", "abs_replay", "abs_bus"} & set(getattr(item, "fixturenames", ())):
            continue  # not a rig test: its own skip logic applies
        m = item.get_closest_marker("abs_bus")
        wants_vcan = item.get_closest_marker("vcan") is not None or (
            m is not None and m.args and str(m.args[0]).startswith("socketcan"))
        if wants_vcan and not VCAN_SYS.exists():
            item.add_marker(pytest.mark.skip(reason="no vcan0 here: run it where the kernel has CAN, or in the qemu "
                                                    "guest: tools/vcan_vm.py -- .venv/bin/python -m pytest -m vcan TESTS"))


@pytest.fixture(scope="session")
def abs_settings(pytestconfig) -> AbsSettings:
    cached = getattr(pytestconfig, "_abs_settings", None)
    return cached if cached is not None else _settings(pytestconfig)


class _Hosts:
    """Bus hosts of the session, one per bus spec, started on first use."""

    def __init__(self, workdir: Path):
        self.workdir = workdir
        self.hosts = {}

    def get(self, spec, lockstep: bool):
        from plant_hil.testing.bus_host import BusHost

        key = (spec, lockstep)
        if key not in self.hosts:
            self.hosts[key] = BusHost(spec, workdir=self.workdir, lockstep=lockstep)
        return self.hosts[key]

    def close(self) -> None:
        for h in self.hosts.values():
            h.close()
        self.hosts.clear()


@pytest.fixture(scope="session")
def _abs_hosts(tmp_path_factory):
    hosts = _Hosts(tmp_path_factory.mktemp("abs-bus"))
    try:
        yield hosts
    finally:
        hosts.close()


def _bus_for(request, settings: AbsSettings):
    m = request.node.get_closest_marker("abs_bus")
    return str(m.args[0]) if m is not None and m.args else settings.bus


def _mode_for(request, settings: AbsSettings) -> str:
    m = request.node.get_closest_marker("abs_mode")
    return str(m.args[0]) if m is not None and m.args else settings.mode


@pytest.fixture
def abs_bus(request, abs_settings, _abs_hosts):
    """The bus host this test's rigs use (self-tested on first use: see _self_test)."""
    mode = _mode_for(request, abs_settings)
    host = _abs_hosts.get(_bus_for(request, abs_settings), mode == "lockstep")
    if not getattr(host, "_abs_self_tested", False):
        host._abs_self_tested = True
        _self_test(host, abs_settings, mode, _abs_hosts.workdir / f"self-test-{len(_abs_hosts.hosts)}")
    return host


def _self_test(host, settings: AbsSettings, mode: str, workdir: Path) -> None:
    """Before the first test on a bus: the bus opens, the rig's ECU (as the package builds it: the ECU under
    test is what the tests judge) starts and answers its first periods, and the clocks agree (real time: no frame
    stamped ahead of the rig's clock).  A rig that cannot do that would fail every test for the same reason: the
    session stops here, saying why."""
    from plant_hil.testing.rig import Rig, RigConfig

    why = ""
    try:
        cfg = RigConfig("paper", bus=host.requested, mode=mode, controller=settings.controller, plant="stimulus")
        with Rig(cfg, workdir=workdir, bus_host=host) as rig:
            rig.run_for(0.005 if mode == "lockstep" else 0.05)
            if rig.last("BrakeCmd.EcuMode") is None:
                why = f"the ECU sent no BrakeCmd in its first {rig.now_s * 1e3:.0f} ms"
            why = why or rig.clock_check()
    except Exception as exc:  # noqa: BLE001 - any failure of the rig's own set-up is the reason to stop
        why = f"{type(exc).__name__}: {exc}"
    if why:
        pytest.exit(f"abs-hil self-test on bus {host.spec} ({mode}): {why}", returncode=3)


def _ecu_properties(rig, build: str | None) -> list[tuple[str, str]]:
    """What a test engineer files with a result: the ECU's software version (its UDS identification DID), its
    build and a digest of the calibration it ran with, the mode and the bus."""
    import hashlib

    from ecu.diag.description import load_description

    version = load_description().did_by_name("software_version").value
    cal = hashlib.sha256(rig.ecu_config_path.read_bytes()).hexdigest()[:16]
    default = "ecu.app4w:FourWheelEcuApplication" if rig.four_wheel else "ecu.app:EcuApplication"
    return [("ecu_software_version", version), ("ecu_build", build or default),
            ("ecu_calibration_sha256", cal), ("abs_mode", rig.mode), ("abs_bus", rig.bus_spec)]


def _merge_overrides(settings: AbsSettings, own: dict | None) -> dict:
    from plant_hil.testing.rig_files import deep_merge

    return deep_merge(dict(own or {}), settings.ecu_overrides)  # the command line wins: a broken build is broken


@pytest.fixture
def abs_rig(request, abs_settings, abs_bus, tmp_path):
    """Factory: ``abs_rig(scenario, **RigConfig fields)`` -> a started Rig, closed after the test."""
    from plant_hil.testing.rig import Rig, RigConfig
    from plant_hil.vehicle.scenario4w import is_four_wheel_file

    rigs: list[Rig] = []
    request.node._abs_rigs = rigs
    mode = _mode_for(request, abs_settings)

    def make(scenario, *, reference: bool = False, **kw) -> Rig:
        """``reference=True``: the ECU as the package builds it, without --abs-ecu-override (a golden run)."""
        kw.setdefault("mode", mode)
        kw.setdefault("controller", abs_settings.controller)
        if not reference:
            kw["ecu_overrides"] = _merge_overrides(abs_settings, kw.get("ecu_overrides"))
            kw.setdefault("ecu_build", abs_settings.ecu_build)
            if not is_four_wheel_file(scenario):  # [abs] calibrates the four-channel ECU only
                kw["ecu_overrides"].pop("abs", None)
        cfg = RigConfig(scenario, bus=abs_bus.requested, **kw)
        # A second rig while one still runs gets a bus of its own (two ECUs on one bus would both answer).
        busy = any(r.started and not r.closed for r in rigs)
        rig = Rig(cfg, workdir=tmp_path / f"rig{len(rigs)}", bus_host=None if busy else abs_bus)
        rigs.append(rig)
        rig.start()
        tag = "" if len(rigs) == 1 else f"rig{len(rigs) - 1}_"
        request.node.user_properties.extend((tag + k, v) for k, v in _ecu_properties(rig, cfg.ecu_build))
        return rig

    try:
        yield make
    finally:
        for rig in rigs:
            rig.close()


@pytest.fixture
def abs_replay(request, abs_settings, abs_bus, tmp_path):
    """Factory: ``abs_replay(log, config=..., tolerances=..., ...)`` -> ReplayResult on this test's bus."""
    from plant_hil.testing.replay import replay
    from plant_hil.testing.replay_log import FOUR_WHEEL, RecordedLog, read_log

    def run(log, **kw):
        kw.setdefault("mode", _mode_for(request, abs_settings))
        kw.setdefault("controller", abs_settings.controller)
        kw["ecu_overrides"] = _merge_overrides(abs_settings, kw.get("ecu_overrides"))
        if not isinstance(log, RecordedLog):
            log = read_log(log, by_echo=kw["mode"] == "realtime")
        if log.kind is not FOUR_WHEEL:  # [abs] calibrates the four-channel ECU only
            kw["ecu_overrides"].pop("abs", None)
        kw.setdefault("ecu_build", abs_settings.ecu_build)
        busy = any(r.started and not r.closed for r in getattr(request.node, "_abs_rigs", ()))
        kw.setdefault("bus", abs_bus.requested)
        return replay(log, bus_host=None if busy else abs_bus, workdir=tmp_path / "replay", **kw)
    return run


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item):
    from plant_hil.testing.rt_timing import Inconclusive

    try:
        result = yield
        for rig in getattr(item, "_abs_rigs", ()):
            rig.check_participants()  # an ECU that died after the test's last wait still fails it
            if rig.monitors and not getattr(rig, "_monitors_checked", False):
                rig.check_monitors()
    except Inconclusive as exc:
        _inconclusive(item, exc)
    return result


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item, call):
    report = yield
    if report.failed and report.when == "call":
        for i, rig in enumerate(getattr(item, "_abs_rigs", ())):
            if rig.events:
                report.sections.append((f"abs-hil rig {i} events (rig time, {rig.timebase})",
                                        "\n".join(str(e) for e in rig.events)))
    return report
