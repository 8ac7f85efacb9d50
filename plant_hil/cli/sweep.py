"""`abs-hil sweep SPEC.toml --out DIR`: many offline runs over scenario fields, on Dask (plant_hil.sweep).

Every point is validated before anything runs (exit 2 naming the file and the field); the points run on a
LocalCluster of processes on 127.0.0.1 (one worker per core) unless ``--scheduler tcp://HOST:PORT`` names a
running cluster, or ``--serial`` runs them in this process. Results stream to DIR/points/ (Parquet); re-running
the same spec skips stored points. At the end: figures, the worst points as replayable scenario files,
DIR/sweep.json.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

from plant_hil.cli.run_output import check_out_dir
from plant_hil.runs.out_lock import hold_out_dir
from plant_hil.sweep.spec import LINKS, code_fingerprint, count_points, expand, load_spec


def register(sub) -> None:
    p = sub.add_parser("sweep", help="many offline runs over scenario fields on Dask: Parquet table, maps, worst points")
    p.add_argument("spec", type=Path, help="sweep spec TOML or packaged spec name (latency, ...; see plant_hil/sweep/spec.py)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/sweep-<spec name>)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT", help="a running Dask scheduler")
    g.add_argument("--serial", action="store_true", help="no Dask: run the points one by one in this process")
    p.add_argument("--workers", type=int, default=None, help="LocalCluster workers (default: one per core)")
    p.add_argument("--link", choices=LINKS, default=None,
                   help="offline: no link; dbc: every value through the DBC's encode/decode, as on the bus "
                        "(default: the spec's link, else offline)")
    p.add_argument("--batch", type=int, default=None, help="points per Dask task (default: automatic, 1..16)")
    p.add_argument("--max-points", type=int, default=2_000_000, help="refuse specs with more points (default 2e6)")
    p.add_argument("--dry-run", action="store_true", help="validate every point, print the count, run nothing")
    p.add_argument("--flush-s", type=float, default=2.0, help="store finished rows at least this often (default 2 s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-report", action="store_true", help="no figures or worst points at the end")
    p.set_defaults(func=run)


def _err(msg: str) -> int:
    print(f"abs-hil sweep: error: {msg}", file=sys.stderr)
    return 2


def run(args) -> int:
    from plant_hil import data

    args.spec = data.locate("sweep", args.spec)  # a packaged name (latency) becomes its file: copied to DIR/spec.toml
    spec = load_spec(args.spec, link=args.link)  # ConfigError -> exit 2 (cli.main)
    n = count_points(spec)
    if n > args.max_points:
        return _err(f"{args.spec}: {n} points, more than --max-points {args.max_points}")
    if args.workers is not None and args.workers < 1:
        return _err(f"--workers: an integer >= 1 (got {args.workers})")
    if not args.flush_s >= 0:
        return _err(f"--flush-s: seconds >= 0 (got {args.flush_s})")
    if args.batch is not None and args.batch < 1:
        return _err(f"--batch: an integer >= 1 (got {args.batch})")
    t0 = time.perf_counter()
    points = list(expand(spec))  # validates every point before anything runs (ConfigError -> exit 2)
    shape = " x ".join([f"{len(spec.bases)} bases"] + [f"{len(a.rows)} {a.label}" for a in spec.axes]
                       + [f"{n // max(1, len(spec.bases) * spec.n_grid())} controllers"])
    print(f"sweep {spec.name}: {n} points ({shape}), link {spec.link}; all valid "
          f"({time.perf_counter() - t0:.2f} s)", flush=True)
    if args.dry_run:
        return 0
    out = args.out or Path("runs") / f"sweep-{spec.name}"
    problem = check_out_dir(out)
    if problem:
        return _err(problem)
    with hold_out_dir(out, "abs-hil sweep"):  # a second sweep (or run) into this folder is refused meanwhile
        return _run(args, spec, points, n, out)


def _run(args, spec, points, n: int, out: Path) -> int:
    from plant_hil.sweep.engine import connect, run_sweep
    from plant_hil.sweep.report import write_report
    from plant_hil.sweep.store import read_table

    client = cluster = None
    try:
        if not args.serial:
            client, cluster = connect(args.scheduler, args.workers)
            where = args.scheduler or f"LocalCluster {client.scheduler.address}"
            print(f"dask: {where}, {sum(client.nthreads().values())} worker threads; dashboard {client.dashboard_link}",
                  flush=True)
        try:
            res = run_sweep(spec, out, client=client, serial=args.serial, progress=not args.no_progress,
                            batch=args.batch, points=points, flush_s=args.flush_s)
        except ValueError as exc:  # the out folder holds another sweep's table
            return _err(str(exc))
        except KeyboardInterrupt:
            print(f"abs-hil sweep: interrupted; the finished points are stored in {out}/points/: run the same "
                  "command again to resume", file=sys.stderr, flush=True)
            raise
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    try:
        shutil.copyfile(spec.source, out / "spec.toml")  # the resolved file: a packaged name is not a path
    except shutil.SameFileError:
        pass
    dup = f", {res.duplicates} grid cells repeat another cell's config (run once)" if res.duplicates else ""
    print(f"{res.ran} points run ({res.failed} failed), {res.skipped} already stored{dup}; {res.wall_s:.1f} s, "
          f"{res.points_per_s:.1f} points/s on {res.workers} worker thread(s), batch {res.batch} -> {out}/points/",
          flush=True)
    doc = {"spec": str(args.spec), "name": spec.name, "code": code_fingerprint(), "description": spec.description, "points": n,
           "link": spec.link, "axes": [{"paths": list(a.paths), "kind": a.kind, "n": len(a.rows)} for a in spec.axes],
           "bases": [{"scenario": str(b.path), "class": b.road_class} for b in spec.bases],
           "last_run": {"ran": res.ran, "failed": res.failed, "skipped": res.skipped, "duplicates": res.duplicates, "wall_s": res.wall_s,
                        "points_per_s": res.points_per_s, "worker_threads": res.workers, "batch": res.batch,
                        "scheduler": args.scheduler or ("serial" if args.serial else "LocalCluster"),
                        "dashboard": res.dashboard}}
    if not args.no_report:
        table = read_table(out, hashes={p.hash for p in points})  # rows of this spec (an edited spec may leave others)
        rep = write_report(spec, out, table)
        doc.update(rep)
        doc["stored_rows"] = table.num_rows
        for name, path in rep["figures"].items():
            print(f"figure {name}: {path}")
        if rep["worst"]:
            print(f"worst {len(rep['worst'])} points by {spec.worst_by}:")
            for w in rep["worst"]:
                vals = ", ".join(f"{k} = {v!r}" for k, v in w["values"].items())
                metric = w[spec.worst_by]
                print(f"  #{w['index']} {w['base']} {w['controller'].upper()} {vals}: {spec.worst_by} "
                      f"{'no stop' if metric is None else format(metric, '.4g')}\n    replay: {w['replay']}")
        if rep["error_count"]:
            print(f"{rep['error_count']} points failed, e.g. #{rep['errors'][0]['index']}: {rep['errors'][0]['error']}")
    (out / "sweep.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")
    return 0
