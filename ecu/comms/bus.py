"""One bus factory for the ECU and the vehicle, chosen by name like python-can's own configuration.

Spec strings (``open_bus(spec)``), ``interface[:channel]``:

* ``unixdgram[:NAME]`` -- the broker-less cross-process bus of ``ecu.comms.unixbus`` (Unix datagram sockets in a
  private per-bus directory; the default on machines without kernel CAN; ``NAME`` defaults to ``abs``);
* ``remote`` -- cross-process bus through a python-can-remote server on loopback (other machines' tools, systems
  without Unix datagram sockets); URL from ``$ABS_REMOTE_URL``, else ``ws://127.0.0.1:54701/``;
* ``remote:ws://127.0.0.1:PORT/`` -- the same with an explicit URL (``ws://`` may be left out);
* ``socketcan:vcan0`` -- kernel SocketCAN (``socketcan`` alone means ``vcan0``; ``socketcan:can0`` a real one);
* ``virtual:NAME`` -- python-can's in-process bus (``virtual`` alone means ``virtual:abs``), single process only;
* any other python-can interface by name, opened through python-can's own configuration: ``pcan:PCAN_USBBUS1``,
  ``kvaser:0``, ``vector:0``, ``slcan:/dev/ttyACM0``, ... (channel as that interface expects it; settings the
  spec does not give, e.g. ``bitrate``, come from ``$CAN_BITRATE`` / ``$CAN_CONFIG`` / python-can's config file
  ``~/can.conf``, ``~/.canrc``, as for ``can.Bus()``).

With ``spec=None``, in this order: ``$CAN_INTERFACE`` / ``$CAN_CHANNEL`` (python-can's variables; channel
defaults as above), then ``$ABS_REMOTE_URL`` (implies remote: whoever set it started a server), then an
``interface`` in python-can's config file, then ``socketcan:vcan0`` if ``/sys/class/net/vcan0`` exists, else
``unixdgram:abs``.

Remote URLs must point at loopback (127.0.0.0/8, ::1, localhost): nothing here sends traffic off the machine
through the network (``udp_multicast`` is refused: it sends through the default route, not loopback).

The remote bus (``ecu.comms.remote_bus``, imported when one is opened) applies ``receive_own_messages`` and
``can_filters`` in the server at connect time and raises on a later ``set_filters()``; its handshake and
``shutdown()`` are bounded (can_remote waits forever for both).
"""

from __future__ import annotations

import ipaddress
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal
from urllib.parse import urlparse

import can
from can.exceptions import CanInitializationError
from can.typechecking import CanFilters

from ecu.comms.errors import BusUnavailableError
from ecu.comms.unixbus_timing import run_channel

#: Interfaces with a default channel here: ``INTERFACES`` (the registry, name -> how to open it, below
#: ``open_bus``). Any other python-can interface (``can.VALID_INTERFACES``, including plugins registered through
#: python-can's ``can.interface`` entry points) is accepted by name with an explicit channel or python-can's
#: configuration.
#: python-can interfaces refused by name (why).
REFUSED_INTERFACES = {"udp_multicast": "it sends through the default route (eth0), not loopback: use unixdgram"}
DEFAULT_INTERFACE = "unixdgram"
DEFAULT_UNIXDGRAM_CHANNEL = "abs"
ENV_CAN_BITRATE = "CAN_BITRATE"
ENV_REMOTE_URL = "ABS_REMOTE_URL"
ENV_CAN_INTERFACE = "CAN_INTERFACE"
ENV_CAN_CHANNEL = "CAN_CHANNEL"
DEFAULT_REMOTE_PORT = 54701  # can_remote.DEFAULT_PORT
DEFAULT_REMOTE_URL = f"ws://127.0.0.1:{DEFAULT_REMOTE_PORT}/"
DEFAULT_SOCKETCAN_CHANNEL = "vcan0"
DEFAULT_VIRTUAL_CHANNEL = "abs"
SYS_CLASS_NET = Path("/sys/class/net")
#: Lockstep on a unixdgram bus: how long a sender waits for room in a receiver's full queue before it drops that
#: receiver (it stopped reading). Longer than a loaded machine's longest descheduling of a reader (~0.5 s seen
#: on 2 shared cores), short enough that a hung logger costs the run one such wait per sender.
LOCKSTEP_TX_BLOCK_S = 2.0


