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

BATCHES = [
    ("calm", "calm", "estimated", "-", ""),
    ("w5", "5 m/s from 270", "estimated", "-", ""),
    ("w5-live-mean", "5 m/s from 270", "live-mean", "-", ""),
    ("w5-delay150", "5 m/s from 270", "estimated", "150 ms each way", " --delay-ms 37.5"),
    ("w8-turb2", "8 m/s from 270, SIM_WIND_TURB 2", "estimated", "-", " --turb 2"),
]


def main():
    root = sys.argv[1] if len(sys.argv) > 1 else "docs/results/arduplane"
    print("# ArduPlane SITL, shipped models (issue 36)\n")
    print("ArduPlane 4.7-dev SITL (../shared/arduplane), x4, instance 1, missions/ap01-ap10, "
          "the small preset's shipped models, `--link-latency-ms auto` (the default). A flight is "
          "judged from its release state with the wind set (ArduPlane drops no payload). Command: "
          "`.venv/bin/python scripts/arduplane_flights.py --skydrop BIN --out "
          "docs/results/arduplane/BATCH --winds W --policies model --speedup 4 --instance 1 "
          "[--delay-ms 37.5] [--turb 2] --fly-args '--impact-model MODEL'`.\n")
    print("| batch | wind | impact model | link | flights | delivered (judged <= 10 m) | breaches "
          "| judged median / max m | predicted median m | measured latency median ms |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, wind, model, link, _ in BATCHES:
        path = os.path.join(root, name, "flights.csv")
        if not os.path.exists(path):
            continue
        rows = list(csv.DictReader(open(path)))
        judged = [float(r["judged_impact_error_m"]) for r in rows if r["judged_impact_error_m"]]
        pred = [float(r["predicted_impact_error_m"]) for r in rows if r["predicted_impact_error_m"]]
        lat = []
        for f in glob.glob(os.path.join(root, name, "*", "result.json")):
            m = json.load(open(f)).get("link_latency_ms") or {}
            if isinstance(m, dict) and m.get("measured_median") is not None:
                lat.append(m["measured_median"])
        ok = sum(r["success"] == "True" for r in rows)
        br = sum(r["breach"] == "True" for r in rows)
        lat_s = f"{statistics.median(lat):.1f}" if lat else "-"
        print(f"| {name} | {wind} | {model} | {link} | {len(rows)} | {ok} | {br} | "
              f"{statistics.median(judged):.2f} / {max(judged):.2f} | "
              f"{statistics.median(pred):.2f} | {lat_s} |")


if __name__ == "__main__":
    main()
