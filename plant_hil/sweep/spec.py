"""A sweep spec (TOML) and its points: base scenarios x axes x controllers, every point validated up front.

A spec::

    name = "calibration"
    description = "delta x Gamma over road classes"
    controllers = ["acs", "acm"]      # ACM points get their ACS twin (same config) for PI, added if missing
    link = "offline"                  # offline (no link) | dbc (values quantised through the DBC, as on the bus)
    seed = 1                          # default seed of the random / Latin-hypercube axes

    [[base]]                          # one or more base scenarios
    scenario = "paper"                # a path relative to this file or the current folder, or a packaged name
    class = "split-mu"                # road class for the figures (default: the scenario's name)
    set = { "run.max_time_s" = 10.0 } # fixed overrides of this base, same paths as the axes

    [[axis]]                          # a list
    path = "controller.delta"
    values = [0.0002, 0.0005, 0.001]

    [[axis]]                          # a range: num points from start to stop (inclusive), or a step
    path = "controller.gamma"
    range = [20.0, 120.0]
    num = 6                           # or: step = 20.0; log = true for geometric spacing (with num)

    [[axis]]                          # seeded samples over one or more paths jointly
    sample = "lhs"                    # random | lhs (Latin hypercube)
    n = 50
    seed = 7                          # default: the spec's seed + the axis's index
    bounds = { "road.segments[1].mu_peak" = [0.1, 0.5], "sensor.seed" = [1, 1000] }   # int bounds -> ints

    [[axis]]                          # zipped paths: one row of values per point
    paths = ["link.command_path.delay_ms", "link.sensor_path.delay_ms"]
    values = [[0.0, 0.0], [2.0, 1.0]]

    [report]
    heatmap = ["controller.delta", "controller.gamma"]   # default: the first two axes' first paths
    worst = 5                         # how many worst points to write out as scenario files
    worst_by = "stop_distance_ratio_to_limit"           # or iae, stop_distance_m, pi_percent (lowest is worst)

Paths are TOML paths into the scenario (``controller.gamma``, ``road.segments[1].start``, ``run.initial_speed_mps``,
``sensor.seed``, ...) or into the rig's link faults (``link.command_path.delay_ms``, ``link.sensor_path.jitter``,
``link.command_path.jitter_ms``, ``...drop_probability``, ``...seed``: ``plant_hil.nodes.link_faults.PathFaultConfig``),
which put an injected delay / jitter / drop between vehicle and ECU (``FaultyLink``, lockstep rounding).

The points are the Cartesian product of the axes, for every base and controller. Each is resolved into a full
scenario table (every default explicit) and validated exactly as ``abs-hil run`` would; a point's identity is
the SHA-256 of that resolved table, its controller, its link and the code that computes it (the content hash the
store resumes by; ``code_fingerprint``).
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ecu.typed_config import ConfigError, load_toml, to_dict
from plant_hil.nodes.link_faults import link_faults_from_mapping
from plant_hil.runs.offline import CONTROLLERS
from plant_hil.sweep.identity import code_fingerprint, point_hash
from plant_hil.sweep.paths import PathError, get_path, parse_path, set_path
from plant_hil.vehicle.scenario import scenario_from_mapping
from plant_hil.vehicle.scenario4w import VEHICLE_KIND, scenario4w_from_mapping, scenario4w_to_dict

LINKS = ("offline", "dbc")
LINK_PREFIX = "link."
WORST_BY = ("stop_distance_ratio_to_limit", "stop_distance_m", "iae", "pi_percent")
_TOP_KEYS = ("name", "description", "controllers", "link", "seed", "base", "axis", "report")
_BASE_KEYS = ("scenario", "class", "set")
_REPORT_KEYS = ("heatmap", "worst", "worst_by")


@dataclasses.dataclass(frozen=True)
class Axis:
    """One axis of the grid: ``paths`` set together, one tuple of values per row."""

    paths: tuple[str, ...]
    rows: tuple[tuple[Any, ...], ...]
    kind: str  # values | range | random | lhs | zip

    @property
    def label(self) -> str:
        return " + ".join(self.paths)


@dataclasses.dataclass(frozen=True)
class Base:
    """A base scenario: its raw TOML table with the spec's ``set`` applied (defaults not yet filled)."""

    path: Path
    name: str
    road_class: str
    raw: dict
    link_raw: dict  # {"sensor_path": {...}, "command_path": {...}} from the base's ``set``


