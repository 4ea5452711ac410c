#!/usr/bin/env python3
"""`--min-hit-probability` in the gust cells (issue 39, parts 2 and 3): `skydrop eval --task
mission`, shipped models, 1000 held-out missions per row (seeds 9,000,000+), without and with
a threshold, one pass or three (`--max-passes`), at the start height or with the drop height
free down to the preset's floor (`--drop-alt-min-m`): the share released, the share of the
released that landed within R_fine, the no_drop share, success over all missions, CEP50 and
the missions released on a later pass. Writes docs/results/odds/no-drop.{csv,md}
(EXPERIMENTS.md sections 12, 13).

  python3 scripts/no_drop_table.py [--skydrop target/release/skydrop] [--out docs/results/odds]
"""
import argparse
import csv
import json
import os
import subprocess
import tempfile

ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--skydrop", default="target/release/skydrop")
ap.add_argument("--out", default="docs/results/odds")
ap.add_argument("--episodes", type=int, default=1000)
a = ap.parse_args()
rows = []
FLOOR = {"small": 80, "paper": 1000}
VARIANTS = [(0.0, 1, False), (0.5, 1, False), (0.8, 1, False), (0.8, 3, False),
            (0.0, 1, True), (0.8, 3, True)]
for preset, wind, gust in [("small", "0,5", 2.0), ("paper", "0,10", 1.0), ("paper", "0,10", 2.0)]:
    for p, passes, floor in VARIANTS:
        with tempfile.TemporaryDirectory() as d:
            j = os.path.join(d, "e.json")
            extra = ["--drop-alt-min-m", str(FLOOR[preset])] if floor else []
            subprocess.run([a.skydrop, "eval", "--task", "mission", "--preset", preset,
                            "--episodes", str(a.episodes), "--seed-base", "9000000",
                            f"--wind={wind}", "--gust-std", str(gust), "--min-hit-probability",
                            str(p), "--max-passes", str(passes), *extra, "--json", j,
                            "--out", d], check=True, capture_output=True)
            s = json.load(open(j))
            eps = list(csv.DictReader(open(os.path.join(d, "episodes.csv"))))
        r_fine = 10.0 if preset == "small" else 30.0
        released = [e for e in eps if e["real_impact_error_m"] not in ("", None)]
        hits = [e for e in released if float(e["real_impact_error_m"]) <= r_fine]
        rows.append({"preset": preset, "wind_ne_m_s": wind, "gust_std_m_s": gust,
                     "min_hit_probability": p, "max_passes": passes,
                     "drop_alt_min_m": FLOOR[preset] if floor else "",
                     "missions": len(eps),
                     "released": len(released), "hits": len(hits),
                     "hit_share_of_released": round(len(hits) / max(len(released), 1), 4),
                     "no_drop": s["failures"].get("no_drop", 0),
                     "success_rate": s["success_rate"],
                     "real_impact_cep50_m": s.get("real_impact_cep50_m"),
                     "released_on_a_later_pass": sum(1 for e in released
                                                     if int(e.get("passes") or 1) > 1)})
os.makedirs(a.out, exist_ok=True)
with open(os.path.join(a.out, "no-drop.csv"), "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
lines = ["| preset | wind N,E | gust std | --min-hit-probability | --max-passes | --drop-alt-min-m | released (on a later pass) | of them within R_fine | no_drop | success (all missions) | CEP50 m |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
for r in rows:
    cep = "-" if r["real_impact_cep50_m"] is None else f"{r['real_impact_cep50_m']:.1f}"
    lines.append(f"| {r['preset']} | {r['wind_ne_m_s']} | {r['gust_std_m_s']:g} | {r['min_hit_probability']:g} | "
                 f"{r['max_passes']} | {r['drop_alt_min_m'] or '-'} | {r['released']} ({r['released_on_a_later_pass']}) | "
                 f"{r['hit_share_of_released']:.3f} | {r['no_drop']} | {r['success_rate']:.3f} | {cep} |")
open(os.path.join(a.out, "no-drop.md"), "w").write("\n".join(lines) + "\n")
print("\n".join(lines))