@dataclass(frozen=True)
class BusSpec:
    interface: str  # a python-can interface name (INTERFACES have defaults here)
    channel: str  # URL for remote, interface name for socketcan, queue name for virtual, bus name for unixdgram
    source: str = "argument"  # where the choice came from, for error messages

    def __str__(self) -> str:
        return f"{self.interface}:{self.channel}"


def _env(env: Mapping[str, str] | None) -> Mapping[str, str]:
    return os.environ if env is None else env


def normalise_remote_url(url: str) -> str:
    """``ws://host:port/path`` from ``url`` (``ws://`` optional); host must be loopback, port explicit."""
    raw = url.strip()
    if "://" not in raw:
        raw = "ws://" + raw
    parsed = urlparse(raw)
    if parsed.scheme != "ws":
        raise ValueError(f"remote bus URL {url!r}: only ws:// on loopback is supported")
    host = parsed.hostname or ""
    try:
        port = parsed.port
    except ValueError:
        port = None
    if port is None:
        raise ValueError(f"remote bus URL {url!r}: needs an explicit port, e.g. ws://127.0.0.1:{DEFAULT_REMOTE_PORT}/")
    if not _is_loopback(host):
        raise ValueError(f"remote bus URL {url!r}: host {host!r} is not loopback (127.0.0.1, ::1, localhost)")
    netloc = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    return f"ws://{netloc}{parsed.path or '/'}"


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _default_channel(interface: str, env: Mapping[str, str]) -> str:
    known = INTERFACES.get(interface)
    if known is not None:
        return known.default_channel(env)
    return ""  # python-can's configuration (CAN_CHANNEL, config file) or the interface's own default


def _make_spec(interface: str, channel: str, source: str, env: Mapping[str, str]) -> BusSpec:
    interface = interface.strip().lower()
    if interface in REFUSED_INTERFACES:
        raise ValueError(f"unsupported CAN interface {interface!r} (from {source}): "
                         f"{REFUSED_INTERFACES[interface]}")
    if interface not in INTERFACES and interface not in can.VALID_INTERFACES:
        raise ValueError(
            f"unsupported CAN interface {interface!r} (from {source}); use one of {', '.join(INTERFACES)} or a "
            f"python-can interface ({', '.join(sorted(set(can.VALID_INTERFACES) - set(REFUSED_INTERFACES)))})"
        )
    channel = channel.strip() or _default_channel(interface, env)
    if interface == "remote":
        try:
            channel = normalise_remote_url(channel)
        except ValueError as exc:
            raise ValueError(f"{exc} (from {source})") from None
    return BusSpec(interface, channel, source)


def parse_bus_spec(spec: str, env: Mapping[str, str] | None = None) -> BusSpec:
    """Parse ``interface[:channel]``; a missing channel takes the interface's default (see module doc)."""
    env = _env(env)
    interface, _, channel = spec.strip().partition(":")
    if not interface:
        raise ValueError(f"empty CAN bus spec {spec!r}; expected e.g. remote, socketcan:vcan0, virtual:abs")
    return _make_spec(interface, channel, f"bus spec {spec!r}", env)