@dataclasses.dataclass(frozen=True)
class Point:
    """One run: a base, the axis values set on it, a controller and a link; ``hash`` is its identity."""

    index: int
    base: int
    controller: str
    values: tuple[tuple[str, Any], ...]  # (path, value) for every axis path
    hash: str
    twin_hash: str | None  # ACS twin of an ACM point (same config), else None
    is_twin: bool = False  # added only to give an ACM point its PI (its controller is not in the spec)


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    source: str
    name: str
    description: str
    controllers: tuple[str, ...]
    link: str
    seed: int
    bases: tuple[Base, ...]
    axes: tuple[Axis, ...]
    heatmap: tuple[str, str] | None
    worst: int
    worst_by: str

    @property
    def axis_paths(self) -> list[str]:
        return [p for a in self.axes for p in a.paths]

    def n_grid(self) -> int:
        return math.prod(len(a.rows) for a in self.axes) if self.axes else 1


# -- reading the spec ----------------------------------------------------------------------------------------------

def load_spec(path: str | Path, *, link: str | None = None) -> SweepSpec:
    """Read a sweep spec (a path, or a packaged spec's name: ``latency``); ``link`` (the CLI flag) overrides the
    spec's. ConfigError names file, field, expected."""
    from plant_hil import data

    path = data.locate("sweep", path)
    if not path.is_file():
        raise ConfigError(str(path), "<file>", data.expected("sweep"))
    data = load_toml(path)
    return spec_from_mapping(data, source=str(path), base_dir=path.resolve().parent, link=link)


def spec_from_mapping(data: Mapping[str, Any], *, source: str, base_dir: Path, link: str | None = None) -> SweepSpec:
    for k in data:
        if k not in _TOP_KEYS:
            raise ConfigError(source, k, f"one of the known fields {sorted(_TOP_KEYS)} (unknown key)")
    name = data.get("name", Path(source).stem)
    desc = data.get("description", "")
    for key, val in (("name", name), ("description", desc)):
        if not isinstance(val, str):
            raise ConfigError(source, key, "a string", val)
    ctrls = data.get("controllers", ["acs", "acm"])
    if not isinstance(ctrls, list) or not ctrls or any(c not in CONTROLLERS for c in ctrls) or len(set(ctrls)) != len(ctrls):
        raise ConfigError(source, "controllers", f"a non-empty list of distinct controllers from {list(CONTROLLERS)}", ctrls)
    link = link if link is not None else data.get("link", "offline")
    if link not in LINKS:
        raise ConfigError(source, "link", f"one of {list(LINKS)}", link)
    seed = data.get("seed", 1)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(source, "seed", "an integer >= 0", seed)
    bases_raw = data.get("base")
    if not isinstance(bases_raw, list) or not bases_raw:
        raise ConfigError(source, "base", "one or more [[base]] tables with scenario = \"FILE.toml\"", bases_raw)
    bases = tuple(_base(b, i, source, base_dir) for i, b in enumerate(bases_raw))
    axes_raw = data.get("axis", [])
    if not isinstance(axes_raw, list):
        raise ConfigError(source, "axis", "[[axis]] tables", axes_raw)
    axes = tuple(_axis(a, i, source, seed) for i, a in enumerate(axes_raw))
    seen: dict[str, int] = {}
    for i, a in enumerate(axes):
        for p in a.paths:
            if p in seen:
                raise ConfigError(source, f"axis[{i}].path", f"a path no other axis sets (axis[{seen[p]}] sets {p!r})", p)
            seen[p] = i
    report = data.get("report", {})
    if not isinstance(report, dict):
        raise ConfigError(source, "report", "a table", report)
    for k in report:
        if k not in _REPORT_KEYS:
            raise ConfigError(source, f"report.{k}", f"one of the known fields {sorted(_REPORT_KEYS)} (unknown key)")
    paths = [p for a in axes for p in a.paths]
    heat = report.get("heatmap")
    if heat is None:
        firsts = [a.paths[0] for a in axes if len(a.rows) > 1]
        heat = tuple(firsts[:2]) if len(firsts) >= 2 else None
    else:
        if not (isinstance(heat, list) and len(heat) == 2 and all(h in paths for h in heat) and heat[0] != heat[1]):
            raise ConfigError(source, "report.heatmap", f"two different axis paths out of {paths}", heat)
        heat = tuple(heat)
    worst = report.get("worst", 5)
    if isinstance(worst, bool) or not isinstance(worst, int) or worst < 0:
        raise ConfigError(source, "report.worst", "an integer >= 0", worst)
    worst_by = report.get("worst_by", "stop_distance_ratio_to_limit")
    if worst_by not in WORST_BY:
        raise ConfigError(source, "report.worst_by", f"one of {list(WORST_BY)}", worst_by)
    return SweepSpec(source=source, name=name, description=desc, controllers=tuple(ctrls), link=link, seed=seed,
                     bases=bases, axes=axes, heatmap=heat, worst=worst, worst_by=worst_by)


