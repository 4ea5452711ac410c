#!/usr/bin/env python3
"""`--min-hit-probability 0.8` over both presets' default envelopes (issue 39, part 3;
EXPERIMENTS.md section 13): per cell, the payloads released, the share of them within R_fine,
the no_drop share and success over all missions (the shipped pair, 1000 missions per cell,
seeds 7,000,000+, `--link-latency-ms cell`, the default `--max-passes 3`). Give the two
envelope directories, or let it run them:

  skydrop envelope --preset P --episodes 1000 --policies learned --link-latency-ms cell \\
      --min-hit-probability 0.8 --out DIR

Writes docs/results/odds/min-hit-envelope.{csv,md}.

  python3 scripts/min_hit_envelope_table.py [--small DIR] [--paper DIR] [--skydrop PATH]
"""
import argparse
import csv
import os
import subprocess
import tempfile

OUT = "docs/results/odds"
ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--small")
ap.add_argument("--paper")
ap.add_argument("--skydrop", default="target/release/skydrop")
ap.add_argument("--episodes", type=int, default=1000)
a = ap.parse_args()

rows = []
for preset in ("small", "paper"):
    d = getattr(a, preset)
    if d is None:
        d = os.path.join(tempfile.mkdtemp(), preset)
        subprocess.run([a.skydrop, "envelope", "--preset", preset, "--episodes", str(a.episodes),
                        "--policies", "learned", "--link-latency-ms", "cell",
                        "--min-hit-probability", "0.8", "--out", d], check=True,
                       capture_output=True)
    for r in csv.DictReader(open(os.path.join(d, "envelope.csv"))):
        if r["policy"] != "learned":
            continue
        n, rel, hits = int(r["episodes"]), int(r["releases"]), int(r["release_hits"])
        rows.append({"preset": preset, "cell": int(r["cell"]),
                     "wind_speed_m_s": float(r["wind_speed_m_s"]),
                     "wind_from_deg": float(r["wind_from_deg"]),
                     "gust_std_m_s": float(r["gust_std_m_s"]), "latency_ms": float(r["latency_ms"]),
                     "eta_turn": float(r["eta_turn"]), "missions": n, "released": rel,
                     "released_inside": hits,
                     "inside_share_of_released": round(hits / rel, 4) if rel else None,
                     "no_drop_share": round(int(r["no_drops"]) / n, 4),
                     "success_rate": float(r["success_rate"])})
with open(os.path.join(OUT, "min-hit-envelope.csv"), "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
lines = []
for preset in ("small", "paper"):
    rs = [r for r in rows if r["preset"] == preset]
    shares = [r["inside_share_of_released"] for r in rs if r["inside_share_of_released"] is not None]
    below = [r for r in rs if r["inside_share_of_released"] is not None and r["inside_share_of_released"] < 0.8]
    lines.append(f"**{preset}**: {len(rs)} cells; the released inside R_fine: lowest "
                 f"{min(shares):.3f}, cells below 0.8: {len(below)}; no_drop share: mean "
                 f"{sum(r['no_drop_share'] for r in rs) / len(rs):.3f}, highest "
                 f"{max(r['no_drop_share'] for r in rs):.3f}; success mean "
                 f"{sum(r['success_rate'] for r in rs) / len(rs):.3f}")
    lines.append("")
    lines.append("| cell | wind m/s from | gust | latency ms | eta | released | inside / released | no_drop share | success |")
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for r in rs:
        share = "-" if r["inside_share_of_released"] is None else f"{r['inside_share_of_released']:.3f}"
        lines.append(f"| {r['cell']} | {r['wind_speed_m_s']:g} from {r['wind_from_deg']:g} | "
                     f"{r['gust_std_m_s']:g} | {r['latency_ms']:g} | {r['eta_turn']:g} | "
                     f"{r['released']} | {share} | {r['no_drop_share']:.3f} | {r['success_rate']:.3f} |")
    lines.append("")
open(os.path.join(OUT, "min-hit-envelope.md"), "w").write("\n".join(lines))
print("\n".join(l for l in lines if l.startswith("**")))
