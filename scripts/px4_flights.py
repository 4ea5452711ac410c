#!/usr/bin/env python3
"""Flies skydrop missions against a real PX4 SITL (SIH airplane) and judges each drop
(issue 38; EXPERIMENTS.md section 11). PX4 is built outside the repo by
../shared/px4/build.sh; this script starts it (scripts/px4_rig.py), flies it up to a loiter at
the mission's height and runs `skydrop fly` on PX4's onboard link.

For every mission file x policy: starts PX4 instance I (PX4_SIM_SPEED_FACTOR --speed, home at
0 m AMSL), sets FW_AIRSPD_TRIM --airspeed (and FW_AIRSPD_MAX, SIH_T_MAX --thrust: SIH's
airplane, 11-13 m/s at its defaults, flies the small preset's 18-28 m/s only with more
thrust), takes off to the mission's alt_m and waits for AUTO.LOITER, then runs
`skydrop fly --connect udpin:0.0.0.0:14540+I --preset small --mission FILE` while this
script, the judge, listens on the GCS link (udp 14550+I) and records it (gcs.tlog): every
fix (fence breaches are judged from its own track against the mission's zones), the modes,
PX4's texts. The release is judged as on ArduPlane (scripts/arduplane_flights.py
release_from_tlog): the vehicle's state when the accepted release command reached it, from
the companion's tlog on the vehicle's clock (PX4 answers MAV_CMD_DO_GRIPPER IN_PROGRESS as
the payload deliverer opens, ACCEPTED a second later: the first counts), fallen with the SITL's
ballistic model (skydrop.payload_fall) in still air (SIH has no wind).
A flight succeeds when the release was accepted, the judge saw no breach, and the judged
impact is within R_fine (10 m).

  .venv/bin/python scripts/px4_flights.py --out runs/px4 [--missions 'missions/px*.toml']
      [--policies model,expert] [--speed 4] [--instance 0] [--airspeed 20] [--thrust 15]
      [--skydrop PATH] [--fly-args '...'] [--rejudge]

Writes OUT/<mission>-<policy>/ (result.json, flight.tlog, gcs.tlog, fly.log, px4.log),
OUT/flights.csv and OUT/flights.md. Needs pymavlink and the skydrop package in the Python
that runs it (scripts/test.sh's .venv) and PX4 (PX4_HOME, default ~/px4)."""
import argparse
import csv
import glob
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib

os.environ.setdefault("MAVLINK20", "1")
HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import px4_rig  # noqa: E402
from arduplane_flights import release_from_tlog  # noqa: E402

HOME_ALT_AMSL = 0.0  # px4_rig starts PX4 with PX4_HOME_ALT=0
R_FINE = 10.0
FIELDS = ["mission", "policy", "outcome", "released", "breach", "success",
          "judged_impact_error_m", "predicted_impact_error_m", "flight_time_s",
          "judge_min_threat_edge_m", "min_threat_edge_m", "release_alt_m",
          "release_groundspeed_m_s", "fall_time_s", "release_after_fix_ms", "modes",
          "latency_measured_ms", "speed"]


def judge_track(gcs_tlog, threats):
    """From the judge's own recording: the closest approach to any zone's edge (m; < 0 is a
    breach) while armed, and the modes PX4 reported, in order."""
    from pymavlink import mavutil
    m = mavutil.mavlink_connection(gcs_tlog)
    home, edge, modes = None, math.inf, []
    while True:
        msg = m.recv_match(type=["GLOBAL_POSITION_INT", "HOME_POSITION", "HEARTBEAT"])
        if msg is None:
            break
        ty = msg.get_type()
        if ty == "HOME_POSITION" and home is None:
            home = (msg.latitude / 1e7, msg.longitude / 1e7)
        elif ty == "HEARTBEAT" and msg.autopilot == 12:
            name = px4_rig.px4_mode(msg)
            if not modes or modes[-1] != name:
                modes.append(name)
        elif ty == "GLOBAL_POSITION_INT" and home is not None:
            lat0 = math.radians(home[0])
            w = math.sqrt(1.0 - 6.69437999014e-3 * math.sin(lat0) ** 2)
            rm, rn = 6378137.0 * (1.0 - 6.69437999014e-3) / w ** 3, 6378137.0 / w
            n = math.radians(msg.lat / 1e7 - home[0]) * rm
            e = math.radians(msg.lon / 1e7 - home[1]) * rn * math.cos(lat0)
            for t in threats:
                edge = min(edge, math.hypot(n - t["n"], e - t["e"]) - t["radius_m"])
    return edge, modes


