#!/usr/bin/env python3
"""Success by release state, from the episodes.csv of `skydrop eval --task mission ... --out DIR`
runs (one per policy, e.g. the learned pair and the expert on the same seeds and cell): bins
the released missions by the load factor at release, by the course against the cell's mean
wind, and by the gust at release along the course (the reported wind minus --wind), and prints
a markdown table of success rate and count per bin, a column per file. Standard library only.

  python3 scripts/release_state.py --wind 0,-15 LEARNED_DIR/episodes.csv EXPERT_DIR/episodes.csv

--wind is the cell's mean wind (blowing north, east, m/s: `eval --wind`'s value). Rows
without a release (breaches, timeouts) are counted apart."""
import argparse
import csv
import math
import statistics as st
import sys


def bins_nz(x):
    a = abs(x)
    return "|N_z| < 0.2" if a < 0.2 else "|N_z| 0.2-0.6" if a < 0.6 else "|N_z| >= 0.6"


def bins_course(c):
    return "with the wind" if c > 0.5 else "into the wind" if c < -0.5 else "across the wind"


def bins_gust(g):
    return "gust along < -1" if g < -1 else "gust along -1..1" if g <= 1 else "gust along > 1"


ORDER = [
    "|N_z| < 0.2", "|N_z| 0.2-0.6", "|N_z| >= 0.6",
    "into the wind", "across the wind", "with the wind",
    "gust along < -1", "gust along -1..1", "gust along > 1",
]


def load(path, wind):
    rows = list(csv.DictReader(open(path)))
    if rows and "release_nz" not in rows[0]:
        sys.exit(f"{path}: no release columns (written before they existed): re-run the eval")
    out, unreleased = [], 0
    wn, we = wind
    ws = math.hypot(wn, we)
    for r in rows:
        if not r["release_nz"]:
            unreleased += 1
            continue
        vn, ve = float(r["release_vn_m_s"]), float(r["release_ve_m_s"])
        v = math.hypot(vn, ve) or 1.0
        gn = float(r["release_wind_n_m_s"]) - wn
        ge = float(r["release_wind_e_m_s"]) - we
        course = (vn * wn + ve * we) / (v * ws) if ws > 0 else 0.0
        out.append({
            "ok": r["success"] == "true",
            "nz": float(r["release_nz"]),
            "course": course,
            "gust_along": (gn * vn + ge * ve) / v,
            "gust": math.hypot(gn, ge),
            "fall": float(r["fall_time_s"]) if r["fall_time_s"] else None,
            "real": float(r["real_impact_error_m"]) if r["real_impact_error_m"] else None,
            # the reported impact minus the target, along and across the course at release
            "miss": (float(r["real_impact_n_m"]), float(r["real_impact_e_m"]))
            if r.get("real_impact_n_m") else None,
            "v": (vn / v, ve / v),
            "g": (gn, ge),
        })
    return rows, out, unreleased


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("files", nargs="+", help="episodes.csv files, one per policy")
    ap.add_argument("--wind", required=True, help="the cell's mean wind N,E (m/s)")
    o = ap.parse_args()
    try:
        wind = tuple(float(x) for x in o.wind.split(","))
        assert len(wind) == 2
    except (ValueError, AssertionError):
        sys.exit(f"--wind takes N,E in m/s, got {o.wind!r}")
    data = [load(f, wind) for f in o.files]
    print("| | " + " | ".join(o.files) + " |")
    print("|---|" + "---|" * len(o.files))

    def cell(sel):
        n = len(sel)
        return f"{sum(r['ok'] for r in sel) / n:.3f} ({n})" if n else "- (0)"

    print("| missions | " + " | ".join(str(len(rows)) for rows, _, _ in data) + " |")
    print("| success, all | " + " | ".join(
        f"{sum(r['success'] == 'true' for r in rows) / max(len(rows), 1):.3f}"
        for rows, _, _ in data) + " |")
    print("| not released | " + " | ".join(str(u) for _, _, u in data) + " |")
    print("| success, released | " + " | ".join(cell(rel) for _, rel, _ in data) + " |")
    for name in ORDER:
        def pick(r):
            return name in (bins_nz(r["nz"]), bins_course(r["course"]), bins_gust(r["gust_along"]))
        print(f"| {name} | " + " | ".join(cell([r for r in rel if pick(r)])
                                          for _, rel, _ in data) + " |")

    def med(key, rel):
        xs = [abs(r[key]) if key == "nz" else r[key] for r in rel if r[key] is not None]
        return f"{st.median(xs):.2f}" if xs else "-"

    # The miss as the gust times a gain (least squares over both axes) plus a residual: the
    # part of the miss the gust does not explain, along the course (+ = long) and across it.
    fits = []
    for _, rel, _ in data:
        m = [r for r in rel if r["miss"] is not None]
        gg = sum(r["g"][0] ** 2 + r["g"][1] ** 2 for r in m)
        k = sum(r["g"][0] * r["miss"][0] + r["g"][1] * r["miss"][1] for r in m) / gg if gg else 0.0
        res = [(r["miss"][0] - k * r["g"][0], r["miss"][1] - k * r["g"][1], r["v"]) for r in m]
        along = [a * v[0] + b * v[1] for a, b, v in res]
        across = [-a * v[1] + b * v[0] for a, b, v in res]
        fits.append((k, along, across))

    def mstat(xs, f):
        return f(xs) if len(xs) > 1 else float("nan")

    print("| gust gain (miss per m/s of gust), s | " + " | ".join(f"{k:.1f}" for k, _, _ in fits) + " |")
    print("| residual along course, mean / sd, m | " + " | ".join(
        f"{mstat(a, st.mean):.1f} / {mstat(a, st.pstdev):.1f}" for _, a, _ in fits) + " |")
    print("| residual across course, mean / sd, m | " + " | ".join(
        f"{mstat(c, st.mean):.1f} / {mstat(c, st.pstdev):.1f}" for _, _, c in fits) + " |")
    for key, label in [("nz", "median |N_z|"), ("gust", "median gust at release, m/s"),
                       ("fall", "median fall time, s"), ("real", "median real error, m")]:
        print(f"| {label} | " + " | ".join(med(key, rel) for _, rel, _ in data) + " |")


if __name__ == "__main__":
    main()
