#!/usr/bin/env python3
"""Issue 39's calibration of the predicted P(hit): `skydrop eval --task mission` (shipped
models, 1000 held-out missions per row, seeds 9,000,000+) in the conditions below, each
release's predicted P(hit) in ten bins against the observed hit rate (real impact within
R_fine). Writes docs/results/odds/calibration.csv (one row per condition and bin) and
calibration.md (EXPERIMENTS.md section 12).

  python3 scripts/odds_calibration.py [--skydrop target/release/skydrop] [--out docs/results/odds]
"""
import argparse
import csv
import json
import os
import subprocess
import tempfile

CONDITIONS = [
    ("small", "0,5", 0.0), ("small", "0,5", 1.0), ("small", "0,5", 2.0),
    ("paper", "0,10", 0.0), ("paper", "0,10", 1.0), ("paper", "0,10", 2.0),
]

ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--skydrop", default="target/release/skydrop")
ap.add_argument("--out", default="docs/results/odds")
ap.add_argument("--episodes", type=int, default=1000)
ap.add_argument("--threads", type=int, default=1)
a = ap.parse_args()
rows, lines = [], ["| preset | wind N,E (m/s) | gust std (m/s) | success | real CEP50 (m) | bins with >= 100 releases: predicted / observed (releases) | worst gap (points) |",
                   "|---|---|---|---|---|---|---|"]
for preset, wind, gust in CONDITIONS:
    with tempfile.NamedTemporaryFile(suffix=".json") as j:
        subprocess.run([a.skydrop, "eval", "--task", "mission", "--preset", preset, "--episodes",
                        str(a.episodes), "--seed-base", "9000000", f"--wind={wind}", "--gust-std",
                        str(gust), "--threads", str(a.threads), "--json", j.name],
                       check=True, capture_output=True)
        d = json.load(open(j.name))
    big, worst = [], 0.0
    for b in d["hit_calibration"]["bins"]:
        rows.append({"preset": preset, "wind_ne_m_s": wind, "gust_std_m_s": gust,
                     "p_lo": b["p_lo"], "p_hi": b["p_hi"], "releases": b["count"],
                     "predicted": round(b["predicted"], 4), "observed": round(b["observed"], 4)})
        if b["count"] >= 100:
            big.append(f"{b['predicted']:.3f} / {b['observed']:.3f} ({b['count']})")
            worst = max(worst, abs(b["predicted"] - b["observed"]) * 100)
    lines.append(f"| {preset} | {wind} | {gust:g} | {d['success_rate']:.3f} | "
                 f"{d['real_impact_cep50_m']:.2f} | {'; '.join(big)} | {worst:.1f} |")
os.makedirs(a.out, exist_ok=True)
with open(os.path.join(a.out, "calibration.csv"), "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
open(os.path.join(a.out, "calibration.md"), "w").write("\n".join(lines) + "\n")
print("\n".join(lines))