def _base(b: Any, i: int, source: str, base_dir: Path) -> Base:
    where = f"base[{i}]"
    if not isinstance(b, dict):
        raise ConfigError(source, where, "a table with scenario = \"FILE.toml\"", b)
    for k in b:
        if k not in _BASE_KEYS:
            raise ConfigError(source, f"{where}.{k}", f"one of the known fields {sorted(_BASE_KEYS)} (unknown key)")
    scen = b.get("scenario")
    if not isinstance(scen, str):
        raise ConfigError(source, f"{where}.scenario", "the path of a scenario TOML file", scen)
    path = _find(scen, base_dir)
    if path is None:
        raise ConfigError(source, f"{where}.scenario", f"an existing scenario TOML file (relative to {base_dir} "
                          f"or to the current folder) or a packaged scenario name (one of: "
                          f"{', '.join(_packaged_names())})", scen)
    raw = load_toml(path)
    raw.setdefault("name", path.stem)
    name = raw["name"] if isinstance(raw["name"], str) else path.stem
    klass = b.get("class", name)
    if not isinstance(klass, str):
        raise ConfigError(source, f"{where}.class", "a string", klass)
    sets = b.get("set", {})
    if not isinstance(sets, dict):
        raise ConfigError(source, f"{where}.set", "a table of \"path\" = value", sets)
    raw, link_raw = apply_values(raw, {}, sets.items(), source=source, where=f"{where}.set.")
    # The base alone must be a valid scenario: errors then point at the base, not at every point.
    _resolve(raw, link_raw, source=f"{source} ({where}: {path})")
    return Base(path=path, name=name, road_class=klass, raw=raw, link_raw=link_raw)


def _packaged_names() -> list[str]:
    from plant_hil import data

    return data.names("scenario")


def _find(scen: str, base_dir: Path) -> Path | None:
    from plant_hil import data

    p = Path(scen)
    for cand in ([p] if p.is_absolute() else [base_dir / p, Path.cwd() / p]):
        if cand.is_file():
            return cand.resolve()
    hit = data.packaged("scenario", scen)  # a packaged scenario's name: "paper", "paper.toml"
    return hit.resolve() if hit is not None else None


def _num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _tidy(x: float) -> float:
    """Grid values without binary noise (0.30000000000000004 -> 0.3): 12 significant digits."""
    return float(f"{x:.12g}")