def resolve_bus_spec(spec: str | None = None, env: Mapping[str, str] | None = None,
                     sys_class_net: Path = SYS_CLASS_NET, config_file: str | Path | Literal[True] | None = None) -> BusSpec:
    """The bus to open: ``spec`` if given, else environment, else the machine's default (see module doc).

    ``config_file``: python-can's config file to consult (``True``: python-can's default locations; ``None``,
    the default: the default locations only when ``env`` is the process environment).
    """
    if config_file is None and env is None:
        config_file = True
    env = _env(env)
    if spec:
        return parse_bus_spec(spec, env)
    iface = env.get(ENV_CAN_INTERFACE, "").strip()
    if iface:
        return _make_spec(iface, env.get(ENV_CAN_CHANNEL, ""), f"${ENV_CAN_INTERFACE}={iface!r}", env)
    url = env.get(ENV_REMOTE_URL, "").strip()
    if url:
        return _make_spec("remote", url, f"${ENV_REMOTE_URL}", env)
    if config_file is not None:
        file_cfg = _file_config(config_file)
        if file_cfg.get("interface"):
            return _make_spec(str(file_cfg["interface"]), str(file_cfg.get("channel") or ""),
                              "python-can's config file", env)
    if (sys_class_net / DEFAULT_SOCKETCAN_CHANNEL).exists():
        return BusSpec("socketcan", DEFAULT_SOCKETCAN_CHANNEL, f"default ({sys_class_net}/vcan0 exists)")
    return BusSpec(DEFAULT_INTERFACE, DEFAULT_UNIXDGRAM_CHANNEL, f"default (no {sys_class_net}/vcan0)")


def _file_config(config_file: str | Path | Literal[True]) -> dict[str, Any]:
    """python-can's config file section ``[default]`` (``~/can.conf``, ``~/.canrc``, ... or the given path)."""
    from can.util import load_file_config

    try:
        return dict(load_file_config(None if config_file is True else config_file))
    except Exception:  # noqa: BLE001 - an unreadable config file is python-can's to report when it opens the bus
        return {}


def private_run_spec(spec: str, lockstep: bool = False) -> str:
    """A run's own bus: ``unixdgram`` without a channel becomes ``unixdgram:abs-run-<pid>-<random>-bus`` (so that
    runs on one machine never share a bus by accident). The name ends in letters: log writers take a channel
    number from a name's trailing digits (python-can's ``channel2int``), and BLF's is 16 bits, so a name ending
    in ``...b6175122`` made converting the run's bus.log to BLF fail; this one is channel 1 in .asc and .blf,
    as a candump log's ``can0`` is. In lockstep every unixdgram channel, the run's own or one the user named
    (``unixdgram:NAME``), gets ``?tx_block_s=2``: a sender waits (up to 2 s) for room in a full receive queue
    instead of dropping, so the recorder and any other listener on the channel log every frame of a fast run and
    the run goes at the pace of its slowest participant; one that takes nothing for the whole wait is dropped
    from the run, counted (``ecu.comms.unixbus``). Every other spec is returned unchanged."""
    iface, sep, channel = spec.strip().partition(":")
    if iface.strip().lower() != "unixdgram":
        return spec
    # the name, the lockstep wait and a timed bus's run defaults (?bitrate=): ecu.comms.unixbus_timing.run_channel
    name = f"abs-run-{os.getpid()}-{os.urandom(4).hex()}-bus"
    return f"unixdgram:{run_channel(channel.strip(), name, LOCKSTEP_TX_BLOCK_S if lockstep else 0.0)}"


def release_run_spec(spec: str) -> None:
    """After a run on ``private_run_spec(...)``'s bus, with every participant gone: remove its unixdgram channel
    (sockets a killed participant left, the directory). Nothing for any other spec."""
    iface, _, channel = spec.strip().partition(":")
    if iface.strip().lower() == "unixdgram" and channel.startswith("abs-run-"):
        from ecu.comms.unixbus_dir import remove_channel

        remove_channel(channel)


def sender_wait_s(spec: BusSpec) -> float:
    """How long a sender on ``spec`` may wait for one receiver's room (``tx_block_s``; 0: senders never wait)."""
    if spec.interface != "unixdgram":
        return 0.0
    from ecu.comms.unixbus_dir import split_channel

    try:
        return max(0.0, float(split_channel(spec.channel)[1].get("tx_block_s", 0)))
    except ValueError:
        return 0.0  # the bus itself reports a bad option when it opens


