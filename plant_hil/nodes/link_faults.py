"""Timing faults on the two control paths: a deterministic, seeded delay / jitter / drop model.

The rig (the vehicle node) plays the fault-insertion unit: every WheelSpeed frame it produces goes through the
**sensor path** before it reaches the bus, every BrakeCmd it receives goes through the **command path** before
the vehicle takes it into force. Each path is configured by one frozen ``PathFaultConfig``:

* ``delay_ms`` -- base (transport) delay of every frame, ms;
* ``jitter`` -- distribution added to it: ``"none"`` (fixed delay), ``"uniform"`` (U(-j, +j)),
  ``"normal"`` (N(0, j^2)), ``"exponential"`` (mean j, one-sided: queueing tails), with ``jitter_ms`` = j;
  the per-frame delay is ``max(0, delay_ms + sample)`` (netem's ``delay D J distribution ...`` reading);
* ``drop_probability`` -- each frame independently lost with this probability (Bernoulli);
* ``outage_start_s``, ``outage_s`` -- every frame sent in this window is lost (a connector pulled, a gateway
  restarting), the window's start counted from the vehicle's time 0 (``start_clock``; without it, the path's
  first frame);
* ``reorder`` -- False (default, CAN-like FIFO): a frame is never delivered before the frame sent before it, so
  a late frame holds the ones behind it; True: each frame leaves at its own time and may overtake;
* ``seed`` -- the random stream of this path (``random.Random(seed)``): same seed, same delays and drops.

Time base. ``push(item, now_ns)`` / ``pop_ready(now_ns)`` take the caller's clock in integer ns. In **lockstep**
build the path with ``quantum_ns = period_ns`` and pass simulated time ``k * period_ns``: a delay of d ms is
then exactly ``round(d / period)`` periods (nearest, halves up), so a fixed 2 ms at 1 ms means: pushed at period
k, popped at period k + 2, bit-exact and independent of the wall clock. In **real time** pass
``time.monotonic_ns()``; a frame is popped at the first poll at or after its release time, so the delay is
quantised up to the poller's period (the vehicle polls once per control period).

TOML (``load_link_faults(path)``), any table may be left out (= no fault on that path)::

    [sensor_path]          # WheelSpeed, vehicle -> ECU
    delay_ms = 1.0
    jitter = "normal"
    jitter_ms = 0.3
    drop_probability = 0.01
    seed = 7

    [command_path]         # BrakeCmd, ECU -> vehicle
    delay_ms = 2.0

API for other rig parts (the fault injection reuses it): ``PathFault`` is a generic delay line for
any object (a ``can.Message``, a tuple of values); ``LinkFaults`` bundles the two paths; ``FaultyLink`` is the
offline ``plant_hil.runs.offline.Link`` with the same model (see its docstring for what an offline run can and
cannot reproduce).
"""

from __future__ import annotations

import dataclasses
import random
from array import array
from collections import deque
from collections.abc import Iterator, Mapping
from heapq import heappop, heappush
from math import log
from pathlib import Path
from statistics import NormalDist
from typing import Any

from ecu.typed_config import ConfigError, from_mapping, load_toml, param

__all__ = ["JITTER_KINDS", "PathFaultConfig", "LinkFaultsConfig", "PathFault", "LinkFaults", "FaultyLink",
           "load_link_faults", "link_faults_from_mapping", "delay_periods"]

JITTER_KINDS = ("none", "uniform", "normal", "exponential")


