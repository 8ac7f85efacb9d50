"""The pytest plugin's options: a bad --abs-ecu-override (TOML syntax, unknown table or field, a value out of its
range, an [ecu] build that cannot load) or an --abs-bus that cannot open is a usage error naming the option and
what was expected, before any test runs; an unknown scenario fails its test in one line."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

TEST = '''
def test_rig(abs_rig):
    abs_rig({scenario!r}).run_for(0.01)
'''


def run_pytest(tmp_path: Path, *args: str, scenario: str = "paper") -> subprocess.CompletedProcess:
    (tmp_path / "test_user.py").write_text(TEST.format(scenario=scenario))
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_user.py",
                           "--abs-bus", "virtual", *args], cwd=tmp_path, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("toml, expected", [
    ("[controller\nperiod_s = 1", r"--abs-ecu-override \S+override.toml: expected valid TOML \(.*\)"),
    ("[vehicle]\nmass_kg = 1", r"--abs-ecu-override \S+: only \[controller\], \[safety\], \[abs\] \(four-channel "
                               r"ECU\) and \[ecu\] tables, got \['vehicle'\]"),
    ("[abs]\nfront_strategy = 'select_high'", r"--abs-ecu-override \S+ \[abs\]: field 'front_strategy'"),
    ("[controller]\nno_such_gain = 1", r"--abs-ecu-override \S+ \[controller\]: field 'no_such_gain'"),
    ("[controller]\nperiod_s = -1.0", r"--abs-ecu-override \S+ \[controller\]: field 'period_s': expected .*"
                                      r"got -1\.0"),
    ("[ecu]\nbuild = 'nowhere.py:Ecu'", r"--abs-ecu-override \S+: \[ecu\] build: ecu build '\S+nowhere.py:Ecu': "
                                        r"no such file"),
    ("[ecu]\nbuild = 'ecu.app:ControllerConfig'", r"\[ecu\] build: .*ControllerConfig is not an "
                                                 r"ecu.app.EcuApplication or ecu.app4w.FourWheelEcuApplication subclass"),
    ("[ecu]\nbuild = 'builds.py:Ecu'\nflash = true", r"\[ecu\] takes one field, build"),
])
def test_a_bad_override_is_a_usage_error(tmp_path, toml, expected):
    (tmp_path / "override.toml").write_text(toml)
    res = run_pytest(tmp_path, "--abs-ecu-override", str(tmp_path / "override.toml"))
    assert res.returncode == 4, res.stdout[-2000:] + res.stderr[-2000:]
    err = res.stderr.strip().splitlines()
    assert err and err[0].startswith("ERROR: --abs-ecu-override"), res.stderr
    assert re.search(expected, err[0]), err[0]
    assert "Traceback" not in res.stderr + res.stdout


def test_a_bus_that_cannot_open_is_a_usage_error(tmp_path):
    (tmp_path / "test_user.py").write_text(TEST.format(scenario="paper"))
    res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_user.py",
                          "--abs-bus", "socketcan:nocan7"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert res.returncode == 4, res.stdout[-2000:]
    assert res.stderr.startswith("ERROR: --abs-bus socketcan:nocan7: cannot open it (") and "nocan7" in res.stderr
    res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_user.py",
                          "--abs-bus", "carrier-pigeon"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert res.returncode == 4 and "--abs-bus carrier-pigeon: cannot open it (unsupported CAN interface" in res.stderr


def test_an_unknown_scenario_fails_its_test_in_one_line(tmp_path):
    res = run_pytest(tmp_path, scenario="no_such_scenario")
    assert res.returncode == 1, res.stdout[-2000:]
    assert "RigError: scenario 'no_such_scenario': no such file; expected" in res.stdout


def test_junit_lists_requirements_and_what_the_ecu_was(tmp_path):
    """@pytest.mark.requirement IDs and the ECU's software version, build and calibration digest are JUnit
    properties of each test; another calibration is another digest."""
    import xml.etree.ElementTree as ET

    (tmp_path / "test_user.py").write_text(
        "import pytest\n\n@pytest.mark.requirement('REQ-X-1', 'REQ-X-2')\n" + TEST.format(scenario="paper"))
    (tmp_path / "override.toml").write_text("[controller]\ntarget_slip = 0.25\n")
    props = []
    for extra in ([], ["--abs-ecu-override", str(tmp_path / "override.toml")]):
        xml = tmp_path / f"junit{len(props)}.xml"
        res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_user.py",
                              "--abs-bus", "virtual", "--junitxml", str(xml), *extra], cwd=tmp_path,
                             capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stdout[-2000:]
        case = next(ET.parse(xml).getroot().iter("testcase"))
        props.append([(p.get("name"), p.get("value")) for p in case.iter("property")])
    for p in props:
        assert [v for k, v in p if k == "requirement"] == ["REQ-X-1", "REQ-X-2"]
        assert dict(p)["ecu_software_version"] == "abs-mmac-hil 0.1.0"  # the ECU's UDS DID 0xF195
        assert dict(p)["abs_mode"] == "lockstep"
    assert dict(props[0])["ecu_calibration_sha256"] != dict(props[1])["ecu_calibration_sha256"]


def test_a_rig_that_cannot_run_stops_the_session_at_its_self_test(tmp_path):
    res = run_pytest(tmp_path, "--abs-mode", "realtime")  # real time on the in-process bus cannot run
    assert res.returncode == 3, res.stdout[-2000:]
    assert "abs-hil self-test on bus virtual:" in res.stdout and "runs lockstep only" in res.stdout
    assert "no tests ran" in res.stdout
