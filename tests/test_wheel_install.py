"""The package as a user installs it: a wheel built from this checkout, installed into a fresh venv
(no system site-packages, not editable), run from an empty folder: ``abs-hil``, ``abs-hil run --lockstep``,
``abs-hil compare paper`` and a one-test pytest file through the installed ``abs_hil`` plugin.

The dependencies are not downloaded again: the fresh venv sees a folder of links to this venv's installed
distributions *minus this project* (its editable finder, ``.pth`` and dist-info left out), so ``ecu`` and
``plant_hil`` can only come from the wheel; the test checks that they do. The wheel is built by pip from a copy
of the tree (pip's build isolation fetches setuptools once, from its cache afterwards), so a stale ``build/``
in the checkout cannot leak into it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
OWN = ("ecu", "plant_hil", "abs_mmac_hil", "__editable__", "_abs_mmac_hil", "__pycache__")
_IGNORE_ANYWHERE = shutil.ignore_patterns("*.egg-info", "__pycache__", ".pytest_cache", ".mypy_cache", ".ruff_cache",
                                         ".hypothesis", ".cache", "*.so")  # the wheel builds its own kernels
KERNELS = ("ecu/comms/_native/frame_kernel", "ecu/comms/_native/wire_kernel", "ecu/core/_native/controller_kernel",
           "ecu/core/_native/estimator_kernel", "ecu/core/_native/reference_kernel",
           "ecu/core/_native/four_channel_kernel", "ecu/core/_native/peak_seek_kernel",
           "plant_hil/vehicle/_native/quarter_car_kernel", "plant_hil/vehicle/_native/four_wheel_kernel",
           "ecu/xcp/_native/dto_kernel", "ecu/comms/_native/datagram_kernel")
_IGNORE_AT_TOP = {".venv", ".git", "build", "dist", "runs", "out"}  # at the top only: plant_hil/runs is a package


def COPY_IGNORE(folder: str, names: list[str]) -> set[str]:
    """What the copy leaves out: caches anywhere, the checkout's own outputs and venv at its top."""
    top = _IGNORE_AT_TOP.intersection(names) if Path(folder).resolve() == REPO else set()
    return set(_IGNORE_ANYWHERE(folder, names)) | top

pytestmark = pytest.mark.slow

PLUGIN_TEST = '''
from plant_hil.testing import sig


def test_abs_cuts_torque_on_the_packaged_paper_scenario(abs_rig):
    rig = abs_rig("paper")  # a packaged scenario, by name
    hit = rig.wait_for(sig("BrakeCmd.AbsActive") == 1, within_s=1.5)
    assert 0.0 <= hit.time_s <= 1.5
'''


def _run(cmd: list[str], cwd: Path, env: dict[str, str], timeout_s: float) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout_s)
    assert proc.returncode == 0, f"{' '.join(cmd)} in {cwd}: exit {proc.returncode}\n{proc.stdout[-3000:]}\n" \
                                 f"{proc.stderr[-3000:]}"
    return proc


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("wheel")
    src = root / "src"
    shutil.copytree(REPO, src, ignore=COPY_IGNORE)
    wheels = root / "wheels"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "ABS_DBC", "ABS_DIAG")}
    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--disable-pip-version-check", "-w", str(wheels),
          str(src)], root, env, 600)
    (whl,) = wheels.glob("abs_mmac_hil-*.whl")
    names = set(zipfile.ZipFile(whl).namelist())
    for need in ("ecu/data/abs.dbc", "ecu/data/abs_diag.toml", "ecu/py.typed", "plant_hil/py.typed",
                 "plant_hil/data/scenarios/paper.toml", "plant_hil/data/faults/soak.toml",
                 "plant_hil/data/sweeps/latency.toml"):
        assert need in names, f"{whl.name} lacks {need}"
    stubs = [k + ".pyi" for k in KERNELS if k.startswith("ecu/")]  # the ECU's kernels' type stubs (PEP 561)
    assert all(s in names for s in stubs), f"{whl.name} lacks {[s for s in stubs if s not in names]}"
    for name in ("abs.dbc", "abs_diag.toml"):  # the wheel's copy is the checkout's dbc/ file, byte for byte
        assert zipfile.ZipFile(whl).read(f"ecu/data/{name}") == (REPO / "dbc" / name).read_bytes(), name

    venv = root / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], root, env, 120)
    vpy = venv / "bin" / "python"
    site = Path(subprocess.check_output([str(vpy), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                        text=True).strip())
    # this venv's dependencies without this project, through one .pth line
    deps = root / "deps"
    deps.mkdir()
    here = Path(sysconfig.get_paths()["purelib"])
    for entry in here.iterdir():
        if entry.name.startswith(OWN) or entry.suffix == ".pth":
            continue
        (deps / entry.name).symlink_to(entry)
    (site / "_abs_deps.pth").write_text(f"{deps}\n")
    # this venv's pip installs into the new one (pip >= 22.3: --python), the wheel only
    _run([sys.executable, "-m", "pip", "--python", str(vpy), "install", "-q", "--no-deps", "--no-index",
          "--disable-pip-version-check", str(whl)], root, env, 300)
    home = root / "empty"
    home.mkdir()
    return {"venv": venv, "site": site, "cwd": home, "root": root, "wheel_names": names}


def _env(installed) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "ABS_DBC", "ABS_DIAG", "VIRTUAL_ENV")}
    env["PATH"] = f"{installed['venv'] / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    return env


