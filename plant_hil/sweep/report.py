"""What a person looks at after a sweep: PI per road class, heatmaps over two axes, the worst points as files.

Figures use matplotlib's Agg canvas (no pyplot, no display). The worst points are written as complete scenario
TOML files (every default explicit) that ``abs-hil simulate`` / ``abs-hil run`` replay; a point with injected
link faults also gets its fault file (``[sensor_path]`` / ``[command_path]``, for ``abs-hil run --faults``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from plant_hil.sweep.spec import SweepSpec, defaults_at
from plant_hil.sweep.toml_writer import dumps

LOWER_IS_WORSE = ("pi_percent",)
LABELS = {"iae": "IAE of slip [s]", "stop_distance_m": "stopping distance [m]",
          "stop_distance_ratio_to_limit": "stopping distance / physical limit", "pi_percent": "PI vs ACS [%]"}


def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path, layout: bool = True) -> Path:
    if layout:
        fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


def _classes(rows: list[dict]) -> list[str]:
    out: list[str] = []
    for r in rows:
        if r["road_class"] not in out:
            out.append(r["road_class"])
    return out


def pi_figure(spec: SweepSpec, rows: list[dict], path: Path) -> Path | None:
    """Distribution of ACM's PI against its ACS twin, one box (and its points) per road class."""
    acm = [r for r in rows if r["controller"] == "acm" and r["pi_percent"] is not None]
    if not acm:
        return None
    classes = _classes(acm)
    data = [np.array([r["pi_percent"] for r in acm if r["road_class"] == c]) for c in classes]
    fig = _figure(max(5.0, 1.3 * len(classes) + 2), 4.2)
    ax = fig.add_subplot(1, 1, 1)
    ax.boxplot(data, showfliers=False, widths=0.5)
    ax.set_xticks(range(1, len(classes) + 1), classes)
    rng = np.random.default_rng(0)  # jitter only; the same picture every time
    for i, d in enumerate(data, start=1):
        ax.plot(i + rng.uniform(-0.18, 0.18, len(d)), d, ".", ms=3, alpha=0.5, color="tab:blue")
        ax.annotate(f"median {np.median(d):.1f} %\nmin {d.min():.1f} %  (n={len(d)})", (i, d.max()),
                    textcoords="offset points", xytext=(0, 6), ha="center", fontsize=7)
    ax.margins(y=0.18)
    ax.axhline(0.0, color="k", lw=0.8, ls="--")
    ax.set_ylabel("PI = (IAE_ACS - IAE_ACM) / IAE_ACS [%]")
    ax.set_xlabel("road class")
    ax.set_title(f"{spec.name}: where ACM beats ACS (above 0) and where not", fontsize=10)
    ax.grid(True, alpha=0.3)
    return _save(fig, path)


def _axis_values(rows: list[dict], path: str) -> list[Any]:
    vals = {r[path] for r in rows if r.get(path) is not None}
    try:
        return sorted(vals)
    except TypeError:
        return sorted(vals, key=str)


MAX_CELLS = 16  # distinct values an axis may have before the heatmap bins it (sampled axes)
BINS = 12


class _Cells:
    """Heatmap cells of one axis: its distinct values, or BINS equal bins when there are many (random / LHS)."""

    def __init__(self, values: list[Any]) -> None:
        self.numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
        self.binned = self.numeric and len(values) > MAX_CELLS
        if self.binned:
            self.lo, self.hi = float(values[0]), float(values[-1])
            w = (self.hi - self.lo) / BINS
            self.labels = [f"{self.lo + (k + 0.5) * w:.3g}" for k in range(BINS)]
        else:
            self.values = values
            self.where = {v: k for k, v in enumerate(values)}
            self.labels = [f"{v:g}" if isinstance(v, float) else str(v) for v in values]

    def __len__(self) -> int:
        return len(self.labels)

    def index(self, v: Any) -> int:
        if self.binned:
            return min(BINS - 1, int((float(v) - self.lo) / (self.hi - self.lo) * BINS))
        return self.where[v]

    def position(self, v: Any) -> float | None:
        """Where a value sits on the cell axis (fractional), or None if outside / not numeric."""
        if not self.numeric or not isinstance(v, (int, float)) or isinstance(v, bool):
            return None
        if self.binned:
            return (v - self.lo) / (self.hi - self.lo) * BINS - 0.5 if self.lo <= v <= self.hi else None
        vals = self.values
        return float(np.interp(v, vals, range(len(vals)))) if vals[0] <= v <= vals[-1] else None


