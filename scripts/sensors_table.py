#!/usr/bin/env python3
"""Runs the wind-estimate comparison of EXPERIMENTS.md section 10.3 (issue 36) and writes
docs/results/sensors/: one eval JSON and console table per row, and README.md with the table.

  python3 scripts/sensors_table.py [--skydrop target/release/skydrop] [--out docs/results/sensors]
      [--only NAME,...]

Every row is `skydrop eval --task mission` of the shipped pair on seeds from 7000000 at
eta_turn 0.74, the latency measured (0 here); `realistic` rows fly skydrop-sitl's
ArduPlane-calibrated sensors (sitl/src/sensors.rs defaults)."""
import argparse
import json
import os
import subprocess
import sys

# name, preset, wind N,E, gust std, sensors, impact model, missions, extra flags
ROWS = [
    ("paper-estimated-realistic", "paper", "0,10", 0, "realistic", "estimated", 300, []),
    ("paper-live-mean-realistic", "paper", "0,10", 0, "realistic", "live-mean", 300, []),
    ("paper-live-realistic", "paper", "0,10", 0, "realistic", "live", 300, []),
    ("paper-w10-estimated-truth", "paper", "0,10", 0, "truth", "estimated", 500, []),
    ("paper-w10-live-mean-truth", "paper", "0,10", 0, "truth", "live-mean", 500, []),
    ("paper-w10-g2-estimated-truth", "paper", "0,10", 2, "truth", "estimated", 500, []),
    ("paper-w10-g2-live-mean-truth", "paper", "0,10", 2, "truth", "live-mean", 500, []),
    ("small-estimated-realistic", "small", "0,5", 0, "realistic", "estimated", 300, []),
    ("small-live-mean-realistic", "small", "0,5", 0, "realistic", "live-mean", 300, []),
    ("small-live-realistic", "small", "0,5", 0, "realistic", "live", 300, []),
    ("small-calm-estimated-realistic", "small", "0,0", 0, "realistic", "estimated", 300, []),
    ("small-calm-live-mean-realistic", "small", "0,0", 0, "realistic", "live-mean", 300, []),
    ("small-w5-estimated-truth", "small", "0,5", 0, "truth", "estimated", 500, []),
    ("small-w5-live-mean-truth", "small", "0,5", 0, "truth", "live-mean", 500, []),
    ("small-w5-g1-estimated-truth", "small", "0,5", 1, "truth", "estimated", 500, []),
    ("small-w5-g1-live-mean-truth", "small", "0,5", 1, "truth", "live-mean", 500, []),
]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--skydrop", default="target/release/skydrop")
    ap.add_argument("--out", default="docs/results/sensors")
    ap.add_argument("--only", default="")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    only = set(filter(None, a.only.split(",")))
    lines = []
    for name, preset, wind, gust, sensors, model, n, extra in ROWS:
        js = os.path.join(a.out, name + ".json")
        if not only or name in only:
            cmd = [a.skydrop, "eval", "--task", "mission", "--preset", preset, "--wind", wind,
                   "--eta-turn", "0.74", "--sensors", sensors, "--episodes", str(n),
                   "--seed-base", "7000000", "--impact-model", model, "--json", js] + extra
            if gust:
                cmd += ["--gust-std", str(gust)]
            p = subprocess.run(cmd, capture_output=True, text=True)
            if p.returncode not in (0, 1):
                sys.exit(f"{name}: {' '.join(cmd)} exited {p.returncode}\n{p.stderr}")
            open(os.path.join(a.out, name + ".txt"), "w").write(p.stdout)
        if not os.path.exists(js):
            continue
        d = json.load(open(js))
        ci = d["success_ci95"]
        real = d["real_impact_error_m"]
        we = d.get("wind_error_at_release_m_s") or {}
        lines.append(f"| {name} | {preset} | {sensors} | {d['sim']['wind_ne_m_s']} | {gust} | "
                     f"{model} | {d['episodes']} | {d['success_rate']:.3f} [{ci[0]:.3f}, "
                     f"{ci[1]:.3f}] | {real['median']:.2f} / {real['p90']:.2f} | "
                     f"{we.get('median', float('nan')):.2f} / {we.get('p95', float('nan')):.2f} |")
    head = (
        "# Wind estimate: the companion's own (`estimated`) against a filter of WIND "
        "(`live-mean`) and the newest WIND (`live`) (issue 36)\n\n"
        "Written by `scripts/sensors_table.py` (its docstring: the command of every row). Full "
        "missions, learned pair, seeds from 7000000, eta_turn 0.74, latency 0 (measured: 0). "
        "`realistic`: skydrop-sitl's ArduPlane-calibrated sensors (defaults of "
        "sitl/src/sensors.rs): WIND an estimate starting at (0, 0) and converging with a 60 s "
        "time constant (faster in turns) to the true wind plus 0.033 x the air velocity (0.8 m/s "
        "along the heading), 0.2 m/s noise; VFR_HUD airspeed 0.936 x true with 0.3 m/s noise. "
        "`truth`: exact telemetry. Each row: `skydrop eval --task mission --preset P --wind W "
        "[--gust-std G] --eta-turn 0.74 --sensors S --episodes N --seed-base 7000000 "
        "--impact-model M --json docs/results/sensors/NAME.json` (NAME.txt: the console "
        "table).\n\n"
        "| file | preset | sensors | wind N,E m/s | gust m/s | impact model | missions | success "
        "[95 % CI] | real impact median / p90 m | wind error at release median / p95 m/s |\n"
        "|---|---|---|---|---|---|---|---|---|---|\n")
    open(os.path.join(a.out, "README.md"), "w").write(head + "\n".join(lines) + "\n")
    print(head + "\n".join(lines))


if __name__ == "__main__":
    main()
