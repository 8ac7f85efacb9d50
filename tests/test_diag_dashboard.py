"""The dashboard's DTC panel: DTC lists read off the bus passively (can-isotp listen mode) whenever a tester
reads them, from the real frames of the ECU's diagnostic link."""

from __future__ import annotations

from diag_util import SteppedEcu, make_client, write_secret

from ecu.diag import dtc as D
from plant_hil.dashboard.bus_listener import BusListener
from plant_hil.nodes.diag_tester import read_dtcs


class Sink:
    def __init__(self):
        self.dtcs = []

    def log_columns(self, t, cols):
        pass

    def log_switches(self, ev, exact=None):
        pass

    def log_dtcs(self, t, text):
        self.dtcs.append((t, text))


def test_dtc_panel_shows_what_a_tester_read(tmp_path):
    sink = Sink()
    listener = BusListener(sink, wheel_radius_m=0.344)
    ecu = SteppedEcu(None, write_secret(tmp_path / "s"))
    client = make_client(ecu, None)
    conn = client.conn
    orig_rx = conn._rx

    def rx(timeout):  # every ECU response frame is also seen by the dashboard
        m = orig_rx(timeout)
        if m is not None:
            import can

            listener.handle(can.Message(arbitration_id=m.arbitration_id, data=m.data, is_extended_id=False))
        return m

    conn.tl.rxfn = rx
    ecu.speed_mps = 20.0
    ecu.step(20)
    assert read_dtcs(client, D.CDTC) == [] and sink.dtcs[-1][1].startswith("no DTC")
    ecu.sensor = False
    ecu.step(20)
    ecu.corrupt_crc = False
    read_dtcs(client, 0x2F)
    text = sink.dtcs[-1][1]
    assert "0x403131 wheel_speed_signal_lost" in text and "confirmed" in text
    ecu.sensor, ecu.corrupt_crc = True, True
    ecu.step(10)
    read_dtcs(client, 0x2F)  # two DTCs: a multi-frame response, reassembled without flow control of our own
    assert "e2e_crc_error" in sink.dtcs[-1][1] and "wheel_speed_signal_lost" in sink.dtcs[-1][1]
    assert listener._dtc_sniffer.lists_seen == 3


def test_dtc_panel_reads_the_fd_link_of_an_ecu_on_can_fd(tmp_path):
    """On a CAN FD bus the ECU answers on DiagRespFd (64-byte frames with BRS): the panel reads those too."""
    import can

    from ecu.comms import dbc

    sink = Sink()
    listener = BusListener(sink, wheel_radius_m=0.344)
    ecu = SteppedEcu(None, write_secret(tmp_path / "s"), can_fd=True)
    assert ecu.node.link.resp_id == dbc.frame_id("DiagRespFd")
    client = make_client(ecu, None)
    conn = client.conn
    orig_rx = conn._rx
    seen = []

    def rx(timeout):
        m = orig_rx(timeout)
        if m is not None:
            seen.append(m)
            listener.handle(can.Message(arbitration_id=m.arbitration_id, data=m.data, is_extended_id=False,
                                        is_fd=True, dlc=len(m.data)))
        return m

    conn.tl.rxfn = rx
    ecu.speed_mps = 20.0
    ecu.step(20)
    ecu.sensor = False
    ecu.step(20)
    ecu.sensor, ecu.corrupt_crc = True, True
    ecu.step(10)
    read_dtcs(client, 0x2F)
    assert seen and all(m.arbitration_id == dbc.frame_id("DiagRespFd") for m in seen)
    text = sink.dtcs[-1][1]
    assert "wheel_speed_signal_lost" in text and "e2e_crc_error" in text, text
    assert listener._dtc_sniffer.lists_seen == 1