@dataclasses.dataclass(frozen=True)
class PathFaultConfig:
    """Delay / jitter / drop model of one path (see module docstring). Defaults: a perfect path."""

    delay_ms: float = param(0.0, ge=0, le=10_000, unit="ms", source="no fault unless configured")
    jitter: str = param("none", source="no jitter unless configured; kinds: none, uniform, normal, exponential")
    jitter_ms: float = param(0.0, ge=0, le=10_000, unit="ms",
                             source="uniform: half-width; normal: standard deviation; exponential: mean")
    drop_probability: float = param(0.0, ge=0, le=1, source="no loss unless configured")
    outage_start_s: float = param(0.0, ge=0, unit="s", source="vehicle time: since the run's start")
    outage_s: float = param(0.0, ge=0, le=10_000, unit="s", source="no outage unless configured")
    reorder: bool = param(False, source="CAN: frames of one sender leave in order (FIFO)")
    seed: int = param(0, ge=0, source="fixed: a run is reproducible unless the seed is changed")

    def __post_init__(self) -> None:
        if self.jitter not in JITTER_KINDS:
            raise ValueError(f"jitter: one of {', '.join(JITTER_KINDS)} (got {self.jitter!r})")
        if self.jitter == "none" and self.jitter_ms != 0.0:
            raise ValueError(f"jitter_ms: 0 when jitter = 'none' (got {self.jitter_ms}); name a distribution")

    @property
    def is_identity(self) -> bool:
        """True when the path changes nothing (no delay, no jitter, no drop)."""
        return (self.delay_ms == 0.0 and (self.jitter == "none" or self.jitter_ms == 0.0)
                and self.drop_probability == 0.0 and self.outage_s == 0.0)


@dataclasses.dataclass(frozen=True)
class LinkFaultsConfig:
    """Both paths: ``sensor_path`` (WheelSpeed, vehicle -> ECU) and ``command_path`` (BrakeCmd, ECU -> vehicle)."""

    sensor_path: PathFaultConfig = dataclasses.field(default_factory=PathFaultConfig)
    command_path: PathFaultConfig = dataclasses.field(default_factory=PathFaultConfig)
    source: str = param("<defaults>", source="file the configuration came from, for reports")

    @property
    def is_identity(self) -> bool:
        return self.sensor_path.is_identity and self.command_path.is_identity

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def link_faults_from_mapping(data: Mapping[str, Any], *, source: str = "<link faults>") -> LinkFaultsConfig:
    """Validate ``{"sensor_path": {...}, "command_path": {...}}`` (ConfigError naming source and field)."""
    if not isinstance(data, Mapping):
        raise ConfigError(source, "<root>", "a table with [sensor_path] and/or [command_path]", data)
    unknown = [k for k in data if k not in ("sensor_path", "command_path")]
    if unknown:
        raise ConfigError(source, unknown[0], "one of the tables [sensor_path], [command_path] (unknown key)")
    paths = {name: from_mapping(PathFaultConfig, data.get(name, {}), source=source, prefix=f"{name}.")
             for name in ("sensor_path", "command_path")}
    return LinkFaultsConfig(source=source, **paths)


def load_link_faults(path: str | Path) -> LinkFaultsConfig:
    """Read a link-fault TOML file (tables ``[sensor_path]`` / ``[command_path]``)."""
    return link_faults_from_mapping(load_toml(path), source=str(path))


def delay_periods(delay_ns: int, quantum_ns: int) -> int:
    """``delay_ns`` in whole ``quantum_ns`` periods: nearest, halves rounded up (2.5 -> 3, never banker's)."""
    return (2 * delay_ns + quantum_ns) // (2 * quantum_ns)