def _axis(a: Any, i: int, source: str, spec_seed: int) -> Axis:
    where = f"axis[{i}]"
    if not isinstance(a, dict):
        raise ConfigError(source, where, "a table", a)
    known = ("path", "paths", "values", "range", "num", "step", "log", "sample", "n", "seed", "bounds")
    for k in a:
        if k not in known:
            raise ConfigError(source, f"{where}.{k}", f"one of the known fields {sorted(known)} (unknown key)")

    def check_path(p: Any, field: str) -> str:
        try:
            parse_path(p)
        except PathError as exc:
            raise ConfigError(source, field, str(exc)) from None
        return p

    if "sample" in a:
        kind = a["sample"]
        if kind not in ("random", "lhs"):
            raise ConfigError(source, f"{where}.sample", "'random' or 'lhs'", kind)
        n = a.get("n")
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError(source, f"{where}.n", "the number of samples, an integer >= 1", n)
        seed = a.get("seed", spec_seed + i)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(source, f"{where}.seed", "an integer >= 0", seed)
        bounds = a.get("bounds")
        if not isinstance(bounds, dict) or not bounds:
            raise ConfigError(source, f"{where}.bounds", "a table of \"path\" = [low, high]", bounds)
        log = a.get("log", False)
        if not isinstance(log, bool):
            raise ConfigError(source, f"{where}.log", "true or false", log)
        paths, lows, highs, ints = [], [], [], []
        for p, bnd in bounds.items():
            check_path(p, f"{where}.bounds")
            if not (isinstance(bnd, list) and len(bnd) == 2 and all(_num(x) for x in bnd) and bnd[0] <= bnd[1]):
                raise ConfigError(source, f"{where}.bounds.\"{p}\"", "[low, high] with low <= high", bnd)
            if log and bnd[0] <= 0:
                raise ConfigError(source, f"{where}.bounds.\"{p}\"", "low > 0 with log = true", bnd)
            paths.append(p)
            lows.append(float(bnd[0]))
            highs.append(float(bnd[1]))
            ints.append(all(isinstance(x, int) for x in bnd))
        u = _unit_samples(kind, n, len(paths), seed)
        cols = []
        for j in range(len(paths)):
            lo, hi = lows[j], highs[j]
            if ints[j]:
                cols.append([int(min(hi, math.floor(lo + x * (hi - lo + 1)))) for x in u[:, j]])
            elif log:
                cols.append([float(math.exp(math.log(lo) + x * (math.log(hi) - math.log(lo)))) for x in u[:, j]])
            else:
                cols.append([float(lo + x * (hi - lo)) for x in u[:, j]])
        return Axis(tuple(paths), tuple(zip(*cols)), kind)

    if "paths" in a:
        paths = a["paths"]
        if not isinstance(paths, list) or not paths or len(set(map(str, paths))) != len(paths):
            raise ConfigError(source, f"{where}.paths", "a list of distinct TOML paths", paths)
        paths = [check_path(p, f"{where}.paths") for p in paths]
        vals = a.get("values")
        if not (isinstance(vals, list) and vals and all(isinstance(r, list) and len(r) == len(paths) for r in vals)):
            raise ConfigError(source, f"{where}.values", f"a non-empty list of rows of {len(paths)} values (one per path)",
                              vals)
        return Axis(tuple(paths), tuple(tuple(r) for r in vals), "zip")

    path = check_path(a.get("path"), f"{where}.path")
    if "values" in a:
        vals = a["values"]
        if not isinstance(vals, list) or not vals:
            raise ConfigError(source, f"{where}.values", "a non-empty list of values", vals)
        return Axis((path,), tuple((v,) for v in vals), "values")
    if "range" in a:
        rng = a["range"]
        if not (isinstance(rng, list) and len(rng) == 2 and all(_num(x) for x in rng)):
            raise ConfigError(source, f"{where}.range", "[start, stop] (numbers)", rng)
        start, stop = rng
        log = a.get("log", False)
        if not isinstance(log, bool):
            raise ConfigError(source, f"{where}.log", "true or false", log)
        if "num" in a:
            num = a["num"]
            if isinstance(num, bool) or not isinstance(num, int) or num < 1:
                raise ConfigError(source, f"{where}.num", "an integer >= 1", num)
            if log:
                if start <= 0 or stop <= 0:
                    raise ConfigError(source, f"{where}.range", "start and stop > 0 with log = true", rng)
                vals = [_tidy(float(x)) for x in np.geomspace(start, stop, num)]
            else:
                vals = [_tidy(float(x)) for x in np.linspace(start, stop, num)]
        elif "step" in a:
            step = a["step"]
            if not _num(step) or step <= 0 or stop < start or log:
                raise ConfigError(source, f"{where}.step", "a number > 0 with range start <= stop (no log)", step)
            count = int(math.floor((stop - start) / step + 1e-9)) + 1
            if count > 10_000_000:
                raise ConfigError(source, f"{where}.step", "at most 10^7 values on one axis", step)
            if all(isinstance(x, int) for x in (start, stop, step)):
                vals = [start + k * step for k in range(count)]
            else:
                vals = [_tidy(start + k * step) for k in range(count)]
        else:
            raise ConfigError(source, f"{where}.num", "num = N (linspace) or step = S with range")
        return Axis((path,), tuple((v,) for v in vals), "range")
    raise ConfigError(source, where, "one of values = [...], range = [start, stop] with num or step, "
                      "sample = \"random\"|\"lhs\" with n and bounds, or paths = [...] with values = [[...], ...]")


