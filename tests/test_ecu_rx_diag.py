"""The ECU reports rejected frames by cause on the bus (EcuRxDiag), in RejectReason order."""

from __future__ import annotations

from ecu.app import EcuApplication
from ecu.comms import codec
from ecu.config import ControllerConfig


def test_rx_diag_fields_follow_reject_reason_order():
    names = [r.name.lower() for r in sorted(codec.RejectReason)]
    assert list(codec.EcuRxDiag._fields) == names


def test_bad_frames_are_counted_by_cause_in_the_rx_diag_frame():
    app = EcuApplication(ControllerConfig(), "acm")
    good = codec.encode_wheel_speed(100.0, 35.0, 2000.0, True, 0)
    bad_crc = codec.encode_wheel_speed(100.0, 35.0, 2000.0, True, 1)
    bad_crc.data[0] ^= 0xFF
    short = codec.encode_wheel_speed(100.0, 35.0, 2000.0, True, 2)
    short.data = short.data[:5]
    short.dlc = 5
    for msg in (good, bad_crc, bad_crc, short):
        app.on_frame(msg)
    diags = []
    for _ in range(120):
        for out in app.cycle():
            res = codec.decode(out)
            if isinstance(res, codec.EcuRxDiag):
                diags.append(res)
    assert len(diags) == 2  # cycles 0 and 100 (100 ms at 1 ms)
    assert diags[-1].bad_crc == 2 and diags[-1].bad_dlc == 1 and diags[-1].counter_skipped == 0
    assert app.samples == 1, "only the valid frame may reach the controller"
