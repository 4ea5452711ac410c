#!/usr/bin/env python3
"""The wind cases of issue 38 on skydrop-sitl's PX4 personality (SIH, the real PX4's
simulator, has no wind): `skydrop eval --task mission --preset small` with the offline vehicle
as ArduPlane and as PX4, shipped models and expert, 300 held-out missions per row (seeds
9,000,000+), in calm air, 5 m/s from the west and 8 m/s from the north, each without and with
a 1 m/s gust. Writes docs/results/px4/wind.csv and wind.md (EXPERIMENTS.md section 11).

  python3 scripts/px4_wind_table.py [--skydrop target/release/skydrop] [--out docs/results/px4]
"""
import argparse
import csv
import json
import os
import subprocess
import tempfile

ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--skydrop", default="target/release/skydrop")
ap.add_argument("--out", default="docs/results/px4")
ap.add_argument("--episodes", type=int, default=300)
a = ap.parse_args()
rows = []
for wind, name in [("0,0", "calm"), ("0,5", "5 m/s from W"), ("-8,0", "8 m/s from N")]:
    for gust in (0, 1):
        for pers in ("ardupilot", "px4"):
            for pol in ("model", "expert"):
                with tempfile.NamedTemporaryFile(suffix=".json") as j:
                    subprocess.run([a.skydrop, "eval", "--task", "mission", "--preset", "small",
                                    "--episodes", str(a.episodes), "--seed-base", "9000000",
                                    "--personality", pers, "--policy", pol, f"--wind={wind}",
                                    "--gust-std", str(gust), "--json", j.name],
                                   check=True, capture_output=True)
                    d = json.load(open(j.name))
                rows.append({"wind": name, "gust_std_m_s": gust, "personality": pers, "policy": pol,
                             "episodes": d["episodes"], "success_rate": d["success_rate"],
                             "real_impact_median_m": d["real_impact_error_m"]["median"],
                             "real_impact_cep50_m": d["real_impact_cep50_m"],
                             "real_impact_r95_m": d["real_impact_r95_m"]})
os.makedirs(a.out, exist_ok=True)
with open(os.path.join(a.out, "wind.csv"), "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
lines = ["| wind | gust std | policy | ArduPlane: success, median (m) | PX4: success, median (m) |",
         "|---|---|---|---|---|"]
for r in rows:
    if r["personality"] != "ardupilot":
        continue
    p = next(x for x in rows if x["personality"] == "px4" and x["wind"] == r["wind"]
             and x["gust_std_m_s"] == r["gust_std_m_s"] and x["policy"] == r["policy"])
    lines.append(f"| {r['wind']} | {r['gust_std_m_s']} | {r['policy']} | {r['success_rate']:.3f}, "
                 f"{r['real_impact_median_m']:.2f} | {p['success_rate']:.3f}, {p['real_impact_median_m']:.2f} |")
open(os.path.join(a.out, "wind.md"), "w").write("\n".join(lines) + "\n")
print("\n".join(lines))