class PathFault:
    """One path's delay line. ``push`` what was sent, ``pop_ready`` what has arrived by now.

    Args:
        config: the path's model.
        quantum_ns: lockstep period, ns: every delay is rounded to whole periods (``delay_periods``); None in
            real time (delays kept to the ns).
        capacity: frames recorded per-frame in ``delays_ns`` (preallocated; later frames still pass, unrecorded).

    Counters: ``pushed``, ``dropped``, ``delivered``; ``delays_ns[i]`` is the delay drawn for the i-th pushed
    frame (ns, after quantisation, -1 for a dropped frame), the same for a given seed whatever the clock.
    """

    def __init__(self, config: PathFaultConfig, *, quantum_ns: int | None = None, capacity: int = 0) -> None:
        if quantum_ns is not None and quantum_ns < 1:
            raise ValueError(f"quantum_ns must be >= 1 ns or None, got {quantum_ns!r}")
        self.config = config
        self.quantum_ns = quantum_ns
        self._rng = random.Random(config.seed)
        self._base_ns = round(config.delay_ms * 1e6)
        self._j_ms = config.jitter_ms if config.jitter != "none" else 0.0
        self._kind = config.jitter if self._j_ms > 0 else "none"
        self._p_drop = config.drop_probability
        self._outage_ns = (round(config.outage_start_s * 1e9), round((config.outage_start_s + config.outage_s) * 1e9))
        self._t0_ns: int | None = None  # the first push's time: the outage's origin
        self._fifo: deque = deque()
        self._heap: list = []
        self._seq = 0
        self._last_release = -(1 << 62)
        self.pushed = 0
        self.dropped = 0
        self.delivered = 0
        self.delays_ns = array("q", bytes(8 * max(0, int(capacity))))
        self._capacity = len(self.delays_ns)

    # ------------------------------------------------------------------ model
    def draw_delay_ns(self) -> int | None:
        """Next frame's fate from the seeded stream: its delay (ns, quantised in lockstep) or None (dropped).

        Exactly two random draws per frame (drop, jitter) whatever the configuration, so changing the jitter
        distribution does not change which frames are dropped for a given seed.
        """
        rng = self._rng
        u_drop = rng.random()
        u = rng.random()
        if u_drop < self._p_drop:
            return None
        d_ns = self._base_ns
        kind = self._kind
        if kind != "none":
            j = self._j_ms
            if kind == "uniform":
                x = (2.0 * u - 1.0) * j
            elif kind == "normal":
                x = _normal_from_uniform(u) * j
            else:  # exponential: inverse CDF, mean j
                x = -j * _log1m(u)
            d_ns = max(0, d_ns + round(x * 1e6))
        q = self.quantum_ns
        if q is not None:
            d_ns = delay_periods(d_ns, q) * q
        return d_ns

    # ------------------------------------------------------------------ delay line
    def push(self, item: Any, now_ns: int) -> int | None:
        """Send ``item`` at ``now_ns``; returns its delay (ns) or None if the path dropped it."""
        d = self.draw_delay_ns()  # drawn in the outage too: the frames after it keep their fates
        if self._t0_ns is None:
            self._t0_ns = now_ns  # no start_clock: the first frame is the vehicle's time 0
        if self._outage_ns[0] <= now_ns - self._t0_ns < self._outage_ns[1]:
            d = None
        i = self.pushed
        self.pushed = i + 1
        if i < self._capacity:
            self.delays_ns[i] = -1 if d is None else d
        if d is None:
            self.dropped += 1
            return None
        release = now_ns + d
        if self.config.reorder:
            heappush(self._heap, (release, self._seq, item, d))
            self._seq += 1
        else:
            if release < self._last_release:
                release = self._last_release  # FIFO: wait behind the frame sent before
            self._last_release = release
            self._fifo.append((release, item, d))
        return d

    def start_clock(self, origin_ns: int) -> None:
        """The vehicle's time 0 on the clock ``push`` is given (a real-time run's first period after its pre-roll):
        the outage window counts from it."""
        self._t0_ns = origin_ns

    def pop_ready(self, now_ns: int) -> Iterator[tuple[Any, int, int]]:
        """Items whose release time is <= ``now_ns``, in delivery order, as (item, release_ns, drawn_delay_ns)."""
        if self.config.reorder:
            heap = self._heap
            while heap and heap[0][0] <= now_ns:
                release, _, item, d = heappop(heap)
                self.delivered += 1
                yield item, release, d
        else:
            fifo = self._fifo
            while fifo and fifo[0][0] <= now_ns:
                release, item, d = fifo.popleft()
                self.delivered += 1
                yield item, release, d

    @property
    def in_flight(self) -> int:
        return len(self._heap) + len(self._fifo)

    def stats(self) -> dict:
        """Counters and the drawn delays' summary (ns), JSON-ready."""
        import numpy as np

        n = min(self.pushed, self._capacity)
        d = np.frombuffer(self.delays_ns, dtype=np.int64)[:n]
        d = d[d >= 0]
        return {"config": dataclasses.asdict(self.config), "quantum_ns": self.quantum_ns, "pushed": self.pushed,
                "dropped": self.dropped, "delivered": self.delivered, "in_flight": self.in_flight,
                "delay_ns": {"count": int(d.size), "min": int(d.min()) if d.size else None,
                             "mean": float(d.mean()) if d.size else None, "max": int(d.max()) if d.size else None}}


