"""The timed mode of a ``unixdgram`` bus (``ecu.comms.unixbus``): its channel options and its per-sender account.

Channel options (``unixdgram:NAME?bitrate=500000&data_bitrate=2000000``):

* ``bitrate`` -- nominal bit rate, bit/s (1..1000000; ``500k``, ``1M`` accepted). Without it the bus is untimed:
  a frame arrives as soon as it is sent, as before;
* ``data_bitrate`` -- FD data-phase bit rate (>= ``bitrate``): makes the bus an FD bus; without it an FD frame is
  refused (``tx_rejected``) as a Classical controller would refuse it;
* ``sample_point``, ``data_sample_point`` -- fraction of a bit (0.5..1; defaults 0.875 and 0.75), where the bit
  rate switches in a BRS frame (``ecu.comms.frame_time``);
* ``wire`` -- ``delay`` (default): frames are serialised on the shared wire (``ecu.comms.wire``: arbitration by
  identifier, delivery at the end of the frame, ``send`` returns then); ``count``: every frame's wire time is
  measured and accounted but nothing waits (lockstep runs, whose period protocol must stay what it is);
* ``untimed_ids`` -- hexadecimal identifiers (``6E0,700``) that take no wire time: rig-only frames no vehicle bus
  carries. Counted apart (``untimed_frames``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ecu.comms.frame_time import BitTiming

TIMING_OPTIONS = ("bitrate", "data_bitrate", "sample_point", "data_sample_point", "wire", "untimed_ids")
#: every option a unixdgram channel takes (``NAME?key=value&...``; the first two: ``ecu.comms.unixbus``)
CHANNEL_OPTIONS = ("tx_block_s", "tx_backlog", "rx_queue_size", "rx_poll_s", *TIMING_OPTIONS)
WIRE_MODES = ("delay", "count")


def parse_bitrate(text: str, name: str) -> int:
    """``500000``, ``500k``, ``1M`` -> bit/s; ValueError naming the option otherwise."""
    t = text.strip().lower()
    scale = 1
    if t.endswith("k"):
        t, scale = t[:-1], 1000
    elif t.endswith("m"):
        t, scale = t[:-1], 1_000_000
    try:
        value = float(t) * scale
    except ValueError:
        raise ValueError(f"unixdgram: {name}={text!r} is not a bit rate (e.g. {name}=500000, 500k, 1M)") from None
    if value != int(value) or value <= 0:
        raise ValueError(f"unixdgram: {name}={text!r} is not a whole positive number of bit/s")
    return int(value)


@dataclass(frozen=True)
class WireConfig:
    timing: BitTiming
    mode: str  # "delay" or "count"
    untimed_ids: frozenset[int]


def wire_config(opts: dict[str, str]) -> WireConfig | None:
    """The timed mode that channel options ``opts`` ask for (None: untimed); ValueError for options it cannot
    take, naming the option and what it takes."""
    if "bitrate" not in opts:
        extra = sorted(set(opts) & set(TIMING_OPTIONS))
        if extra:
            raise ValueError(f"unixdgram: {', '.join(extra)}: only with bitrate= (the timed bus)")
        return None
    rate = parse_bitrate(opts["bitrate"], "bitrate")
    data_rate = parse_bitrate(opts["data_bitrate"], "data_bitrate") if "data_bitrate" in opts else 0
    sps = []
    for key, default in (("sample_point", 0.875), ("data_sample_point", 0.75)):
        try:
            sps.append(float(opts.get(key, default)))
        except ValueError:
            raise ValueError(f"unixdgram: {key}={opts[key]!r} is not a fraction of a bit (e.g. 0.8)") from None
    try:
        timing = BitTiming(rate, data_rate, sps[0], sps[1])
    except ValueError as exc:
        raise ValueError(f"unixdgram: {exc}") from None
    mode = opts.get("wire", "delay")
    if mode not in WIRE_MODES:
        raise ValueError(f"unixdgram: wire={mode!r}: expected {' or '.join(WIRE_MODES)}")
    ids = set()
    for part in opts.get("untimed_ids", "").split(","):
        if part.strip():
            try:
                ids.add(int(part, 16))
            except ValueError:
                raise ValueError(f"unixdgram: untimed_ids: {part!r} is not a hexadecimal identifier") from None
    return WireConfig(timing, mode, frozenset(ids))


class WireAccount:
    """What one sender put on the wire: frames, bits and time, per identifier, and the queueing it saw.

    Per identifier: ``[frames, bits, wire_ns, max_wire_ns, queue_ns, max_queue_ns, max_response_ns]`` (a list
    per identifier, made at its first frame and updated in place; response: from the send call to the frame's
    end on the wire, queueing and wire time of the same frame). Times are ns; ``first_start_ns`` / ``last_end_ns`` are on
    ``CLOCK_MONOTONIC`` (one clock for every process of the machine), so two senders' spans combine."""

    __slots__ = ("frames", "bits", "wire_ns", "untimed_frames", "rejected", "by_id", "first_start_ns",
                 "last_end_ns", "error_frames", "error_ns")

    def __init__(self) -> None:
        self.frames = 0
        self.bits = 0
        self.wire_ns = 0
        self.untimed_frames: dict[int, int] = {}
        self.rejected: dict[str, int] = {}
        self.by_id: dict[int, list[int]] = {}
        self.first_start_ns = 0
        self.last_end_ns = 0
        self.error_frames = 0
        self.error_ns = 0  # wire time of failed attempts with their error frames (in wire_ns too: the bus was busy)

    def add_error(self, attempt_ns: int) -> None:
        self.error_frames += 1
        self.error_ns += attempt_ns
        self.wire_ns += attempt_ns

    def add(self, arbitration_id: int, bits: int, wire_ns: int, queue_ns: int, start_ns: int) -> None:
        row = self.by_id.get(arbitration_id)
        if row is None:
            row = self.by_id[arbitration_id] = [0, 0, 0, 0, 0, 0, 0]
        row[0] += 1
        row[1] += bits
        row[2] += wire_ns
        if wire_ns > row[3]:
            row[3] = wire_ns
        row[4] += queue_ns
        if queue_ns > row[5]:
            row[5] = queue_ns
        if queue_ns + wire_ns > row[6]:
            row[6] = queue_ns + wire_ns
        self.frames += 1
        self.bits += bits
        self.wire_ns += wire_ns
        if not self.first_start_ns:
            self.first_start_ns = start_ns
        self.last_end_ns = start_ns + wire_ns

    def report(self, cfg: WireConfig) -> dict[str, Any]:
        t = cfg.timing
        return {"bitrate_bps": t.bitrate_bps, "data_bitrate_bps": t.data_bitrate_bps,
                "sample_point": t.sample_point, "data_sample_point": t.data_sample_point, "mode": cfg.mode,
                "frames": self.frames, "bits": self.bits, "wire_ns": self.wire_ns,
                "error_frames": self.error_frames, "error_ns": self.error_ns,
                "first_start_ns": self.first_start_ns, "last_end_ns": self.last_end_ns,
                "untimed_frames": {f"{k:X}": v for k, v in sorted(self.untimed_frames.items())},
                "rejected": dict(self.rejected),
                "by_id": {f"{k:X}": dict(zip(("frames", "bits", "wire_ns", "max_wire_ns", "queue_ns",
                                               "max_queue_ns", "max_response_ns"), row, strict=True))
                          for k, row in sorted(self.by_id.items())}}