def fly_one(a, mission, policy, d):
    spec = tomllib.load(open(mission, "rb"))
    os.makedirs(d, exist_ok=True)
    run_dir = tempfile.mkdtemp(prefix="px4run_")
    os.environ["PX4_SIM_SPEED_FACTOR"] = str(a.speed)
    proc = px4_rig.start_px4(a.px4_home, a.instance, run_dir)
    fly = None
    try:
        p = px4_rig.Px4(f"udpin:0.0.0.0:{14550 + a.instance}")
        p.record(os.path.join(d, "gcs.tlog"))
        if not p.pump(90, lambda: p.hb is not None and p.gpi is not None):
            raise RuntimeError("no PX4 HEARTBEAT / GLOBAL_POSITION_INT")
        p.pump(5 / a.speed)
        for name, value in [("FW_AIRSPD_MAX", a.airspeed + 6), ("FW_AIRSPD_TRIM", a.airspeed),
                            ("SIH_T_MAX", a.thrust)]:
            p.set_param(name, value)
        p.pump(15 / a.speed)
        px4_rig.take_off(p, spec["alt_m"])
        p.pump(10 / a.speed)  # settle into the loiter
        cmd = [a.skydrop, "fly", "--connect", f"udpin:0.0.0.0:{14540 + a.instance}",
               "--preset", "small", "--mission", mission, "--out", d]
        if policy != "model":
            cmd += ["--policy", policy]
        cmd += a.fly_args.split()
        log = open(os.path.join(d, "fly.log"), "w")
        fly = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        t0 = time.time()
        while fly.poll() is None:
            p.pump(0.5)
            if time.time() - t0 > 60 + 900 / a.speed:
                fly.terminate()
        p.pump(2)
        p.tlog.close()
        rc = fly.returncode
    finally:
        if fly is not None and fly.poll() is None:
            fly.kill()
        try:
            os.killpg(proc.pid, 15)
            proc.wait(10)
        except Exception:
            try:
                os.killpg(proc.pid, 9)
            except Exception:
                pass
        if os.path.exists(os.path.join(run_dir, "px4.log")):
            shutil.copy(os.path.join(run_dir, "px4.log"), os.path.join(d, "px4.log"))
        shutil.rmtree(run_dir, ignore_errors=True)
    return judged_row(a, d, spec, mission, policy, rc)


def judged_row(a, d, spec, mission, policy, rc):
    import skydrop
    path = os.path.join(d, "result.json")
    if not os.path.exists(path):
        raise RuntimeError(f"fly exited {rc} without result.json (see {d}/fly.log)")
    res = json.load(open(path))
    target = (spec["target"]["n"], spec["target"]["e"])
    edge, modes = judge_track(os.path.join(d, "gcs.tlog"), spec.get("threats", []))
    got = release_from_tlog(os.path.join(d, "flight.tlog"), 0.0, accept=(0, 5))
    err = fall_t = after_ms = None
    if got is not None:
        (n, e, h, vn, ve, vd), after_ms = got
        imp = skydrop.payload_fall("small", (n, e, -h), (vn, ve, vd), (0.0, 0.0), HOME_ALT_AMSL)
        err, fall_t = math.hypot(imp[0] - target[0], imp[1] - target[1]), imp[2]
    released = got is not None
    breach = edge < 0.0
    rel = res.get("release") or {}
    lat = (res.get("link_latency_ms") or {}).get("measured_median")
    return {
        "mission": os.path.basename(mission).removesuffix(".toml"), "policy": policy,
        "outcome": res.get("outcome"), "released": released, "breach": breach,
        "success": bool(released and not breach and err is not None and err <= R_FINE),
        "judged_impact_error_m": err, "predicted_impact_error_m": res.get("predicted_impact_error_m"),
        "flight_time_s": res.get("flight_time_s"), "judge_min_threat_edge_m": edge,
        "min_threat_edge_m": res.get("min_threat_edge_m"), "release_alt_m": rel.get("alt_m"),
        "release_groundspeed_m_s": rel.get("groundspeed_m_s"), "fall_time_s": fall_t,
        "release_after_fix_ms": after_ms, "modes": ">".join(modes), "latency_measured_ms": lat,
        "speed": a.speed,
    }


