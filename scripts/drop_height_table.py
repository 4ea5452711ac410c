#!/usr/bin/env python3
"""The drop height as a decision (issue 39, part 2; EXPERIMENTS.md section 13).

1. The paper default envelope's 36 gust cells (docs/results/drop-height/paper-gust-grid.toml),
   the shipped pair, 1000 missions per cell (seeds 7,000,000+, `--link-latency-ms cell` as the
   committed envelope), at the start height and with `--drop-alt-min-m 1000` (the preset's
   floor): success over all missions, CEP50 and R95 of the real impacts, cell by cell.
   Give the two envelope directories (`--fixed DIR --floor DIR`) or let it run them.
2. The learned aiming at a height it was not given: calm and no-gust cells, every mission
   forced to the preset's floor (`--drop-alt-min-m F --drop-alt-max-m F`) against the heights
   the missions start at: success and the real impact median, 1000 held-out missions each.

Writes docs/results/drop-height/gust-cells.{csv,md}, aim-at-height.{csv,md} and keeps the two
envelopes' rows (fixed-envelope.csv, floor-envelope.csv).

  python3 scripts/drop_height_table.py [--skydrop target/release/skydrop] [--fixed DIR --floor DIR]
"""
import argparse
import csv
import json
import os
import shutil
import subprocess
import tempfile

OUT = "docs/results/drop-height"
GRID = os.path.join(OUT, "paper-gust-grid.toml")

ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--skydrop", default="target/release/skydrop")
ap.add_argument("--fixed")
ap.add_argument("--floor")
ap.add_argument("--episodes", type=int, default=1000)
a = ap.parse_args()


def envelope(extra, out):
    subprocess.run([a.skydrop, "envelope", "--preset", "paper", "--episodes", str(a.episodes),
                    "--policies", "learned", "--link-latency-ms", "cell", "--grid", GRID,
                    *extra, "--out", out], check=True, capture_output=True)
    return out


tmp = tempfile.mkdtemp()
fixed = a.fixed or envelope([], os.path.join(tmp, "fixed"))
floor = a.floor or envelope(["--drop-alt-min-m", "1000"], os.path.join(tmp, "floor"))
shutil.copy(os.path.join(fixed, "envelope.csv"), os.path.join(OUT, "fixed-envelope.csv"))
shutil.copy(os.path.join(floor, "envelope.csv"), os.path.join(OUT, "floor-envelope.csv"))


def rows(d):
    return {r["cell"]: r for r in csv.DictReader(open(os.path.join(d, "envelope.csv")))
            if r["policy"] == "learned"}


f, g = rows(fixed), rows(floor)
num = lambda r, k: float(r[k]) if r.get(k) not in (None, "") else float("nan")
table = []
for cell in sorted(f, key=int):
    r0, r1 = f[cell], g[cell]
    table.append({"cell": int(cell), "wind_speed_m_s": r0["wind_speed_m_s"],
                  "wind_from_deg": r0["wind_from_deg"], "gust_std_m_s": r0["gust_std_m_s"],
                  "latency_ms": r0["latency_ms"], "eta_turn": r0["eta_turn"],
                  "success_fixed": num(r0, "success_rate"), "success_floor": num(r1, "success_rate"),
                  "cep50_fixed_m": num(r0, "real_impact_median_m"),
                  "cep50_floor_m": num(r1, "real_impact_median_m"),
                  "r95_fixed_m": num(r0, "real_impact_r95_m"), "r95_floor_m": num(r1, "real_impact_r95_m"),
                  "flight_time_fixed_s": num(r0, "flight_time_median_s"),
                  "flight_time_floor_s": num(r1, "flight_time_median_s")})
with open(os.path.join(OUT, "gust-cells.csv"), "w", newline="") as fh:
    w = csv.DictWriter(fh, fieldnames=list(table[0]))
    w.writeheader()
    w.writerows(table)
mean = lambda k: sum(t[k] for t in table) / len(table)
lines = ["| cell | wind m/s from | latency ms | eta | success fixed | success floor | CEP50 fixed m | CEP50 floor m | R95 fixed m | R95 floor m | flight s fixed | flight s floor |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|"]
for t in table:
    lines.append(f"| {t['cell']} | {float(t['wind_speed_m_s']):g} from {float(t['wind_from_deg']):g} | "
                 f"{float(t['latency_ms']):g} | {float(t['eta_turn']):g} | {t['success_fixed']:.3f} | "
                 f"{t['success_floor']:.3f} | {t['cep50_fixed_m']:.1f} | {t['cep50_floor_m']:.1f} | "
                 f"{t['r95_fixed_m']:.1f} | {t['r95_floor_m']:.1f} | {t['flight_time_fixed_s']:.0f} | "
                 f"{t['flight_time_floor_s']:.0f} |")
lines.append(f"| mean | | | | {mean('success_fixed'):.3f} | {mean('success_floor'):.3f} | "
             f"{mean('cep50_fixed_m'):.1f} | {mean('cep50_floor_m'):.1f} | {mean('r95_fixed_m'):.1f} | "
             f"{mean('r95_floor_m'):.1f} | {mean('flight_time_fixed_s'):.0f} | {mean('flight_time_floor_s'):.0f} |")
open(os.path.join(OUT, "gust-cells.md"), "w").write("\n".join(lines) + "\n")
print("\n".join(lines))

aim = []
for preset, floor_m, wind in [("paper", 1000, "0,10"), ("paper", 1000, "0,0"), ("small", 80, "0,5"),
                              ("small", 80, "0,0")]:
    for forced in (False, True):
        with tempfile.TemporaryDirectory() as d:
            j = os.path.join(d, "e.json")
            extra = ["--drop-alt-min-m", str(floor_m), "--drop-alt-max-m", str(floor_m)] if forced else []
            subprocess.run([a.skydrop, "eval", "--task", "mission", "--preset", preset,
                            "--episodes", str(a.episodes), "--seed-base", "9000000",
                            f"--wind={wind}", *extra, "--json", j, "--out", d],
                           check=True, capture_output=True)
            s = json.load(open(j))
            eps = list(csv.DictReader(open(os.path.join(d, "episodes.csv"))))
        alts = sorted(float(e["release_alt_m"]) for e in eps if e["release_alt_m"])
        aim.append({"preset": preset, "wind_ne_m_s": wind,
                    "drop_height": f"{floor_m} m" if forced else "start height",
                    "missions": len(eps), "success_rate": s["success_rate"],
                    "real_impact_median_m": s["real_impact_error_m"]["median"],
                    "predicted_impact_median_m": s["predicted_impact_error_m"]["median"],
                    "release_alt_median_m": alts[len(alts) // 2] if alts else None})
with open(os.path.join(OUT, "aim-at-height.csv"), "w", newline="") as fh:
    w = csv.DictWriter(fh, fieldnames=list(aim[0]))
    w.writeheader()
    w.writerows(aim)
lines = ["| preset | wind N,E | drop height | success | real impact median m | predicted impact median m | release height median m |",
         "|---|---|---|---|---|---|---|"]
for r in aim:
    lines.append(f"| {r['preset']} | {r['wind_ne_m_s']} | {r['drop_height']} | {r['success_rate']:.3f} | "
                 f"{r['real_impact_median_m']:.2f} | {r['predicted_impact_median_m']:.2f} | "
                 f"{r['release_alt_median_m']:.0f} |")
open(os.path.join(OUT, "aim-at-height.md"), "w").write("\n".join(lines) + "\n")
print("\n".join(lines))
