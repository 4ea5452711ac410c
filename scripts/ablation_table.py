#!/usr/bin/env python3
"""Markdown tables of the reward ablation (sweeps/ablation.toml): one row per run, then the
mean over seeds per configuration. Reads RUN/metrics.csv, RUN/actor.json and RUN/eval.json.
Standard library only.  python3 scripts/ablation_table.py [runs/ablation]"""
import csv
import json
import os
import re
import statistics
import sys

root = sys.argv[1] if len(sys.argv) > 1 else "runs/ablation"
NAME = re.compile(r"^(paper|small)-(guidance|aiming)-(sparse|base|advice)-(fast|paper)-s(\d+)$")


def first_reach(rows, level):
    """(episode, wall_s) of the first row whose success(100) >= level once the last 100
    episodes are all learner episodes (after the warm-up: the first row with a critic loss
    starts the count), else None. The warm-up's (expert or random) episodes never count."""
    start = next((int(r["episode"]) for r in rows if r["losses/qf1_loss"]), None)
    if start is None:
        return None
    for r in rows:
        if int(r["episode"]) >= start + 100 and float(r["charts/success_rate_100"]) >= level:
            return int(r["episode"]), float(r["wall_s"])
    return None


runs = []
for name in sorted(os.listdir(root)):
    m = NAME.match(name)
    d = os.path.join(root, name)
    if not m or not os.path.isfile(os.path.join(d, "eval.json")):
        continue
    with open(os.path.join(d, "metrics.csv")) as f:
        rows = list(csv.DictReader(f))
    with open(os.path.join(d, "eval.json")) as f:
        ev = json.load(f)
    with open(os.path.join(d, "actor.json")) as f:
        card = json.load(f)
    tr = card["training"]
    runs.append(dict(
        preset=m[1], task=m[2], reward=m[3], hp=m[4], seed=int(m[5]), name=name,
        episodes=int(rows[-1]["episode"]), steps=int(rows[-1]["global_step"]),
        wall=float(rows[-1]["wall_s"]), capped=bool(tr.get("hit_wall_cap", False)),
        cap=tr.get("max_wall_s"), sr100=float(rows[-1]["charts/success_rate_100"]),
        r90=first_reach(rows, 0.9), r95=first_reach(rows, 0.95),
        mc=ev["success_rate"], ci=ev["success_ci95"], fail=ev["failures"],
    ))


def fmt_reach(r):
    return "-" if r is None else f"{r[0]} / {r[1]:.0f} s"


order = {"sparse": 0, "base": 1, "advice": 2}
runs.sort(key=lambda r: (r["preset"] != "small", r["task"], r["hp"], order[r["reward"]], r["seed"]))
print("| run | episodes | env steps | wall s | cap hit | to 90 % (ep / wall) | to 95 % | final success(100) | Monte Carlo success [95 % CI] | failures |")
print("|---|---|---|---|---|---|---|---|---|---|")
for r in runs:
    fails = ", ".join(f"{k} {v}" for k, v in sorted(r["fail"].items())) or "-"
    print(f"| {r['name']} | {r['episodes']} | {r['steps']:,} | {r['wall']:.0f} | "
          f"{'yes' if r['capped'] else 'no'} | {fmt_reach(r['r90'])} | {fmt_reach(r['r95'])} | "
          f"{r['sr100']:.2f} | {r['mc']:.3f} [{r['ci'][0]:.3f}, {r['ci'][1]:.3f}] | {fails} |")

print()
print("| preset | task | hp | reward | seeds | mean Monte Carlo success (min-max) | runs reaching 90 % | mean episodes to 90 % (those runs) | mean wall s to 90 % | runs reaching 95 % | cap hit |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
groups = {}
for r in runs:
    groups.setdefault((r["preset"], r["task"], r["hp"], r["reward"]), []).append(r)
for (preset, task, hp, reward), g in groups.items():
    mcs = [r["mc"] for r in g]
    reached = [r["r90"] for r in g if r["r90"]]
    ep90 = f"{statistics.mean(x[0] for x in reached):.0f}" if reached else "-"
    w90 = f"{statistics.mean(x[1] for x in reached):.0f}" if reached else "-"
    print(f"| {preset} | {task} | {hp} | {reward} | {len(g)} | {statistics.mean(mcs):.3f} "
          f"({min(mcs):.3f}-{max(mcs):.3f}) | {len(reached)}/{len(g)} | {ep90} | {w90} | "
          f"{sum(1 for r in g if r['r95'])}/{len(g)} | {sum(r['capped'] for r in g)}/{len(g)} |")