def fmt(v, nd=2):
    return "" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))


def table(rows):
    out = ["| policy | flights | delivered | breaches | success | median judged error (m) | max (m) |",
           "|---|---|---|---|---|---|---|"]
    for pol in sorted({r["policy"] for r in rows}):
        rs = [r for r in rows if r["policy"] == pol]
        errs = sorted(float(r["judged_impact_error_m"]) for r in rs
                      if r["judged_impact_error_m"] not in (None, ""))
        med = errs[len(errs) // 2] if len(errs) % 2 else (
            (errs[len(errs) // 2 - 1] + errs[len(errs) // 2]) / 2 if errs else None)
        truth = lambda r, k: str(r[k]) in ("True", "true", "1")  # noqa: E731
        out.append(f"| {pol} | {len(rs)} | {sum(truth(r, 'released') for r in rs)} | "
                   f"{sum(truth(r, 'breach') for r in rs)} | {sum(truth(r, 'success') for r in rs)} | "
                   f"{fmt(med)} | {fmt(errs[-1] if errs else None)} |")
    return "\n".join(out) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--missions", default="missions/px*.toml")
    ap.add_argument("--policies", default="model,expert")
    ap.add_argument("--speed", type=float, default=4.0, help="PX4_SIM_SPEED_FACTOR")
    ap.add_argument("--instance", type=int, default=0)
    ap.add_argument("--airspeed", type=float, default=20.0)
    ap.add_argument("--thrust", type=float, default=15.0, help="SIH_T_MAX, N")
    ap.add_argument("--px4-home", default=os.environ.get("PX4_HOME", os.path.expanduser("~/px4")))
    ap.add_argument("--skydrop", default="target/release/skydrop")
    ap.add_argument("--fly-args", default="")
    ap.add_argument("--rejudge", action="store_true")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    csv_path = os.path.join(a.out, "flights.csv")
    rows = []
    if os.path.exists(csv_path) and not a.rejudge:
        rows = list(csv.DictReader(open(csv_path)))
    done = {(r["mission"], r["policy"]) for r in rows}
    missions = sorted(glob.glob(a.missions))
    if a.rejudge:
        for mission in missions:
            for policy in a.policies.split(","):
                d = os.path.join(a.out, f"{os.path.basename(mission).removesuffix('.toml')}-{policy}")
                if os.path.exists(os.path.join(d, "result.json")):
                    spec = tomllib.load(open(mission, "rb"))
                    rows.append(judged_row(a, d, spec, mission, policy, 0))
    else:
        for mission in missions:
            for policy in a.policies.split(","):
                name = os.path.basename(mission).removesuffix(".toml")
                if (name, policy) in done:
                    continue
                d = os.path.join(a.out, f"{name}-{policy}")
                t0 = time.time()
                try:
                    row = fly_one(a, mission, policy, d)
                except Exception as e:  # one broken flight does not end the batch
                    print(f"{name} {policy}: FAILED {e}", flush=True)
                    continue
                rows.append(row)
                print(f"{name} {policy}: {row['outcome']} judged {fmt(row['judged_impact_error_m'])} m "
                      f"edge {fmt(row['judge_min_threat_edge_m'], 0)} m ({time.time() - t0:.0f} s)",
                      flush=True)
                with open(csv_path, "w", newline="") as f:
                    w = csv.DictWriter(f, fieldnames=FIELDS)
                    w.writeheader()
                    w.writerows(rows)
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)
    open(os.path.join(a.out, "flights.md"), "w").write(table(rows))
    print(table(rows))


if __name__ == "__main__":
    main()
