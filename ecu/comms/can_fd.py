"""Whether the rig's bus is CAN FD (``[can] fd`` of the ECU's TOML) and whether the bus named can carry FD frames.

Classical CAN is the contract (``dbc/abs.dbc``: BusType CAN); its FD frames (``ecu.comms.dbc.fd_frames``,
VFrameFormat StandardCAN_FD) are sent only when ``[can] fd = true``, in place of their Classical counterparts
(``FD_REPLACES``). ``fd_open_kwargs`` refuses a bus that cannot carry them with one line naming the fix: a timed
unixdgram bus without a data bit rate, a SocketCAN interface whose MTU is a Classical CAN one (16, not 72).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from ecu.comms.errors import BusError
from ecu.comms.unixbus_dir import split_channel

#: The MTU of a SocketCAN interface that carries CAN FD frames (``struct canfd_frame``: 8 + 64 bytes).
CANFD_MTU = 72
#: The DBC's FD frame -> the Classical frame it replaces on an FD bus (the four wheels' status; the ISO-TP link's
#: physical request and response: ISO 15765-2 with 64-byte frames; functional requests stay single Classical frames;
#: the XCP slave's command and response frames: XCP on CAN FD, MAX_CTO = MAX_DTO = 64).
FD_REPLACES = {"AbsWheelStatusFd": "AbsWheelStatus", "DiagReqPhysFd": "DiagReqPhys", "DiagRespFd": "DiagResp",
               "XcpCmdFd": "XcpCmd", "XcpResFd": "XcpRes"}
SYS_CLASS_NET = Path("/sys/class/net")


@dataclasses.dataclass(frozen=True)
class CanConfig:
    """The ``[can]`` table: the frame formats the rig's bus carries."""

    fd: bool = dataclasses.field(default=False, metadata={
        "source": "dbc/abs.dbc (BusType CAN): Classical CAN is the contract; its CAN FD frames (VFrameFormat "
                  "StandardCAN_FD) only where the bus is CAN FD"})


class FdBusError(BusError, ValueError):
    """``[can] fd = true`` on a bus that cannot carry CAN FD frames."""


def fd_open_kwargs(interface: str, channel: str, fd: bool, sys_class_net: Path = SYS_CLASS_NET) -> dict[str, Any]:
    """python-can's keyword arguments that open ``interface:channel`` for CAN FD (``fd=True``) when ``fd``, else
    none; ``FdBusError`` for a bus that cannot carry FD frames."""
    if not fd:
        return {}
    where = f"[can] fd = true on {interface}:{channel}"
    if interface == "unixdgram":
        opts = split_channel(channel)[1]
        if "bitrate" in opts and "data_bitrate" not in opts:
            raise FdBusError(f"{where}: a timed Classical CAN bus; add a data phase (&data_bitrate=2M) or set "
                             f"[can] fd = false")
        return {}
    if interface in ("virtual", "remote"):
        return {}  # no physical layer: every frame format passes
    if interface == "socketcan":
        mtu_file = sys_class_net / channel / "mtu"
        try:
            mtu = int(mtu_file.read_text().strip())
        except (OSError, ValueError):
            mtu = CANFD_MTU  # no such interface: opening it names the problem
        if mtu < CANFD_MTU:
            raise FdBusError(f"{where}: its MTU is {mtu} (Classical CAN); set it to {CANFD_MTU} with: sudo ip link "
                             f"set {channel} down && sudo ip link set {channel} mtu {CANFD_MTU} && sudo ip link set "
                             f"{channel} up")
    return {"fd": True}


def replaced_frames(fd: bool) -> dict[str, str]:
    """Classical frame -> the FD frame sent in its place (empty on a Classical bus)."""
    return {classic: fd_name for fd_name, classic in FD_REPLACES.items()} if fd else {}


def on_bus(name: str, fd: bool) -> str:
    """The frame sent in place of Classical frame ``name`` on the rig's bus: its FD frame when ``fd`` and the DBC
    has one, else ``name``."""
    return replaced_frames(fd).get(name, name)


def listener_open_kwargs(interface: str) -> dict[str, Any]:
    """A listener (the recorder, the dashboard) on SocketCAN receives CAN FD frames too, as ``candump`` does
    (python-can's ``fd=True``: CAN_RAW_FD_FRAMES; receiving only, so a Classical interface is unchanged)."""
    return {"fd": True} if interface == "socketcan" else {}