def run_channel(channel: str, default_name: str, lockstep_tx_block_s: float) -> str:
    """A run's unixdgram channel (``ecu.comms.bus.private_run_spec``): ``default_name`` where ``channel`` names
    none (``?bitrate=1M`` alone too); on a timed one the run's defaults: the DBC's rig-only frames
    (``dbc.untimed_frames``) take no wire time unless ``untimed_ids=`` says otherwise, and in lockstep the wire
    time is counted, not waited for (``wire=count``): the period protocol alone decides when a frame arrives, so
    the physics stays the offline run's. ``lockstep_tx_block_s`` > 0 (a lockstep run): ``tx_block_s`` unless
    given: every sender of the run waits, so every receiver on the bus gets every frame, the run's own
    participants and whoever else joined the channel (``python -m can.logger -i unixdgram -c NAME``)."""
    lockstep = lockstep_tx_block_s > 0
    name, _, query = channel.partition("?")
    opts = [kv for kv in query.split("&") if kv]
    keys = {kv.partition("=")[0] for kv in opts}
    if "bitrate" in keys:
        from ecu.comms import dbc

        if "untimed_ids" not in keys:
            opts.append("untimed_ids=" + ",".join(f"{dbc.frame_id(n):X}" for n in dbc.untimed_frames()))
        if lockstep and "wire" not in keys:
            opts.append("wire=count")
    if lockstep and "tx_block_s" not in keys:
        opts.append(f"tx_block_s={lockstep_tx_block_s:g}")
    return (name or default_name) + (f"?{'&'.join(opts)}" if opts else "")


def check_bus_options(spec: str) -> None:
    """ValueError, naming the option, for channel options a unixdgram bus spec (``unixdgram:NAME?...``) has that
    the bus would refuse when it opens (an unknown option, a number or bit rate it cannot take): a run checks
    them before it starts any process. Other specs: nothing to check here."""
    iface, _, channel = spec.strip().partition(":")
    if iface.strip().lower() != "unixdgram":
        return
    opts = dict(kv.partition("=")[::2] for kv in channel.partition("?")[2].split("&") if kv)
    unknown = sorted(set(opts) - set(CHANNEL_OPTIONS))
    if unknown:
        raise ValueError(f"unixdgram: unknown channel option(s) {unknown} in {spec!r} "
                         f"(known: {', '.join(CHANNEL_OPTIONS)})")
    for key in ("tx_block_s", "tx_backlog", "rx_queue_size", "rx_poll_s"):
        if key in opts:
            try:
                float(opts[key])
            except ValueError:
                raise ValueError(f"unixdgram: {key}={opts[key]!r} is not a number") from None
    wire_config(opts)