def senders_wait(spec: BusSpec) -> bool:
    """Whether a full receive queue makes senders on ``spec`` wait instead of dropping: a unixdgram channel with
    ``tx_block_s`` > 0, as a lockstep run's own bus (``private_run_spec``), which every participant opens. A
    listener there loses nothing when it falls behind, so it needs no reader thread of its own."""
    return sender_wait_s(spec) > 0


#: User-space receive queue (frames) of listeners (recorder, dashboard) on a unixdgram bus.
LISTENER_RX_QUEUE = 2_000_000


def listener_spec(spec: str) -> str:
    """``spec`` for a participant that only listens and may stall (recorder, dashboard): on a unixdgram bus it
    gets a reader thread and a large receive queue (``rx_queue_size``); other specs are returned unchanged. The
    recorder does without it where senders wait (``senders_wait``); the dashboard keeps it there too: it works in
    batches, and the large queue spares the lockstep pair the wait (one paper run each: loop 1.33 s with the
    thread, 1.74 s without)."""
    iface, _, channel = spec.strip().partition(":")
    if iface.strip().lower() != "unixdgram" or "rx_queue_size=" in channel:
        return spec
    channel = channel or DEFAULT_UNIXDGRAM_CHANNEL
    return f"unixdgram:{channel}{'&' if '?' in channel else '?'}rx_queue_size={LISTENER_RX_QUEUE}"


def open_bus(spec: str | None = None, *, receive_own_messages: bool = False,
             can_filters: CanFilters | None = None, connect_timeout_s: float = 5.0, bitrate: int | None = None,
             **kwargs: Any) -> can.BusABC:
    """Open the bus named by ``spec`` (see ``resolve_bus_spec``). Filters are applied at creation.

    ``bitrate`` (and any other ``kwargs``) go to python-can; unset, python-can's configuration supplies them
    (``$CAN_BITRATE``, ``$CAN_CONFIG``, config file). Raises ``BusUnavailableError`` (a
    ``can.CanInitializationError``) naming the bus and the fix.
    """
    bus_spec = resolve_bus_spec(spec)
    filters = list(can_filters) if can_filters else None
    if bitrate is not None:
        kwargs["bitrate"] = int(bitrate)
    known = INTERFACES.get(bus_spec.interface)
    if known is not None:
        return known.open(bus_spec, receive_own_messages, filters, kwargs, connect_timeout_s)
    return _open_generic(bus_spec, receive_own_messages, filters, kwargs)


def _open_remote(spec: BusSpec, receive_own_messages: bool, filters: CanFilters | None, kwargs: dict[str, Any],
                 connect_timeout_s: float) -> can.BusABC:
    # imported here: can_remote costs every process ~50 ms at start, and most never open a remote bus
    from ecu.comms.remote_bus import RemoteLoopbackBus

    return RemoteLoopbackBus(spec.channel, receive_own_messages=receive_own_messages, can_filters=filters,
                             connect_timeout_s=connect_timeout_s, server_hint=server_hint(spec.channel))


def server_hint(url: str) -> str:
    """How to start the server a remote bus at ``url`` connects to (its errors end with this)."""
    port = urlparse(url).port or DEFAULT_REMOTE_PORT
    return (f"start one with `python -m plant_hil.nodes.bus_server --port {port}` (or `python -m can_remote "
            f"--interface virtual --channel abs --host 127.0.0.1 --port {port}`), or point "
            f"${ENV_REMOTE_URL} / the bus spec at the running server")


def _open_virtual(spec: BusSpec, receive_own_messages: bool, filters: CanFilters | None, kwargs: dict[str, Any],
                  connect_timeout_s: float) -> can.BusABC:
    return can.Bus(interface="virtual", channel=spec.channel, receive_own_messages=receive_own_messages,
                   can_filters=filters)


