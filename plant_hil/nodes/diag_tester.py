"""The diagnostic tester: a udsoncan client configured from the ECU's diagnostic description, on any rig bus.

``client_config()`` turns ``dbc/abs_diag.toml`` (through ``ecu.diag.description``) into udsoncan's client
configuration: one ``DidCodec`` per DID (the same scaling code the ECU's server uses), the SecurityAccess
algorithm (HMAC with the installation's secret, ``ecu.diag.security``), the snapshot and extended-data sizes.
``open_tester(bus)`` opens the bus with ``ecu.comms.bus.open_bus`` and runs can-isotp's threaded ``CanStack``
under udsoncan's ``PythonIsoTpConnection`` (the tester may use threads; the ECU may not). ``open_tester(bus,
fd=True)``: the bus is CAN FD (the ECU's ``[can] fd = true``), so the physical link is the DBC's FD frames
(DiagReqPhysFd / DiagRespFd, ``ecu.comms.can_fd.on_bus``) with can-isotp in its CAN FD mode, as the ECU's
(``ecu.diag.transport``); functional requests stay single Classical frames.

High-level steps used by ``abs-hil diag`` and the tests: ``read_dids``, ``read_dtcs``, ``dtc_details``,
``clear_dtcs``, ``write_calibration`` (extended session + security + write + read back).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import isotp
import udsoncan
from udsoncan.client import Client
from udsoncan.configs import default_client_config
from udsoncan.connections import PythonIsoTpConnection

from ecu.comms import dbc
from ecu.comms.bus import open_bus, resolve_bus_spec, shutdown_quietly
from ecu.comms.can_fd import fd_open_kwargs, on_bus
from ecu.diag.description import Description, Did, load_description
from ecu.diag.security import SecretError, compute_key, load_secret
from ecu.diag.transport import fd_params

EXTENDED_SESSION = 0x03


class DescribedDidCodec(udsoncan.DidCodec):
    """udsoncan codec of one DID of the description: physical values in, physical values out."""

    def __init__(self, did: Did):
        super().__init__()
        self.did = did

    def encode(self, *values: Any) -> bytes:
        return self.did.encode(values[0] if len(values) == 1 else values)

    def decode(self, payload: bytes) -> Any:
        return self.did.decode(bytes(payload))

    def __len__(self) -> int:
        return self.did.size


def _security_algo(level: int, seed: bytes, params: dict) -> bytes:
    return compute_key(params["secret"], level, bytes(seed), params["key_bytes"])


def client_config(description: Description | None = None, *, secret: bytes | None = None,
                  p2_timeout_s: float = 1.0, p2_star_timeout_s: float = 6.0, request_timeout_s: float = 10.0) -> dict:
    """udsoncan client configuration for this ECU (secret: None = no SecurityAccess algorithm)."""
    d = description or load_description()
    cfg = dict(default_client_config)
    cfg.update({
        "data_identifiers": {did.id: DescribedDidCodec(did) for did in d.dids.values()},
        "security_algo": _security_algo if secret is not None else None,
        "security_algo_params": {"secret": secret, "key_bytes": d.key_bytes} if secret is not None else None,
        "extended_data_size": 1,  # every extended-data record of the description is one byte
        "dtc_snapshot_did_size": 2,
        # Timeouts are the tester's; the ECU answers within P2server = 50 ms, but a loaded 2-core VM can stall
        # a process for tens of ms, so the tester waits longer than the nominal P2client.
        "p2_timeout": p2_timeout_s, "p2_star_timeout": p2_star_timeout_s, "request_timeout": request_timeout_s,
        "use_server_timing": False, "standard_version": 2013,
    })
    return cfg


def isotp_params(description: Description, fd: bool = False) -> dict:
    """can-isotp's parameters of the tester's link (``fd``: the physical link on CAN FD, as the ECU's)."""
    params = {"tx_padding": description.padding, "tx_data_min_length": 8, "stmin": 0, "blocksize": 0,
              "rx_flowcontrol_timeout": 2000, "rx_consecutive_frame_timeout": 2000, "max_frame_size": 4095}
    if fd:
        params.update(fd_params(on_bus(description.physical_request, True)))
    return params


@dataclass
class Tester:
    client: Client
    description: Description
    bus: Any
    stack: Any

    def send_functional(self, payload: bytes) -> None:
        """A single-frame functional request (DiagReqFunc), e.g. b"\\x3e\\x80" (TesterPresent, suppressed)."""
        d = self.description
        tl = isotp.TransportLayerLogic(
            rxfn=lambda timeout: None,
            txfn=lambda m: self.bus.send(__import__("can").Message(arbitration_id=m.arbitration_id, data=m.data,
                                                                    is_extended_id=False)),
            address=isotp.Address(isotp.AddressingMode.Normal_11bits, txid=dbc.frame_id(d.functional_request),
                                  rxid=dbc.frame_id(d.physical_response)),
            params=isotp_params(d))
        tl.send(payload, isotp.TargetAddressType.Functional)
        tl.process(do_rx=False)


@contextlib.contextmanager
def open_tester(bus_spec: str | None = None, *, secret: bytes | None | str = "auto",
                description: Description | None = None, fd: bool = False, **timeouts) -> Iterator[Tester]:
    """A connected udsoncan client on the rig's bus (``open_bus`` spec; None: the rig's default); ``fd``: the bus
    is CAN FD and the ECU's link on it too (``FdBusError`` for a bus that cannot carry FD frames).

    ``secret="auto"`` reads the installation's secret if it is there (needed only for writes/routines)."""
    d = description or load_description()
    if secret == "auto":
        try:
            secret = load_secret()
        except (SecretError, OSError):  # no usable secret: reads still work, writes/routines will be refused
            secret = None
    request, response = on_bus(d.physical_request, fd), on_bus(d.physical_response, fd)
    fd_kwargs: dict[str, Any] = {}
    if fd:
        spec = resolve_bus_spec(bus_spec)
        fd_kwargs = fd_open_kwargs(spec.interface, spec.channel, True)
    bus = open_bus(bus_spec, can_filters=dbc.can_filters(response), **fd_kwargs)
    try:
        addr = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=dbc.frame_id(request),
                             rxid=dbc.frame_id(response))
        stack = isotp.CanStack(bus, address=addr, params=isotp_params(d, fd))
        conn = PythonIsoTpConnection(stack)
        with Client(conn, config=client_config(d, secret=secret, **timeouts)) as client:
            yield Tester(client, d, bus, stack)
    finally:
        shutdown_quietly(bus)


