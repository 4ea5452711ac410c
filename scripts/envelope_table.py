#!/usr/bin/env python3
"""Regenerates README.md's summary of the envelopes at the defaults (between the markers
<!-- envelope-summary --> and <!-- /envelope-summary -->) from `skydrop envelope` outputs:
each folder's envelope.csv (success, median real impact error, the paired flight times) and
envelope.md (its "learned meets the bar in N of M cells" line). Standard library only; run
from the repository root:

  python3 scripts/envelope_table.py docs/envelope/small-default docs/envelope/paper-default"""
import csv
import os
import re
import sys

BEGIN, END = "<!-- envelope-summary -->", "<!-- /envelope-summary -->"


def rng(xs, f="{:.3f}"):
    return f"{f.format(min(xs))}-{f.format(max(xs))}" if xs else "-"


def row(folder):
    rows = list(csv.DictReader(open(os.path.join(folder, "envelope.csv"))))
    md = open(os.path.join(folder, "envelope.md")).read()
    m = re.search(r"learned meets the bar in (\d+) of (\d+) cells", md)
    bar = f"{m.group(1)} of {m.group(2)}" if m else "-"
    preset = re.search(r"preset (\w+)", md).group(1)
    episodes = rows[0]["episodes"]

    def pick(policy, gusty):
        return [r for r in rows if r["policy"] == policy
                and (float(r["gust_std_m_s"]) > 0) == gusty]

    def success(rs):
        return [float(r["success_rate"]) for r in rs]

    def err(rs):
        return [float(r["real_impact_median_m"]) for r in rs if r["real_impact_median_m"]]

    out = []
    for gusty in (False, True):
        lr, er = pick("learned", gusty), pick("expert", gusty)
        if not lr:
            continue
        ls, es = success(lr), success(er)
        faster = [float(r["expert_flight_time_paired_median_s"]) - float(r["flight_time_paired_median_s"])
                  for r in lr if r["flight_time_paired_median_s"] and r["expert_flight_time_paired_median_s"]]
        gust = max(float(r["gust_std_m_s"]) for r in lr)
        out.append(
            f"| {preset} | {'gust ' + format(gust, 'g') + ' m/s' if gusty else 'no gust'} | {len(lr)} | "
            f"{sum(ls) / len(ls):.3f} ({rng(ls)}) | {sum(es) / len(es):.3f} ({rng(es)}) | "
            f"{rng(err(lr), '{:.2f}')} / {rng(err(er), '{:.2f}')} m | "
            f"{rng(faster, '{:.1f}')} s | {bar if not gusty else ''} |")
    return out, episodes


def main():
    folders = sys.argv[1:]
    if not folders:
        sys.exit(__doc__)
    lines = ["| preset | cells | how many | learned success, mean (range) | expert success, mean (range) "
             "| median real impact error, learned / expert | learned faster on the missions both "
             "delivered | learned meets the bar, all the preset's cells |",
             "|---|---|---|---|---|---|---|---|"]
    eps = set()
    for f in folders:
        rs, e = row(f)
        lines += rs
        eps.add(e)
    table = "\n".join(lines)
    src = ", ".join(f"[{os.path.basename(f)}]({f}/envelope.md)" for f in folders)
    block = (f"{BEGIN}\n{table}\n\n({'/'.join(sorted(eps))} missions per cell and policy; from "
             f"{src} by `python3 scripts/envelope_table.py {' '.join(folders)}`.)\n{END}")
    readme = open("README.md").read()
    if BEGIN not in readme or END not in readme:
        sys.exit(f"README.md lacks the markers {BEGIN} ... {END}")
    a, b = readme.index(BEGIN), readme.index(END) + len(END)
    open("README.md", "w").write(readme[:a] + block + readme[b:])


if __name__ == "__main__":
    main()