def _open_unixdgram(spec: BusSpec, receive_own_messages: bool, filters: CanFilters | None, kwargs: dict[str, Any],
                    connect_timeout_s: float) -> can.BusABC:
    # directly: works even where the can.interface entry point is not installed yet
    from ecu.comms.unixbus import UnixDatagramBus

    kwargs.pop("bitrate", None)
    try:
        return UnixDatagramBus(spec.channel, can_filters=filters, receive_own_messages=receive_own_messages,
                               **kwargs)
    except (CanInitializationError, ValueError) as exc:
        raise BusUnavailableError(f"unixdgram:{spec.channel} (from {spec.source}): {exc}") from exc


def _open_generic(spec: BusSpec, receive_own_messages: bool, filters: CanFilters | None,
                  kwargs: dict[str, Any]) -> can.BusABC:
    """Any python-can interface, through ``can.Bus`` (which merges python-can's env and config file)."""
    config = dict(kwargs, interface=spec.interface, receive_own_messages=receive_own_messages,
                  can_filters=filters)
    if spec.channel:
        config["channel"] = spec.channel
    try:
        return can.Bus(**config)
    except Exception as exc:  # noqa: BLE001 - drivers raise anything (kvaser without canlib: NameError)
        raise BusUnavailableError(f"{spec.interface}:{spec.channel or '<default channel>'} (from {spec.source}) "
                                  f"failed to open through python-can: {type(exc).__name__}: {exc}") from exc


def _dbc_bitrate() -> int:
    from . import dbc  # the bus contract's bit rate (its Baudrate attribute)
    try:
        return dbc.bitrate_bps()
    except dbc.DbcError:
        return dbc.DEFAULT_BITRATE_BPS


def _open_socketcan(spec: BusSpec, receive_own_messages: bool, filters: CanFilters | None,
                    kwargs: dict[str, Any] | None = None,
                    connect_timeout_s: float = 0.0) -> can.BusABC:
    if spec.channel.startswith("vcan"):
        how = (f"create it with: sudo modprobe vcan && sudo ip link add dev {spec.channel} type vcan && "
               f"sudo ip link set up {spec.channel}; or use the unixdgram bus (CAN_INTERFACE=unixdgram)")
    else:
        how = (f"is the adapter plugged in and its driver loaded? bring it up with: sudo ip link set "
               f"{spec.channel} up type can bitrate {_dbc_bitrate()}")
    if not (SYS_CLASS_NET / spec.channel).exists():
        raise BusUnavailableError(f"socketcan:{spec.channel} (from {spec.source}): no network interface "
                                  f"{SYS_CLASS_NET / spec.channel}; {how}")
    try:
        return can.Bus(interface="socketcan", channel=spec.channel, receive_own_messages=receive_own_messages,
                       can_filters=filters, **(kwargs or {}))
    except (OSError, CanInitializationError) as exc:
        raise BusUnavailableError(f"socketcan:{spec.channel} (from {spec.source}) failed to open: {exc}; "
                                  f"{how}") from exc


@dataclass(frozen=True)
class BusInterface:
    """An interface with defaults here: its default channel (from the environment) and how to open it."""

    default_channel: Callable[[Mapping[str, str]], str]
    open: Callable[..., can.BusABC]  # (spec, receive_own_messages, filters, kwargs, connect_timeout_s)


#: The registry of interfaces with defaults here (the only list of them; the first is the default bus).
INTERFACES: dict[str, BusInterface] = {
    "unixdgram": BusInterface(lambda env: DEFAULT_UNIXDGRAM_CHANNEL, _open_unixdgram),
    "remote": BusInterface(lambda env: env.get(ENV_REMOTE_URL, "").strip() or DEFAULT_REMOTE_URL, _open_remote),
    "socketcan": BusInterface(lambda env: DEFAULT_SOCKETCAN_CHANNEL, _open_socketcan),
    "virtual": BusInterface(lambda env: DEFAULT_VIRTUAL_CHANNEL, _open_virtual),
}


def shutdown_quietly(bus: can.BusABC) -> None:
    """Shut ``bus`` down at the end of a run; a bus that is already gone (server killed) is not an error here."""
    try:
        bus.shutdown()
    except Exception:  # noqa: BLE001 - the run's outcome has been decided; the bus loss is reported by the caller
        pass
