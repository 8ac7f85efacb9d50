"""A tester node that polls the ECU's live DIDs at a fixed rate (bench/diag_impact.py, soak-style checks).

    python -m plant_hil.nodes.diag_poller --bus SPEC --rate-hz 100 --out stats.json [--ready-file F] [--duration-s N]
        [--fd]

Each period one ReadDataByIdentifier of the live DIDs (slip, mu-hat, active model, ECU mode, vehicle speed);
requests before the ECU is up simply time out and are counted. On SIGTERM it writes its counts to --out.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

LIVE = ("slip", "mu_hat", "active_model", "ecu_mode", "vehicle_speed")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m plant_hil.nodes.diag_poller", description=__doc__.split("\n")[0])
    p.add_argument("--bus", default=None)
    p.add_argument("--rate-hz", type=float, default=100.0)
    p.add_argument("--dids", default=",".join(LIVE), help=f"comma-separated DID names (default {','.join(LIVE)})")
    p.add_argument("--duration-s", type=float, default=600.0)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--ready-file", type=Path, default=None)
    p.add_argument("--fd", action="store_true", help="the ECU's ISO-TP link is on CAN FD ([can] fd = true)")
    p.add_argument("--dtc-every-s", type=float, default=0.0,
                   help="also read the DTCs (mask 0x2F) this often, e.g. for the dashboard's DTC panel (0: never)")
    a = p.parse_args(argv)
    if not 0 < a.rate_hz <= 1000:
        p.error("--rate-hz: expected 0 < rate <= 1000")
    from udsoncan.exceptions import NegativeResponseException, TimeoutException

    from ecu.process_guard import StopFlag, die_with_parent
    from plant_hil.nodes.diag_tester import open_tester, read_dids

    die_with_parent()
    stop = StopFlag()
    from plant_hil.nodes.diag_tester import read_dtcs

    stats = {"dtc_reads": 0, "requests": 0, "answered": 0, "timeouts": 0, "negative": 0, "late_periods": 0, "rtt_us": []}
    with open_tester(a.bus, secret=None, p2_timeout_s=0.2, request_timeout_s=0.5, fd=a.fd) as t:
        if a.ready_file:
            a.ready_file.write_text(str(time.time()))
        d = t.description
        ids = [d.did_by_name(n).id for n in a.dids.split(",")]
        period = 1.0 / a.rate_hz
        nxt = t0 = last_dtc = time.monotonic()
        while not stop() and time.monotonic() - t0 < a.duration_s:
            s = time.monotonic()
            stats["requests"] += 1
            try:
                if a.dtc_every_s > 0 and s - last_dtc >= a.dtc_every_s:
                    last_dtc = s
                    read_dtcs(t.client, 0x2F)
                    stats["dtc_reads"] += 1
                read_dids(t.client, d, ids)
                stats["answered"] += 1
                if len(stats["rtt_us"]) < 100_000:
                    stats["rtt_us"].append(round((time.monotonic() - s) * 1e6))
            except TimeoutException:
                stats["timeouts"] += 1
            except NegativeResponseException:
                stats["negative"] += 1
            nxt += period
            delay = nxt - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                stats["late_periods"] += 1
                nxt = time.monotonic()
    if a.out:
        a.out.write_text(json.dumps(stats))
    return 0


if __name__ == "__main__":
    sys.exit(main())
