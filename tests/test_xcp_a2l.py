"""The A2L `abs-hil a2l` writes: it parses with pya2ldb (its IF_DATA by the A2ML block the file carries, which
reads it as the XCP A2ML pya2ldb ships does), it
describes what the ECU's slave serves (the same MEASUREMENTs and CHARACTERISTICs, XCP_ON_CAN with the DBC's
identifiers), and every MEASUREMENT / CHARACTERISTIC address, read by SHORT_UPLOAD from the slave and converted
with the A2L's own COMPU_METHOD, is the value the ECU holds."""

from __future__ import annotations

import math
import os
import re
import struct
from pathlib import Path

import pya2l
import pya2l.model as model
import pytest
from pya2l.aml.ifdata_parser import IfDataParser
from test_bus4w import Feeder

from ecu.comms import dbc
from ecu.diag.nvm import NvmStore
from ecu.xcp import bus_budget
from ecu.xcp import protocol as p
from ecu.xcp.memory import DTYPES
from plant_hil.cli.main import main
from tests.diag_util import SteppedEcu

_WHEELS = ("fl", "fr", "rl", "rr")


def expected_value(app, name: str) -> float:
    """What the ECU holds for A2L name ``name``, read from the application itself."""
    four = getattr(app, "abs4", None)
    if hasattr(app.config, name):
        return float(getattr(app.config, name))
    if name in ("ecu_mode", "cycle_count", "overruns"):
        return float(int(app.mode) if name == "ecu_mode" else getattr(app, name))
    if four is None:
        if name == "slip_setpoint":
            return app.ctrl.slip_target
        if name.startswith("v_est_"):
            return app.ctrl.v_est[int(name[6:])]
        return float(app.vehicle_speed_mps if name == "vehicle_speed_mps" else getattr(app.ctrl, name))
    if name in ("reference_speed_mps", "reference_accel_mps2"):
        return float(getattr(four, name))
    m = re.fullmatch(r"v_est_(\w\w)_(\d+)", name)
    if m:
        return four.cores[_WHEELS.index(m.group(1))].v_est[int(m.group(2))]
    m = re.fullmatch(r"(slip|mu_hat|active_model|torque_cmd|pressure_cmd)_(\w\w)(_nm|_bar)?", name)
    assert m, name
    w = _WHEELS.index(m.group(2))
    return float({"slip": four.slip, "mu_hat": four.mu_hat, "active_model": four.active_model,
                  "pressure_cmd": app.pressure_cmd_bar,
                  "torque_cmd": [c.torque_cmd_nm for c in four.cores]}[m.group(1)][w])


def load(path: Path, vendor_aml: bool = False):
    """pya2ldb's database of the A2L; ``vendor_aml``: with its own A2ML block replaced by the XCP A2ML of
    pya2ldb's examples (what a tool that brings its own schema reads it with)."""
    if not vendor_aml:
        return pya2l.import_a2l(str(path), in_memory=True, progress_bar=False, remove_existing=True,
                                loglevel="ERROR")
    aml = (Path(pya2l.__file__).parent / "examples" / "vector.aml").read_text()
    text, n = re.subn(r"/begin A2ML.*?/end A2ML", lambda m: aml, path.read_text(), count=1, flags=re.DOTALL)
    assert n == 1
    with_aml = path.with_name(path.stem + "_vendor_aml.a2l")
    with_aml.write_text(text)
    return pya2l.import_a2l(str(with_aml), in_memory=True, progress_bar=False, remove_existing=True,
                            loglevel="ERROR")


def if_data(db) -> list[dict]:
    """Every IF_DATA section of the A2L, parsed by the database's A2ML."""
    parser = IfDataParser(db, loglevel="ERROR")
    return [parser.parse(item.raw) for item in db.query(model.IfData).all()]


def check(db, app, node) -> None:
    slave = node.xcp
    image = slave.image
    assert {m.name for m in db.query(model.Measurement).all()} == {q.name for q in image.measurements}
    assert {c.name for c in db.query(model.Characteristic).all()} == {q.name for q in image.characteristics}
    assert "struct Protocol_Layer" in db.query(model.AMLSection).first().text  # the file's own A2ML
    xcp = {}
    for parsed in if_data(db):
        for block in parsed["XCP"]:
            xcp.update(block)
    can = xcp["XCP_ON_CAN"][0][1]
    assert can["CAN_ID_MASTER"] == dbc.frame_id("XcpCmd") and can["CAN_ID_SLAVE"] == dbc.frame_id("XcpRes")
    assert can["BAUDRATE"] == dbc.bitrate_bps()
    daq = xcp["DAQ"]
    assert daq[0] == "DYNAMIC" and daq[-1]["TIMESTAMP_SUPPORTED"][:3] == [1000, "SIZE_WORD", "UNIT_1US"]
    assert [e[0] for e in daq[-1]["EVENT"]] == ["1 ms cycle", "10 ms"]
    assert xcp["PROTOCOL_LAYER"][8:10] == [8, 8]
    assert slave.handle(bytes((p.CONNECT, 0)))[0] == p.PID_RES
    compu = {c.name: c for c in db.query(model.CompuMethod).all()}
    rows = [(m.name, m.ecu_address.address, m.datatype, m.conversion, m.lowerLimit, m.upperLimit)
            for m in db.query(model.Measurement).all()]
    layouts = {r.name: r.fnc_values.datatype for r in db.query(model.RecordLayout).all()}
    rows += [(c.name, c.address, layouts[c.deposit], c.conversion, c.lowerLimit, c.upperLimit)
             for c in db.query(model.Characteristic).all()]
    nonzero = 0
    for name, address, dtype, conversion, lower, upper in rows:
        fmt = "<" + DTYPES[dtype]
        r = slave.handle(bytes((p.SHORT_UPLOAD, struct.calcsize(fmt), 0, 0)) + struct.pack("<I", address))
        assert r[0] == p.PID_RES, name
        (raw,) = struct.unpack(fmt, r[1:])
        if conversion == "NO_COMPU_METHOD":
            value, step = float(raw), 0.0
        else:
            cm = compu[conversion]
            assert cm.conversionType == "LINEAR"
            value, step = cm.coeffs_linear.a * raw + cm.coeffs_linear.b, abs(cm.coeffs_linear.a)
        want = expected_value(app, name)
        want = 0.0 if want != want else min(max(want, lower), upper)
        tol = step / 2 + 1e-9 if step else (abs(want) * 1e-6 if dtype.startswith("FLOAT") else 0.0)
        assert math.isclose(value, want, abs_tol=tol + 1e-12), (name, value, want)
        nonzero += value != 0
    assert nonzero >= len(rows) // 3  # the ECU is running: these are not just zeros


