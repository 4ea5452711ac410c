#!/usr/bin/env python3
"""The table of the ArduPlane SITL batches of issue 36 (EXPERIMENTS.md 10), from their committed
flights.csv and result.json files: docs/results/arduplane/<batch>/.

  python3 scripts/arduplane_table.py [docs/results/arduplane] > docs/results/arduplane/README.md
"""
import csv
import glob
import json
import os
import statistics
import sys

# name | estimator (commit) | wind m/s | impact model | link | settle (wall s at x4) | observe s
BATCH_TABLE = """
calm | LS 3 states (938b76c) | calm | estimated | - | 0 | -
w5 | LS 3 states (938b76c) | 5 from 270 | estimated | - | 0 | -
w5-live-mean | - (938b76c) | 5 from 270 | live-mean | - | 0 | -
w5-delay150 | LS 3 states (938b76c) | 5 from 270 | estimated | 150 ms each way | 0 | -
w8-turb2 | LS 3 states (938b76c) | 8 from 270, turb 2 | estimated | - | 0 | -
ls2-calm | LS + lag (5166c85) | calm | estimated | - | 0 | -
ls2-calm-obs | LS + lag (5166c85) | calm | estimated | - | 0 | 60
ls2-w5-obs | LS + lag (5166c85) | 5 from 270 | estimated | - | 0 | 60
kf-calm | Kalman (16faa67) | calm | estimated | - | 0 | 60
kf-w5 | Kalman (16faa67) | 5 from 270 | estimated | - | 15 | 60
kf-w5-early | Kalman (16faa67) | 5 from 270 | estimated | - | 0 | 60
kf-w5-delay150 | Kalman (16faa67) | 5 from 270 | estimated | 150 ms each way | 15 | 60
kf-w8-turb2 | Kalman (16faa67) | 8 from 270, turb 2 | estimated | - | 15 | 60
"""
BATCHES = [tuple(c.strip() for c in line.split("|")) for line in BATCH_TABLE.strip().splitlines()]


def med(v):
    return f"{statistics.median(v):.2f}" if v else "-"


def floats(rows, k):
    return [float(r[k]) for r in rows if r.get(k) not in (None, "")]


def main():
    root = sys.argv[1] if len(sys.argv) > 1 else "docs/results/arduplane"
    print("# ArduPlane SITL, shipped models (issue 36)\n")
    print("ArduPlane 4.7-dev SITL (../shared/arduplane), x4, instance 1, missions/ap01-ap10, "
          "the small preset's shipped models, `--link-latency-ms auto` (the default). A flight is "
          "judged from the vehicle's state when the release reached it (on the vehicle's clock, "
          "from the tlog: scripts/arduplane_flights.py release_from_tlog) with the wind set "
          "(ArduPlane drops no payload); `from fix`: judged from result.json's release state, the "
          "newest fix at the ACK, as before 2026-12-22 evening (a fix period stale on ArduPlane's "
          "bursty telemetry). The first five batches were flown before and re-judged "
          "(`--rejudge`). Command: `.venv/bin/python scripts/arduplane_flights.py --skydrop BIN "
          "--out docs/results/arduplane/BATCH --winds W --policies model --speedup 4 --instance 1 "
          "[--delay-ms 37.5] [--turb 2] [--settle-s S] --fly-args '--impact-model MODEL "
          "[--wind-observe-s 60]'`; `settle`: wall s ArduPlane loitered in the set wind before "
          "fly started (0: at once after the take-off); `observe`: fly's --wind-observe-s.\n")
    print("| batch | estimator | wind m/s | impact model | link | settle s | observe s | flights "
          "| delivered (judged <= 10 m) | breaches | judged median / max m | from fix median m "
          "| predicted median m | wind error at release median m/s | measured latency median ms |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, est, wind, model, link, settle, obs in BATCHES:
        path = os.path.join(root, name, "flights.csv")
        if not os.path.exists(path):
            continue
        rows = list(csv.DictReader(open(path)))
        judged = floats(rows, "judged_impact_error_m")
        lat = []
        for f in glob.glob(os.path.join(root, name, "*", "result.json")):
            m = json.load(open(f)).get("link_latency_ms") or {}
            if isinstance(m, dict) and m.get("measured_median") is not None:
                lat.append(m["measured_median"])
        ok = sum(r["success"] == "True" for r in rows)
        br = sum(r["breach"] == "True" for r in rows)
        lat_s = f"{statistics.median(lat):.1f}" if lat else "-"
        print(f"| {name} | {est} | {wind} | {model} | {link} | {settle} | {obs} | {len(rows)} | "
              f"{ok} | {br} | {med(judged)} / {max(judged):.2f} | "
              f"{med(floats(rows, 'judged_from_fix_m'))} | "
              f"{med(floats(rows, 'predicted_impact_error_m'))} | "
              f"{med(floats(rows, 'wind_estimate_error_m_s'))} | {lat_s} |")


if __name__ == "__main__":
    main()
