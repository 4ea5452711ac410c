#!/usr/bin/env python3
"""Chooses a run's model on validation scenarios (seeds 8,000,000.., never the 7,000,000..
evaluation seeds): evaluates the last N actors kept by `keep_actors = true` (RUN/actors/)
at each eta_turn given and prints them best first (mean success over the etas, then median
flight time). Standard library only; needs target/release/skydrop.

  python3 scripts/select_actor.py RUN_DIR --task guidance --preset small [--last 8]
      [--eta 1.0 --eta 0.74] [--episodes 500] [--seed-base 8000000] [--extra "--wind 0,5"]"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

BIN = os.environ.get("SKYDROP", "target/release/skydrop")
ap = argparse.ArgumentParser()
ap.add_argument("run")
ap.add_argument("--task", required=True)
ap.add_argument("--preset", required=True)
ap.add_argument("--last", type=int, default=8)
ap.add_argument("--eta", type=float, action="append")
ap.add_argument("--episodes", type=int, default=500)
ap.add_argument("--seed-base", type=int, default=8_000_000)
ap.add_argument("--extra", default="")
a = ap.parse_args()
etas = a.eta or [1.0]
d = os.path.join(a.run, "actors")
actors = sorted(f for f in os.listdir(d) if f.endswith(".safetensors"))[-a.last:]
final = os.path.join(a.run, "actor.safetensors")
paths = [os.path.join(d, f) for f in actors] + ([final] if os.path.exists(final) else [])
rows = []
for p in paths:
    res = []
    for eta in etas:
        with tempfile.TemporaryDirectory() as t:
            out = os.path.join(t, "e.json")
            cmd = [BIN, "eval", "--task", a.task, "--preset", a.preset, "--model", p,
                   "--episodes", str(a.episodes), "--seed-base", str(a.seed_base),
                   "--eta-turn", str(eta), "--json", out] + a.extra.split()
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode != 0:
                sys.exit(f"{' '.join(cmd)}: {r.stderr}")
            with open(out) as f:
                ev = json.load(f)
        res.append((ev["success_rate"], ev["flight_time_s"]["median"], ev["failures"]))
    mean = sum(x[0] for x in res) / len(res)
    rows.append((mean, -sum(x[1] for x in res) / len(res), p, res))
rows.sort(reverse=True)
for mean, negft, p, res in rows:
    per = "  ".join(f"eta {e}: {s:.3f} ft {ft} {fl}" for e, (s, ft, fl) in zip(etas, res))
    print(f"{mean:.4f}  {p}  {per}")