def _unit_samples(kind: str, n: int, d: int, seed: int) -> np.ndarray:
    """n x d samples in [0, 1): independent uniform, or a Latin hypercube (one sample per 1/n stratum and dim)."""
    rng = np.random.default_rng(seed)
    if kind == "random":
        return rng.random((n, d))
    u = np.empty((n, d))
    for j in range(d):
        u[:, j] = (rng.permutation(n) + rng.random(n)) / n
    return u


# -- points ----------------------------------------------------------------------------------------------------------

def apply_values(raw: dict, link_raw: dict, values, *, source: str, where: str) -> tuple[dict, dict]:
    """Copies of ``raw`` / ``link_raw`` with (path, value) pairs set; ``link.*`` paths go to the link table."""
    raw = copy.deepcopy(raw)
    link_raw = copy.deepcopy(link_raw)
    for path, value in values:
        try:
            if path.startswith(LINK_PREFIX):
                set_path(link_raw, path[len(LINK_PREFIX):], value)
            else:
                set_path(raw, path, value)
        except PathError as exc:
            raise ConfigError(source, f"{where}{path}", str(exc)) from None
    return raw, link_raw


def _resolve(raw: dict, link_raw: dict, *, source: str) -> tuple[dict, dict | None]:
    """Validate; (resolved scenario table with every default explicit, resolved link faults or None if none)."""
    try:
        faults = link_faults_from_mapping(link_raw, source=source)
    except ConfigError as exc:  # its field paths are relative to the link table
        raise ConfigError(source, LINK_PREFIX + exc.field_path, exc.expected) from None
    if raw.get("vehicle") == VEHICLE_KIND:
        _offline_link4w(faults, source=source)
        return _resolve4w(raw, source=source), (None if faults.is_identity else _link_dict(faults))
    scenario = scenario_from_mapping(raw, source=source)
    return to_dict(scenario), (None if faults.is_identity else _link_dict(faults))


def _link_dict(faults) -> dict:
    return {k: v for k, v in faults.to_dict().items() if k != "source"}


def _offline_link4w(faults, *, source: str) -> None:
    """An offline four-wheel point takes a fixed command-path delay (``dbc_link4w.DelayedCommandLink4W``, bit for
    bit the bus's); other faults have no offline equal on four wheels (docs/failsafe-and-faults.md)."""
    where = "the four-wheel rig's path faults run on the bus: `abs-hil sweep-latency SCENARIO_4W`, or a fault " \
            "file's [sensor_path]/[command_path] in `abs-hil run --lockstep`"
    if not faults.sensor_path.is_identity:
        raise ConfigError(source, LINK_PREFIX + "sensor_path", f"no sensor-path faults in an offline four-wheel "
                          f"sweep ({where})", faults.sensor_path)
    cmd = faults.command_path
    for name, value, none in (("jitter_ms", cmd.jitter_ms if cmd.jitter != "none" else 0.0, 0.0),
                              ("drop_probability", cmd.drop_probability, 0.0), ("reorder", cmd.reorder, False)):
        if value != none:
            raise ConfigError(source, f"{LINK_PREFIX}command_path.{name}", f"only a fixed delay_ms on the command "
                              f"path in an offline four-wheel sweep ({where})", value)