# ---------------------------------------------------------------------------------------------- steps
def read_dids(client: Client, description: Description, names_or_ids) -> dict[str, Any]:
    """Read DIDs by name or number; {name: value}."""
    ids = []
    for x in names_or_ids:
        ids.append(x if isinstance(x, int) else description.did_by_name(x).id)
    resp = client.read_data_by_identifier(ids)
    return {description.dids[i].name: v for i, v in resp.service_data.values.items()}


def read_dtcs(client: Client, status_mask: int = 0xFF) -> list[tuple[int, int]]:
    """[(DTC number, status byte)] of the DTCs matching ``status_mask``."""
    resp = client.get_dtc_by_status_mask(status_mask)
    return [(dtc.id, dtc.status.get_byte_as_int()) for dtc in resp.service_data.dtcs]


def dtc_details(client: Client, description: Description, number: int) -> dict:
    """Status, first-failure snapshot (DID name -> value) and extended data (occurrence, aging, FDC)."""
    snap = client.get_dtc_snapshot_by_dtc_number(number, record_number=description.snapshot_record)
    dtc = snap.service_data.dtcs[0]
    snapshot = {}
    for s in dtc.snapshots:
        snapshot[description.dids[s.did].name] = s.data
    ext = client.get_dtc_extended_data_by_dtc_number(number, record_number=0xFF, data_size=1)
    names = {v: k for k, v in description.ext_records.items()}
    extended = {}
    for e in ext.service_data.dtcs[0].extended_data:
        value = e.raw_data[0]
        if names.get(e.record_number) == "fault_detection_counter" and value > 127:
            value -= 256
        extended[names.get(e.record_number, f"0x{e.record_number:02X}")] = value
    return {"status": dtc.status.get_byte_as_int(), "snapshot": snapshot, "extended": extended}


def clear_dtcs(client: Client, group: int = 0xFFFFFF) -> None:
    client.clear_dtc(group)


def unlock(client: Client, description: Description) -> None:
    client.change_session(EXTENDED_SESSION)
    client.unlock_security_access(description.security_level)


def write_calibration(client: Client, description: Description, name: str, value: float) -> float:
    """Extended session, SecurityAccess, WriteDataByIdentifier, read back; returns the value read back."""
    did = description.did_by_name(name)
    if not did.writable:
        raise ValueError(f"{name}: DID 0x{did.id:04X} is not a calibration value")
    unlock(client, description)
    client.write_data_by_identifier(did.id, value)
    return client.read_data_by_identifier([did.id]).service_data.values[did.id]