def _log1m(u: float) -> float:
    return log(1.0 - u)


_STD_NORMAL = NormalDist()


def _normal_from_uniform(u: float) -> float:
    """Standard normal from u in [0, 1) (inverse CDF, so the stream draws no extra numbers)."""
    return _STD_NORMAL.inv_cdf(min(max(u, 1e-12), 1.0 - 1e-12))


class LinkFaults:
    """The two paths of one rig, built from a ``LinkFaultsConfig``.

    ``sensor`` and ``command`` are ``PathFault``s, or None where the configured path is a perfect one (so an
    identity configuration costs nothing and changes nothing).
    """

    def __init__(self, config: LinkFaultsConfig, *, quantum_ns: int | None = None, capacity: int = 0) -> None:
        self.config = config
        self.sensor = None if config.sensor_path.is_identity else PathFault(config.sensor_path, quantum_ns=quantum_ns,
                                                                            capacity=capacity)
        self.command = None if config.command_path.is_identity else PathFault(config.command_path,
                                                                              quantum_ns=quantum_ns, capacity=capacity)

    def start_clock(self, origin_ns: int) -> None:
        """``PathFault.start_clock`` of both paths."""
        for path in (self.sensor, self.command):
            if path is not None:
                path.start_clock(origin_ns)

    def stats(self) -> dict:
        return {"source": self.config.source,
                "sensor_path": self.sensor.stats() if self.sensor else None,
                "command_path": self.command.stats() if self.command else None}


class FaultyLink:
    """Offline ``Link`` (``plant_hil.runs.offline.simulate(..., link=...)``) with the same delay/drop model.

    One call of ``to_ecu`` and one of ``to_plant`` per control period, as ``simulate`` makes them; delays are in
    whole periods (lockstep rounding). ``inner`` (default ``DbcLink()``: the bus's quantisation) is applied first.

    What an offline loop cannot do, and what this link does instead (the lockstep bus run is the reference):
    the controller is updated every period, so when no sensor sample has arrived (start, drops) it gets the last
    delivered one again (hold), and before the first delivery the first sample; when no command has arrived the
    vehicle gets the last one (hold) and, before the first, ``fallback_torque_nm`` (the driver's demand, as the
    vehicle's conventional-braking fallback). The ABS-active flag the vehicle records is not delayed.
    """

    def __init__(self, config: LinkFaultsConfig, period_s: float, *, fallback_torque_nm: float = 0.0,
                 inner: Any = "dbc") -> None:
        if inner == "dbc":
            from plant_hil.runs.dbc_link import DbcLink

            inner = DbcLink()
        self.inner = inner
        q = round(period_s * 1e9)
        self.period_ns = q
        self.paths = LinkFaults(config, quantum_ns=q)
        self._k_ecu = 0
        self._k_plant = 0
        self._last_sample: tuple | None = None
        self._last_torque = float(fallback_torque_nm)

    def to_ecu(self, wheel_speed_radps: float, vehicle_speed_mps: float, brake_demand_nm: float):
        sample = (wheel_speed_radps, vehicle_speed_mps, brake_demand_nm)
        if self.inner is not None:
            sample = tuple(self.inner.to_ecu(*sample))
        path = self.paths.sensor
        now = self._k_ecu * self.period_ns
        self._k_ecu += 1
        if path is None:
            self._last_sample = sample
            return sample
        path.push(sample, now)
        for item, _, _ in path.pop_ready(now):
            self._last_sample = item
        if self._last_sample is None:
            self._last_sample = sample  # nothing delivered yet: the controller must be fed something
        return self._last_sample

    def to_plant(self, torque_cmd_nm: float) -> float:
        torque = self.inner.to_plant(torque_cmd_nm) if self.inner is not None else torque_cmd_nm
        path = self.paths.command
        now = self._k_plant * self.period_ns
        self._k_plant += 1
        if path is None:
            return torque
        path.push(torque, now)
        for item, _, _ in path.pop_ready(now):
            self._last_torque = item
        return self._last_torque
