#!/usr/bin/env python3
"""For the scenarios in which a learned guidance model is slower than the expert by more than
--slower seconds (from the episodes.csv of two `skydrop eval ... --out DIR` runs on the same
seeds), says whether it went round some threat on the other side from the expert or took the
same route: re-flies the first --count of them one at a time (`skydrop eval --episodes 1
--seed-base S --out`) and compares, for every threat within --near m of either track, the
bearing of each track's closest approach from the threat's centre (more than 90 degrees apart:
the other side), and how much of the deficit is already there when the learned track first
comes within the target's radius + --final m (the rest is lost in the final approach).
Standard library only; needs target/release/skydrop.

  python3 scripts/route_sides.py EXPERT_DIR/episodes.csv LEARNED_DIR/episodes.csv \
      --model models/paper-guidance.safetensors --preset paper [--count 40] [--slower 5]"""
import argparse
import json
import math
import os
import subprocess
import sys
import tempfile

from paired_median import load

BIN = os.environ.get("SKYDROP", "target/release/skydrop")


def fly(seed, preset, policy_args, tmp, tag):
    out = os.path.join(tmp, f"{tag}_{seed}")
    cmd = [BIN, "eval", "--task", "guidance", "--preset", preset, "--episodes", "1",
           "--seed-base", seed, "--out", out] + policy_args
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stderr}")
    with open(os.path.join(out, "tracks.json")) as f:
        return json.load(f)["episodes"][0]


def reach(ep, radius):
    """Index of the first track point within `radius` of the target (the track's length if none)."""
    for i, p in enumerate(ep["track"]):
        if math.dist(p, ep["target"]) < radius:
            return i
    return len(ep["track"])


def closest(track, c):
    return min(track, key=lambda p: (p[0] - c[0]) ** 2 + (p[1] - c[1]) ** 2)


def other_side(learned, expert, t, near):
    """Whether the two tracks pass threat `t` (within `near` m of either) on opposite sides: the
    bearings of their closest approaches from its centre more than 90 degrees apart."""
    c = (t["n"], t["e"])
    pl, px = closest(learned, c), closest(expert, c)
    if min(math.dist(pl, c), math.dist(px, c)) - t["radius_m"] > near:
        return False
    bl = math.atan2(pl[1] - c[1], pl[0] - c[0])
    bx = math.atan2(px[1] - c[1], px[0] - c[0])
    return abs((bl - bx + math.pi) % (2 * math.pi) - math.pi) > math.pi / 2


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("expert")
    ap.add_argument("learned")
    ap.add_argument("--model", required=True)
    ap.add_argument("--preset", required=True)
    ap.add_argument("--count", type=int, default=40)
    ap.add_argument("--slower", type=float, default=5.0)
    ap.add_argument("--near", type=float, default=3000.0)
    ap.add_argument("--final", type=float, default=8000.0)
    o = ap.parse_args()
    a, b = load(o.expert), load(o.learned)
    both = [s for s in sorted(a, key=int)
            if s in b and a[s]["success"] == "true" and b[s]["success"] == "true"]
    ta = {s: float(a[s]["flight_time_s"]) for s in both}
    tb = {s: float(b[s]["flight_time_s"]) for s in both}
    slow = [s for s in both if tb[s] - ta[s] > o.slower][: o.count]
    other = late = 0
    with tempfile.TemporaryDirectory() as tmp:
        for s in slow:
            el = fly(s, o.preset, ["--model", o.model], tmp, "learned")
            ex = fly(s, o.preset, ["--policy", "expert"], tmp, "expert")
            differs = any(other_side(el["track"], ex["track"], t, o.near) for t in el["threats"])
            other += differs
            dt = tb[s] - ta[s]
            radius = el["r_tgt_m"] + o.final
            period = tb[s] / max(1, len(el["track"]) - 1)
            behind = (reach(el, radius) - reach(ex, radius)) * period
            late += behind < dt / 2
            print(f"{s} +{dt} s {'other side' if differs else 'same route'}, "
                  f"+{behind:.1f} s of it before the final {o.final / 1000:g} km")
    print(f"{len(slow)} scenarios slower by > {o.slower} s: {other} round a threat on the other "
          f"side, {len(slow) - other} on the expert's route; {late} lose most of the time in the "
          f"final {o.final / 1000:g} km")


if __name__ == "__main__":
    main()