def heatmap_figure(spec: SweepSpec, rows: list[dict], metric: str, path: Path) -> Path | None:
    """Mean of ``metric`` over the other axes on the (x, y) grid of ``spec.heatmap``; road classes x controllers.

    A white star marks where the base scenario's own value (today's default) sits on the grid.
    """
    if spec.heatmap is None:
        return None
    xp, yp = spec.heatmap
    ok = [r for r in rows if r["error"] is None]
    if not ok:
        return None
    xs, ys = _Cells(_axis_values(ok, xp)), _Cells(_axis_values(ok, yp))
    classes = _classes(ok)
    ctrls = [c for c in ("acs", "acm") if any(r["controller"] == c for r in ok)]
    fig = _figure(4.6 * len(ctrls) + 0.6, 3.6 * len(classes) + 0.4)
    for i, cls in enumerate(classes):
        base = next(b for b, bb in enumerate(spec.bases) if bb.road_class == cls)
        for j, c in enumerate(ctrls):
            grid = np.full((len(ys), len(xs)), np.nan)
            acc: dict[tuple[int, int], list[float]] = {}
            for r in ok:
                if r["road_class"] == cls and r["controller"] == c:
                    v = r[metric]
                    acc.setdefault((ys.index(r[yp]), xs.index(r[xp])), []).append(
                        math.inf if v is None else float(v))  # did not stop: the worst there is
            for (a, b), vals in acc.items():
                grid[a, b] = np.mean(vals)
            finite = grid[np.isfinite(grid)]
            ax = fig.add_subplot(len(classes), len(ctrls), i * len(ctrls) + j + 1)
            vmin, vmax = (finite.min(), finite.max()) if finite.size else (0.0, 1.0)
            im = ax.imshow(np.where(np.isfinite(grid), grid, np.nan), origin="lower", aspect="auto",
                           cmap="viridis_r", vmin=vmin, vmax=vmax if vmax > vmin else vmin + 1e-12)
            fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04).set_label(LABELS.get(metric, metric), fontsize=7)
            if len(xs) * len(ys) <= 64:
                for (a, b), _ in acc.items():
                    val = grid[a, b]
                    ax.text(b, a, "no stop" if not np.isfinite(val) else f"{val:.4g}", ha="center", va="center",
                            fontsize=6, color="w" if np.isfinite(val) and val > (vmin + vmax) / 2 else "k")
            ax.set_xticks(range(len(xs)), xs.labels, fontsize=7, rotation=45)
            ax.set_yticks(range(len(ys)), ys.labels, fontsize=7)
            ax.set_xlabel(xp + (" (binned)" if xs.binned else ""), fontsize=8)
            ax.set_ylabel(yp + (" (binned)" if ys.binned else ""), fontsize=8)
            ax.set_title(f"{cls}: {c.upper()}", fontsize=9)
            dx, dy = defaults_at(spec, base, xp), defaults_at(spec, base, yp)
            px, py = xs.position(dx), ys.position(dy)
            if px is not None and py is not None:
                ax.plot(px, py, "*", ms=14, mec="k", mfc="w")
                ax.set_title(f"{cls}: {c.upper()}  (\u2605 today: {dx:g}, {dy:g})", fontsize=9)
    fig.suptitle(f"{spec.name}: {LABELS.get(metric, metric)} (mean over the other axes)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    return _save(fig, path, layout=False)


def line_figure(spec: SweepSpec, rows: list[dict], path: Path) -> Path | None:
    """IAE and stopping distance against the one axis that varies (mean over the others), per class and controller."""
    varying = [a for a in spec.axes if len(a.rows) > 1]
    if len(varying) != 1:
        return None
    xp = varying[0].paths[0]
    style = "none" if varying[0].kind in ("random", "lhs") else "-"  # samples: points, not a line
    ok = [r for r in rows if r["error"] is None and isinstance(r.get(xp), (int, float))]
    if not ok:
        return None
    xs = _axis_values(ok, xp)
    fig = _figure(10, 4.2)
    axes = [fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)]
    for cls in _classes(ok):
        for c, marker in (("acs", "o"), ("acm", "s")):
            sel = [r for r in ok if r["road_class"] == cls and r["controller"] == c]
            if not sel:
                continue
            for ax, metric in zip(axes, ("iae", "stop_distance_m")):
                ys = [np.mean([math.nan if r[metric] is None else r[metric] for r in sel if r[xp] == x]) for x in xs]
                ax.plot(xs, ys, marker=marker, ls=style, ms=4 if style == "none" else 6, label=f"{cls} {c.upper()}")
    for ax, metric in zip(axes, ("iae", "stop_distance_m")):
        ax.set_xlabel(xp)
        ax.set_ylabel(LABELS[metric])
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"{spec.name}: {spec.description}", fontsize=10)
    return _save(fig, path)


