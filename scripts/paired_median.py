#!/usr/bin/env python3
"""Compares two policies' flight times scenario by scenario, from the episodes.csv of two
`skydrop eval ... --out DIR` runs on the same seeds (A first, e.g. the expert; B second), and
says how much the median of the flight times moves between sets of scenarios (a bootstrap over
the scenarios: resamples of --sample of them, paired). Standard library only.

  python3 scripts/paired_median.py EXPERT_DIR/episodes.csv LEARNED_DIR/episodes.csv \
      [--sample 1000] [--resamples 4000] [--seed 1]

Flight times are those of every episode (as `skydrop eval` reports them); the paired
differences use the scenarios both finish with success."""
import argparse
import csv
import random
import statistics as st
import sys


def load(path):
    with open(path) as f:
        return {r["seed"]: r for r in csv.DictReader(f)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("a", help="episodes.csv of policy A (e.g. the expert)")
    ap.add_argument("b", help="episodes.csv of policy B (e.g. the learned model)")
    ap.add_argument("--sample", type=int, default=1000)
    ap.add_argument("--resamples", type=int, default=4000)
    ap.add_argument("--seed", type=int, default=1)
    o = ap.parse_args()
    a, b = load(o.a), load(o.b)
    if set(a) != set(b):
        sys.exit("the two files do not hold the same seeds")
    seeds = sorted(a)
    ta = {s: float(a[s]["flight_time_s"]) for s in seeds}
    tb = {s: float(b[s]["flight_time_s"]) for s in seeds}
    ok = [s for s in seeds if a[s]["success"] == "true" and b[s]["success"] == "true"]
    fa = sum(a[s]["success"] != "true" for s in seeds)
    fb = sum(b[s]["success"] != "true" for s in seeds)
    print(f"{len(seeds)} scenarios: failures A {fa}, B {fb}; median flight A "
          f"{st.median(ta.values())} s, B {st.median(tb.values())} s")
    d = sorted(tb[s] - ta[s] for s in ok)
    n = len(d)
    print(f"paired B - A over the {n} both finish: median {st.median(d)} s; B faster in "
          f"{sum(x < 0 for x in d) / n:.3f}, slower by > 5 s in {sum(x > 5 for x in d) / n:.3f}, "
          f"faster by > 5 s in {sum(x < -5 for x in d) / n:.3f}")
    print("  quantiles " + ", ".join(f"{q}: {d[min(n - 1, int(q * n))]}"
                                     for q in (0.05, 0.25, 0.5, 0.75, 0.95, 0.99)))
    rng = random.Random(o.seed)
    diffs = []
    for _ in range(o.resamples):
        sub = [seeds[rng.randrange(len(seeds))] for _ in range(o.sample)]
        diffs.append(st.median(tb[s] for s in sub) - st.median(ta[s] for s in sub))
    diffs.sort()
    k = len(diffs)
    print(f"median(B) - median(A) over {k} resamples of {o.sample} scenarios: median "
          f"{st.median(diffs)} s, sd {st.pstdev(diffs):.2f} s, 5-95 % [{diffs[int(0.05 * k)]}, "
          f"{diffs[int(0.95 * k)]}] s; B below A in {sum(x < 0 for x in diffs) / k:.3f} of them, "
          f"tied in {sum(x == 0 for x in diffs) / k:.3f}")


if __name__ == "__main__":
    main()