def test_packages_and_data_come_from_the_wheel(installed):
    vpy = installed["venv"] / "bin" / "python"
    code = ("import json, ecu, plant_hil, ecu.comms.dbc as d, plant_hil.data as pd; "
            "print(json.dumps([ecu.__file__, plant_hil.__file__, str(d.dbc_path()), str(pd.scenario_path('paper'))]))")
    out = json.loads(_run([str(vpy), "-c", code], installed["cwd"], _env(installed), 120).stdout)
    for f in out:
        assert Path(f).resolve().is_relative_to(installed["site"].resolve()), f"{f} is not from the installed wheel"
        assert not Path(f).resolve().is_relative_to(REPO), f


def test_the_wheel_builds_and_runs_its_compiled_kernels(installed):
    """setup.py builds the kernels as optional extensions: where a compiler is, the wheel must carry them, and the
    installed package must run them (not fall back to the Python references unnoticed)."""
    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if shutil.which(cc) is None:
        pytest.skip(f"no C compiler ({cc}): the wheel is pure Python and runs the Python references")
    names = installed["wheel_names"]
    for k in KERNELS:
        assert any(n.startswith(k + ".") and n.endswith(".so") for n in names), f"the wheel lacks {k}"
    vpy = installed["venv"] / "bin" / "python"
    code = ("import json; from ecu.kernels import kernels; from plant_hil.vehicle import four_wheel, model; "
            "from plant_hil.vehicle._native import quarter_car_kernel as q; "
            "print(json.dumps([{**kernels(), 'quarter_car': model.KERNEL, "
            "'four_wheel': four_wheel.KERNEL}, q.__file__]))")
    env = {k: v for k, v in _env(installed).items() if k != "ABS_HIL_KERNELS"}
    ran, so = json.loads(_run([str(vpy), "-c", code], installed["cwd"], env, 120).stdout)
    assert set(ran.values()) == {"compiled"}, ran
    assert Path(so).resolve().is_relative_to(installed["site"].resolve()), so


def test_abs_hil_without_arguments_from_an_empty_folder(installed):
    cwd = installed["cwd"] / "default"
    cwd.mkdir()
    proc = _run([str(installed["venv"] / "bin" / "abs-hil")], cwd, _env(installed), 600)
    summary = json.loads((cwd / "runs" / "paper_4w-realtime" / "summary.json").read_text())  # the four-wheel rig
    assert summary["stop_time_s"] is not None and summary["vehicle"] == "four_wheel", proc.stdout
    assert "stopped in" in proc.stdout


def test_abs_hil_run_lockstep_from_an_empty_folder(installed):
    cwd = installed["cwd"] / "lockstep"
    cwd.mkdir()
    from plant_hil.runs.dbc_link4w import DbcLink4W
    from plant_hil.runs.offline4w import simulate_4w
    from plant_hil.vehicle.scenario4w import load_scenario4w

    _run([str(installed["venv"] / "bin" / "abs-hil"), "run", "--lockstep", "--no-figures"], cwd, _env(installed), 600)
    summary = json.loads((cwd / "runs" / "paper_4w-lockstep" / "summary.json").read_text())
    sc = load_scenario4w("paper_4w")  # the installed package's run equals this tree's offline run through the DBC
    assert summary["stop_distance_m"] == simulate_4w(sc, "acm", link=DbcLink4W(sc.run.control_period_s)).summary[
        "stop_distance_m"]


def test_abs_hil_compare_by_packaged_name(installed):
    cwd = installed["cwd"] / "compare"
    cwd.mkdir()
    proc = _run([str(installed["venv"] / "bin" / "abs-hil"), "compare", "paper", "--out", "c"], cwd,
                _env(installed), 600)
    assert "86.8" in proc.stdout  # README's PI of the paper scenario
    assert (cwd / "c" / "table1.json").is_file()


def test_unknown_name_lists_the_packaged_ones(installed):
    proc = subprocess.run([str(installed["venv"] / "bin" / "abs-hil"), "compare", "no_such_scenario"],
                          cwd=installed["cwd"], env=_env(installed), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    assert "packaged scenario name" in proc.stderr and "paper" in proc.stderr, proc.stderr


def test_pytest_plugin_of_the_installed_package(installed):
    cwd = installed["cwd"] / "hil"
    cwd.mkdir()
    (cwd / "test_one.py").write_text(PLUGIN_TEST)
    # the default bus, as a user runs it: the ECU is a process of the installed package
    proc = _run([str(installed["venv"] / "bin" / "python"), "-m", "pytest", "-q", "-p", "no:cacheprovider",
                 "test_one.py"], cwd, _env(installed), 600)
    assert "1 passed" in proc.stdout


def test_the_checkout_reads_the_one_copy_of_the_bus_contract_in_dbc():
    """In a checkout (the editable install the suite runs from) the DBC and the diagnostic description are read
    from the top-level dbc/, and the package holds no second copy to keep in step."""
    from ecu.comms import dbc
    from ecu.data import data_path
    from ecu.diag import description

    for name in ("abs.dbc", "abs_diag.toml"):
        assert data_path(name) == REPO / "dbc" / name
        assert not (REPO / "ecu" / "data" / name).exists()
    assert dbc.DEFAULT_DBC_PATH == REPO / "dbc" / "abs.dbc"
    assert description.DEFAULT_DIAG_PATH == REPO / "dbc" / "abs_diag.toml"