def worst_rows(spec: SweepSpec, rows: list[dict], k: int | None = None) -> list[dict]:
    """The ``k`` worst points by ``spec.worst_by`` (a stop that never came counts as the worst)."""
    k = spec.worst if k is None else k
    m = spec.worst_by
    ok = [r for r in rows if r["error"] is None and not (m == "pi_percent" and r["controller"] != "acm")]

    def badness(r: dict) -> float:
        v = r[m]
        if v is None:
            return math.inf
        return -v if m in LOWER_IS_WORSE else v

    out, seen = [], set()
    for r in sorted(ok, key=lambda r: (-badness(r), r["index"])):
        # one file per distinct outcome: e.g. ACS cells that differ only in an ACM-only gain are the same stop
        sig = (r["road_class"], r["controller"], r["iae"], r["stop_distance_m"])
        if sig not in seen:
            seen.add(sig)
            out.append(r)
        if len(out) == k:
            break
    return out


def write_point(row: dict, folder: Path, stem: str) -> dict:
    """Write a point as a replayable scenario TOML (+ link-fault TOML); returns the files and replay command."""
    cfg = json.loads(row["config_json"])
    scenario = dict(cfg["scenario"])
    scenario["name"] = stem
    metrics = ", ".join(f"{k} {row[k]:.6g}" for k in ("iae", "stop_distance_m", "stop_distance_ratio_to_limit",
                                                        "pi_percent") if row.get(k) is not None)
    header = (f"abs-hil sweep point {row['point_hash'][:16]} (base {row['base']}, class {row['road_class']}, "
              f"controller {row['controller']}, link {row['link']})\n{metrics}")
    if cfg["link_faults"]:
        header += ("\nthe sweep ran it offline with FaultyLink (delays in whole periods); the lockstep run with the "
                   "fault file is the reference and may differ slightly")
    scenario["description"] = f"sweep point {row['point_hash'][:16]} of {row['base']}: {scenario.get('description', '')}"
    folder.mkdir(parents=True, exist_ok=True)
    scen_path = folder / f"{stem}.toml"
    scen_path.write_text(dumps(scenario, header))
    out = {"scenario": str(scen_path), "faults": None}
    if cfg["link_faults"]:
        faults = {k: {f: v for f, v in t.items()} for k, t in cfg["link_faults"].items()}
        fpath = folder / f"{stem}_faults.toml"
        fpath.write_text(dumps(faults, "link faults of this point (plant_hil.nodes.link_faults): abs-hil run --faults"))
        out["faults"] = str(fpath)
        out["replay"] = f"abs-hil run {scen_path} --lockstep --controller {row['controller']} --faults {fpath}"
    elif row["link"] == "dbc":
        out["replay"] = f"abs-hil run {scen_path} --lockstep --controller {row['controller']}"
    else:
        out["replay"] = f"abs-hil simulate {scen_path} --controller {row['controller']}"
    return out


def write_report(spec: SweepSpec, out: Path, table) -> dict:
    """Figures and worst points of the stored table into ``out``; returns what was written."""
    out = Path(out)
    cols = [c for c in table.column_names if c != "config_json"]
    rows = table.select(cols).to_pylist()
    figs = {}
    for name, fn in (("pi_by_road_class", lambda p: pi_figure(spec, rows, p)),
                     ("metrics_vs_axis", lambda p: line_figure(spec, rows, p)),
                     ("heatmap_iae", lambda p: heatmap_figure(spec, rows, "iae", p)),
                     ("heatmap_stop_distance", lambda p: heatmap_figure(spec, rows, "stop_distance_m", p)),
                     ("heatmap_stop_ratio", lambda p: heatmap_figure(spec, rows, "stop_distance_ratio_to_limit", p))):
        p = fn(out / f"{name}.png")
        if p is not None:
            figs[name] = str(p)
    worst = worst_rows(spec, rows)
    by_index = {idx: i for i, idx in enumerate(table.column("index").to_pylist())} if worst else {}
    written = []
    cfgs = table.column("config_json")
    for n, r in enumerate(worst, start=1):
        full = dict(r, config_json=cfgs[by_index[r["index"]]].as_py())
        stem = f"{n:02d}_{r['base']}_{r['controller']}_{r['point_hash'][:8]}"
        w = write_point(full, out / "worst", stem)
        w.update({k: r[k] for k in ("index", "point_hash", "controller", "base", "road_class", spec.worst_by)})
        w["values"] = {p: r[p] for p in spec.axis_paths}
        written.append(w)
    errors = [{"index": r["index"], "point_hash": r["point_hash"], "error": r["error"]} for r in rows if r["error"]]
    return {"figures": figs, "worst_by": spec.worst_by, "worst": written, "errors": errors[:20],
            "error_count": len(errors)}