def test_quarter_car_a2l(tmp_path):
    out = tmp_path / "abs_ecu.a2l"
    assert main(["a2l", "paper", "--out", str(out)]) == 0
    ecu = SteppedEcu(None, os.urandom(32))
    ecu.speed_mps, ecu.slip, ecu.demand_nm = 25.0, 0.12, 800.0
    ecu.step(300)
    check(load(out), ecu.app, ecu.node)


def test_four_channel_a2l(tmp_path):
    from ecu.diag.node import DiagNode

    out = tmp_path / "abs_ecu_4w.a2l"
    assert main(["a2l", "--out", str(out)]) == 0
    f = Feeder()
    node = DiagNode(nvm=NvmStore(None), secret=os.urandom(32), clock=lambda: 1000.0)
    f.app.attach_diagnostics(node)
    for _ in range(300):
        f.period(w=(100.0, 101.0, 102.0, 103.0))
    check(load(out), f.app, node)


@pytest.mark.parametrize("scenario", ["paper", "paper_4w"])
def test_get_id_names_the_a2l(tmp_path, scenario):
    out = tmp_path / "x.a2l"
    main(["a2l", scenario, "--out", str(out)])
    assert re.search(r"/begin PROJECT (\w+)", out.read_text()).group(1) == ("abs_ecu" if scenario == "paper"
                                                                             else "abs_ecu_4w")


@pytest.mark.parametrize("scenario", ["paper", "paper_4w"])
def test_the_a2ml_block_reads_if_data_as_the_standard_xcp_a2ml_does(tmp_path, scenario):
    """IF_DATA parsed by the A2L's own A2ML equals the parse by the XCP A2ML a tool brings (pya2ldb's example
    of Vector's): every section, every value (the segment's pages, the protocol layer, DAQ, XCP_ON_CAN)."""
    out = tmp_path / "x.a2l"
    assert main(["a2l", scenario, "--out", str(out)]) == 0
    own, vendor = if_data(load(out)), if_data(load(out, vendor_aml=True))
    assert own == vendor
    assert len(own) == 2 and all(section["XCP"] for section in own)


def test_an_fd_scenario_gives_the_xcp_on_can_fd_a2l(tmp_path):
    """With the scenario's ``[can] fd = true`` the A2L is the FD slave's: the FD frames, MAX_CTO / MAX_DTO 64, ODT
    entries of up to 63 bytes, and the CAN_FD block (read by the file's own A2ML) that the slave's CONNECT and
    GET_DAQ_RESOLUTION_INFO agree with."""
    from plant_hil.vehicle.scenario import resolve_scenario_path

    scen = tmp_path / "fd_4w.toml"
    scen.write_text(resolve_scenario_path(Path("paper_4w")).read_text() + "\n[can]\nfd = true\n")
    out = tmp_path / "fd.a2l"
    assert main(["a2l", str(scen), "--out", str(out)]) == 0
    xcp: dict = {}
    for parsed in if_data(load(out)):
        for block in parsed["XCP"]:
            xcp.update(block)
    can = xcp["XCP_ON_CAN"][0][1]
    assert can["CAN_ID_MASTER"] == dbc.frame_id("XcpCmdFd") and can["CAN_ID_SLAVE"] == dbc.frame_id("XcpResFd")
    assert can["CAN_FD"] == [{"MAX_DLC": 64, "CAN_FD_DATA_TRANSFER_BAUDRATE": bus_budget.FD_DATA_BITRATE_BPS}]
    ecu = SteppedEcu(None, os.urandom(32), kind="acm", can_fd=True)
    slave = ecu.node.xcp
    r = slave.handle(bytes((p.CONNECT, 0)))
    assert xcp["PROTOCOL_LAYER"][8:10] == [r[3], struct.unpack_from("<H", r, 4)[0]] == [64, 64]
    assert xcp["DAQ"][8] == slave.daq.max_entry_size == 63
    classic = tmp_path / "classic.a2l"
    assert main(["a2l", "paper_4w", "--out", str(classic)]) == 0
    assert "CAN_FD" not in classic.read_text().split("/end A2ML")[1]