def _resolve4w(raw: dict, *, source: str) -> dict:
    """A four-wheel point: the scenario and its ECU's ``[abs]`` table validated as ``abs-hil run`` does."""
    from ecu.config4w import load_four_channel_config

    scenario = scenario4w_from_mapping(raw, source=source)
    load_four_channel_config(dict(scenario.abs), source=source, prefix="abs.")
    return scenario4w_to_dict(scenario)


def resolve_point(spec: SweepSpec, base: int, values) -> tuple[dict, dict | None]:
    """(resolved scenario, resolved link faults) of base ``base`` with axis ``values``; ConfigError if invalid."""
    b = spec.bases[base]
    axis_of = {p: i for i, a in enumerate(spec.axes) for p in a.paths}
    desc = ", ".join(f"axis[{axis_of.get(p, '?')}] {p} = {v!r}" for p, v in values)
    src = f"{spec.source} (base[{base}] {b.name}{': ' + desc if desc else ''})"
    raw, link_raw = apply_values(b.raw, b.link_raw, values, source=src, where="")
    scenario, lf = _resolve(raw, link_raw, source=src)
    if lf is not None and raw.get("vehicle") == VEHICLE_KIND and spec.link != "dbc":
        raise ConfigError(spec.source, "link", "\"dbc\" for a command delay on four wheels (the delay is the "
                          "lockstep bus's, through the DBC frames; `--link dbc`)", spec.link)
    return scenario, lf


def expand(spec: SweepSpec, limit: int | None = None) -> Iterator[Point]:
    """Every point of the spec, validated, in a fixed order (base, grid, controller); ACS twins come first."""
    axes = spec.axes
    index = 0
    for bi in range(len(spec.bases)):
        for combo in itertools.product(*[a.rows for a in axes]) if axes else [()]:
            values = tuple((p, v) for a, row in zip(axes, combo) for p, v in zip(a.paths, row))
            resolved, lf = resolve_point(spec, bi, values)
            acs_hash = point_hash(resolved, lf, "acs", spec.link)
            ctrls = list(spec.controllers)
            if "acm" in ctrls and "acs" not in ctrls:
                ctrls = ["acs"] + ctrls
            for c in sorted(ctrls, key=lambda c: c != "acs"):
                h = acs_hash if c == "acs" else point_hash(resolved, lf, c, spec.link)
                yield Point(index=index, base=bi, controller=c, values=values, hash=h,
                            twin_hash=acs_hash if c == "acm" else None,
                            is_twin=c not in spec.controllers)
                index += 1
                if limit is not None and index >= limit:
                    return


def count_points(spec: SweepSpec) -> int:
    per = len(spec.controllers) + (1 if "acm" in spec.controllers and "acs" not in spec.controllers else 0)
    return len(spec.bases) * spec.n_grid() * per


def defaults_at(spec: SweepSpec, base: int, path: str) -> Any:
    """The value ``path`` has in a base before any axis sets it (today's default, for marking the figures)."""
    b = spec.bases[base]
    resolved, lf = _resolve(b.raw, b.link_raw, source=spec.source)
    if path.startswith(LINK_PREFIX):
        from plant_hil.nodes.link_faults import PathFaultConfig

        keys = parse_path(path[len(LINK_PREFIX):])
        table = lf or {"sensor_path": to_dict(PathFaultConfig()), "command_path": to_dict(PathFaultConfig())}
        return get_path(table, ".".join(str(k) for k in keys))
    return get_path(resolved, path)


__all__ = ["Axis", "Base", "LINKS", "Point", "SweepSpec", "code_fingerprint", "count_points", "defaults_at", "expand", "load_spec",
           "point_hash", "resolve_point", "spec_from_mapping"]
