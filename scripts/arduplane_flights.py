#!/usr/bin/env python3
"""Flies skydrop missions against a real ArduPlane SITL and judges each drop (issue 15,
section 3; EXPERIMENTS.md section 9). ArduPlane is built outside the repo by
../shared/arduplane/build.sh; this script only drives its rig.sh and `skydrop fly`.

For every mission file x wind x policy: starts ArduPlane SITL instance I with rig.sh (armed,
GUIDED loiter at the mission's alt_m), sets SIM_WIND_SPD / SIM_WIND_DIR (SIM_WIND_T 1: the
same wind at every height, SIM_WIND_TURB 0) over SERIAL1, runs
`skydrop fly --connect tcp:127.0.0.1:5760+10I --preset small --mission FILE`, stops the SITL,
and judges the release: ArduPlane does not drop a payload, so the impact is computed from the
vehicle's own state when the release command reached it, with the SITL's own ballistic model
(skydrop.payload_fall) in the wind that was set. That state comes from the flight's tlog (see
release_from_tlog): the vehicle time the command arrived, from the wall time it was sent (plus
the relay's delay) on the vehicle's clock as its own GLOBAL_POSITION_INT time stamps give it
(their least-delayed arrivals), and the vehicle's fix of that time, moved on by its velocity
to the instant. (The newest fix when the ACK came, which result.json records, can be a fix
period stale on a bursty link: judged from it, `judged_from_fix_m`, the drops look 1-3 m
short.)
A flight succeeds when the vehicle ACCEPTED the release, no fence was breached, and that
judged impact is within R_fine (10 m) of the target.

  .venv/bin/python scripts/arduplane_flights.py --out runs/arduplane \
      [--missions 'missions/ap*.toml'] [--winds 0,5] [--wind-from 270] \
      [--policies model,expert] [--speedup 4] [--instance 0] [--rig PATH] [--skydrop PATH]
      [--delay-ms 150] [--turb 2]
      [--fly-args '--impact-model live'] [--sitl skydrop --sitl-args '--eta-turn 0.755']
      [--settle-s 30] [--rejudge]

Writes OUT/<mission>-w<speed>-<policy>/ (fly's result.json, flight.tlog, trajectory.png, and
fly.log / rig.log), OUT/flights.csv (one row per flight) and OUT/flights.md (the table).
A flight already judged (its row in flights.csv) is not flown again; --rejudge judges every
flight directory under OUT again from its files and flies nothing. Needs pymavlink and the
skydrop package in the Python that runs it (scripts/test.sh's .venv has both) and an
ArduPlane SITL (ARDUPLANE_HOME, default ~/arduplane)."""
import argparse
import csv
import glob
import json
import math
import os
import signal
import subprocess
import sys
import time
import tomllib

os.environ.setdefault("MAVLINK20", "1")

HOME_ALT_AMSL = 584.0  # rig.sh's home (CMAC), as ARDUPLANE_HOME_LOC's default
R_FINE = 10.0
FIELDS = ["mission", "wind_m_s", "wind_from_deg", "policy", "outcome", "released", "breach",
          "success", "judged_impact_error_m", "predicted_impact_error_m", "flight_time_s",
          "min_threat_edge_m", "release_alt_m", "release_groundspeed_m_s", "release_vd_m_s",
          "fall_time_s", "reported_impact_error_m", "delay_ms", "latency_measured_ms",
          "latency_compensated_ms", "judged_from_fix_m", "release_after_fix_ms", "settle_s",
          "wind_estimate_error_m_s"]


def wind_ne(speed, from_deg):
    """SIM_WIND_DIR is where the wind blows from; skydrop's wind is where the air moves to."""
    a = math.radians(from_deg)
    return (-speed * math.cos(a), -speed * math.sin(a))


def set_wind(port, speed, from_deg, turb=0.0, timeout=20.0):
    from pymavlink import mavutil
    c = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=253,
                                   source_component=190, autoreconnect=False)
    if c.wait_heartbeat(timeout=timeout) is None:
        raise RuntimeError(f"no HEARTBEAT on tcp {port}")
    want = {"SIM_WIND_SPD": speed, "SIM_WIND_DIR": from_deg, "SIM_WIND_T": 1.0,
            "SIM_WIND_TURB": turb}
    for name, value in want.items():
        end = time.monotonic() + timeout
        while True:
            if time.monotonic() > end:
                raise RuntimeError(f"{name} was not set")
            c.param_set_send(name, value)
            m = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
            if m is not None and m.param_id == name and abs(m.param_value - value) < 1e-3:
                break
    c.close()


def judge(res, target, wind):
    """From result.json's release state (the newest fix when the vehicle ACKed)."""
    import skydrop
    r = res.get("release")
    if not r:
        return None, None
    imp = skydrop.payload_fall("small", (r["n_m"], r["e_m"], -r["alt_m"]),
                               (r["vn_m_s"], r["ve_m_s"], r["vd_m_s"]), wind, HOME_ALT_AMSL)
    return math.hypot(imp[0] - target[0], imp[1] - target[1]), imp[2]


EARTH_R = 6378137.0
WGS84_E2 = 6.69437999014e-3


def release_from_tlog(tlog, up_delay_s, accept=(0,)):
    """The vehicle's state when the accepted release command reached it, from the flight's
    tlog: (n, e, h, vn, ve, vd) with n, e from the vehicle's home (HOME_POSITION), and how
    long after its newest fix (ms). `up_delay_s`: wall time from the send to the vehicle
    beyond the fixes' own least delivery delay; `accept`: the COMMAND_ACK results that mean
    the payload left (ArduPlane ACCEPTED; PX4's payload deliverer IN_PROGRESS first). None
    when the tlog holds no accepted release."""
    from pymavlink import mavutil
    m = mavutil.mavlink_connection(tlog)
    fixes, sends, ack, home = [], [], None, None
    while True:
        msg = m.recv_match(type=["GLOBAL_POSITION_INT", "COMMAND_LONG", "COMMAND_ACK",
                                 "HOME_POSITION"])
        if msg is None:
            break
        ty, w, src = msg.get_type(), msg._timestamp, msg.get_srcSystem()
        if ty == "GLOBAL_POSITION_INT" and src == 1:
            fixes.append((w, msg.time_boot_ms / 1000.0, msg.lat / 1e7, msg.lon / 1e7,
                          msg.relative_alt / 1000.0, msg.vx / 100.0, msg.vy / 100.0,
                          msg.vz / 100.0))
        elif ty == "HOME_POSITION" and src == 1 and home is None:
            home = (msg.latitude / 1e7, msg.longitude / 1e7)
        elif ty == "COMMAND_LONG" and msg.command == 211 and src != 1:
            sends.append(w)
        elif (ty == "COMMAND_ACK" and msg.command == 211 and src == 1 and msg.result in accept
              and ack is None):
            ack = w
    sends = [s for s in sends if ack is not None and s <= ack]
    if not sends or len(fixes) < 2 or home is None:
        return None
    sent = sends[-1]
    near = [f for f in fixes if abs(f[0] - sent) < 10.0] or fixes
    rate = (near[-1][1] - near[0][1]) / max(near[-1][0] - near[0][0], 1e-9)
    # Delivery only ever delays a fix: the least-delayed ones put vehicle time on the wall.
    c = max(f[1] - rate * f[0] for f in near)
    t = rate * (sent + up_delay_s) + c
    f = max((f for f in fixes if f[1] <= t), key=lambda f: f[1], default=fixes[0])
    dt = t - f[1]
    # Local NED about home as the companion's (WGS84 meridional and prime vertical radii).
    lat0 = math.radians(home[0])
    w = math.sqrt(1.0 - WGS84_E2 * math.sin(lat0) ** 2)
    rm, rn = EARTH_R * (1.0 - WGS84_E2) / w ** 3, EARTH_R / w
    n = math.radians(f[2] - home[0]) * rm + f[5] * dt
    e = math.radians(f[3] - home[1]) * rn * math.cos(lat0) + f[6] * dt
    return (n, e, f[4] - f[7] * dt, f[5], f[6], f[7]), dt * 1000.0


def judge_tlog(d, target, wind, up_delay_s):
    import skydrop
    got = release_from_tlog(os.path.join(d, "flight.tlog"), up_delay_s)
    if got is None:
        return None, None, None
    (n, e, h, vn, ve, vd), after_ms = got
    imp = skydrop.payload_fall("small", (n, e, -h), (vn, ve, vd), wind, HOME_ALT_AMSL)
    return math.hypot(imp[0] - target[0], imp[1] - target[1]), imp[2], after_ms


def kill(pid):
    try:
        os.kill(pid, signal.SIGTERM)
        for _ in range(20):
            time.sleep(0.1)
            os.kill(pid, 0)
        os.kill(pid, signal.SIGKILL)
    except OSError:
        pass


def free_port():
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fly_skydrop_sitl(a, mission, speed, policy, d):
    """The same flight against skydrop-sitl (lockstep, the mission file as its scenario, the
    airframe of --sitl-args), for comparison: its own impact report is in result.json."""
    w = wind_ne(speed, a.wind_from)
    port = free_port()
    sitl = subprocess.Popen([a.skydrop + "-sitl", "--preset", "small", "--scenario", mission,
                             "--lockstep", "--udpin", f"127.0.0.1:{port}", "--tcp", "127.0.0.1:0",
                             "--out", f"udp:127.0.0.1:{free_port()}",
                             f"--wind={w[0]},{w[1]}", "--home",
                             f"-35.363261,149.165230,{HOME_ALT_AMSL}"] + a.sitl_args.split(),
                            stdout=open(os.path.join(d, "sitl.log"), "w"), stderr=subprocess.STDOUT)
    try:
        time.sleep(0.5)
        cmd = [a.skydrop, "fly", "--connect", f"udpout:127.0.0.1:{port}", "--preset", "small",
               "--out", d]
        if policy != "model":
            cmd += ["--policy", policy]
        cmd += a.fly_args.split()
        with open(os.path.join(d, "fly.log"), "w") as log:
            return subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, timeout=300).returncode
    finally:
        sitl.terminate()
        sitl.wait(timeout=10)


def fly_one(a, mission, speed, policy, d):
    spec = tomllib.load(open(mission, "rb"))
    os.makedirs(d, exist_ok=True)
    if a.sitl == "skydrop":
        log_rc = fly_skydrop_sitl(a, mission, speed, policy, d)
        return judged_row(a, d, spec, mission, speed, policy, log_rc)
    port0, port1 = 5760 + 10 * a.instance, 5762 + 10 * a.instance
    rig = subprocess.run([a.rig, "-I", str(a.instance), "-a", str(spec["alt_m"]), "-s",
                          str(a.speedup)], capture_output=True, text=True)
    open(os.path.join(d, "rig.log"), "w").write(rig.stdout + rig.stderr)
    pid = None
    for line in rig.stdout.splitlines():
        if line.startswith("ARDUPLANE_PID="):
            pid = int(line.split("=", 1)[1])
        elif line.startswith("started arduplane pid") and pid is None:
            pid = int(line.split()[3])
    if rig.returncode != 0:
        if pid:
            kill(pid)
        raise RuntimeError(f"rig.sh failed: {rig.stdout.strip().splitlines()[-1:]}")
    relay = None
    try:
        set_wind(port1, speed, a.wind_from, a.turb)
        if a.settle_s > 0:
            # ArduPlane loiters in the set wind meanwhile: its own wind estimate converges.
            time.sleep(a.settle_s)
        connect = port0
        if a.delay_ms > 0:
            # The link delayed by a known amount each way (scripts/delay_relay.py).
            connect = free_port()
            relay = subprocess.Popen(
                [sys.executable, os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                              "delay_relay.py"),
                 "--listen", f"127.0.0.1:{connect}", "--to", f"127.0.0.1:{port0}",
                 "--delay-ms", str(a.delay_ms)],
                stdout=open(os.path.join(d, "relay.log"), "w"), stderr=subprocess.STDOUT)
            time.sleep(0.5)
        cmd = [a.skydrop, "fly", "--connect", f"tcp:127.0.0.1:{connect}", "--preset", "small",
               "--mission", mission, "--out", d]
        if policy != "model":
            cmd += ["--policy", policy]
        cmd += a.fly_args.split()
        with open(os.path.join(d, "fly.log"), "w") as log:
            p = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT,
                               timeout=60 + 900 / a.speedup)
        log_rc = p.returncode
    finally:
        if relay is not None:
            relay.terminate()
            relay.wait(timeout=10)
        kill(pid)
    return judged_row(a, d, spec, mission, speed, policy, log_rc)


def judged_row(a, d, spec, mission, speed, policy, log_rc):
    path = os.path.join(d, "result.json")
    if not os.path.exists(path):
        raise RuntimeError(f"fly exited {log_rc} without result.json (see {d}/fly.log)")
    res = json.load(open(path))
    target = (spec["target"]["n"], spec["target"]["e"])
    wind = wind_ne(speed, a.wind_from)
    from_fix, fall_t = judge(res, target, wind)
    err, after_ms = from_fix, None
    if a.sitl == "arduplane" and os.path.exists(os.path.join(d, "flight.tlog")):
        # The fixes reach the tlog a relay delay late, which the clock line absorbs; the
        # command reaches the vehicle a relay delay after it was sent: twice the delay on.
        e2, f2, after_ms = judge_tlog(d, target, wind, 2.0 * a.delay_ms / 1000.0)
        if e2 is not None:
            err, fall_t = e2, f2
    rel = res.get("release") or {}
    west = res.get("wind_estimate") or {}
    west_err = (math.hypot(west["n"] - wind[0], west["e"] - wind[1])
                if "n" in west and rel else None)
    lat = res.get("link_latency_ms")
    lat = lat if isinstance(lat, dict) else {"compensated": lat}
    released = res["outcome"] not in ("release_failed",) and bool(rel)
    breach = res["outcome"] == "breach" or (res.get("min_threat_edge_m") or 1e9) < 0
    ok = released and not breach and err is not None and err <= R_FINE
    return {"mission": os.path.basename(mission).removesuffix(".toml"), "wind_m_s": speed,
            "wind_from_deg": a.wind_from, "policy": policy, "outcome": res["outcome"],
            "released": released, "breach": breach, "success": ok,
            "judged_impact_error_m": err, "predicted_impact_error_m":
            res.get("predicted_impact_error_m"), "flight_time_s": res.get("flight_time_s"),
            "min_threat_edge_m": res.get("min_threat_edge_m"), "release_alt_m": rel.get("alt_m"),
            "release_groundspeed_m_s": rel.get("groundspeed_m_s"),
            "release_vd_m_s": rel.get("vd_m_s"), "fall_time_s": fall_t,
            "reported_impact_error_m": res.get("reported_impact_error_m"),
            "delay_ms": a.delay_ms, "latency_measured_ms": lat.get("measured_median"),
            "latency_compensated_ms": lat.get("compensated"), "judged_from_fix_m": from_fix,
            "release_after_fix_ms": after_ms, "settle_s": a.settle_s,
            "wind_estimate_error_m_s": west_err}


def fmt(v, nd=2):
    return "" if v is None or v == "" else (f"{float(v):.{nd}f}")


def table(rows):
    out = ["| wind m/s | policy | flights | success | breaches | median judged impact error | "
           "median predicted | median flight time s |", "|---|---|---|---|---|---|---|---|"]
    keys = sorted({(float(r["wind_m_s"]), r["policy"]) for r in rows})
    for w, pol in keys:
        rs = [r for r in rows if float(r["wind_m_s"]) == w and r["policy"] == pol]
        def med(k):
            v = [float(r[k]) for r in rs if r[k] not in ("", None)]
            return fmt(sorted(v)[len(v) // 2]) if v else ""
        succ = sum(str(r["success"]) == "True" for r in rs)
        br = sum(str(r["breach"]) == "True" for r in rs)
        out.append(f"| {w:g} | {pol} | {len(rs)} | {succ}/{len(rs)} | {br} | "
                   f"{med('judged_impact_error_m')} m | {med('predicted_impact_error_m')} m | "
                   f"{med('flight_time_s')} |")
    out += ["", "| mission | wind | policy | outcome | judged impact m | predicted m | "
            "flight s | min threat edge m |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['mission']} | {float(r['wind_m_s']):g} | {r['policy']} | {r['outcome']} "
                   f"| {fmt(r['judged_impact_error_m'])} | {fmt(r['predicted_impact_error_m'])} "
                   f"| {fmt(r['flight_time_s'], 1)} | {fmt(r['min_threat_edge_m'], 0)} |")
    return "\n".join(out) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--missions", default="missions/ap*.toml")
    ap.add_argument("--winds", default="0,5")
    ap.add_argument("--wind-from", type=float, default=270.0)
    ap.add_argument("--policies", default="model,expert")
    ap.add_argument("--speedup", type=float, default=4.0)
    ap.add_argument("--instance", type=int, default=0)
    ap.add_argument("--turb", type=float, default=0.0,
                    help="SIM_WIND_TURB (ArduPlane's turbulence, m/s; 0 = none)")
    ap.add_argument("--delay-ms", type=float, default=0.0,
                    help="delay the link this many ms each way (scripts/delay_relay.py)")
    ap.add_argument("--rig", default=os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                  "..", "..", "shared", "arduplane", "rig.sh"))
    ap.add_argument("--skydrop", default="target/release/skydrop")
    ap.add_argument("--sitl", choices=["arduplane", "skydrop"], default="arduplane",
                    help="fly against ArduPlane SITL (rig.sh) or, to compare, skydrop-sitl "
                         "--lockstep with the mission as its scenario")
    ap.add_argument("--sitl-args", default="", help="skydrop-sitl flags, e.g. "
                    "'--eta-turn 0.755 --tau-s 0.51' (the airframe ArduPlane measured)")
    ap.add_argument("--settle-s", type=float, default=0.0,
                    help="wall seconds ArduPlane loiters in the set wind before `skydrop fly` "
                         "starts (0: at once, right after the take-off)")
    ap.add_argument("--rejudge", action="store_true",
                    help="judge the flight directories under --out again; fly nothing")
    ap.add_argument("--fly-args", default="", help="more `skydrop fly` flags, e.g. "
                    "'--impact-model live'")
    a = ap.parse_args()
    missions = sorted(glob.glob(a.missions))
    if not missions:
        sys.exit(f"error: --missions {a.missions} matches no file")
    if a.sitl == "arduplane" and not os.path.exists(a.rig):
        sys.exit(f"error: --rig {a.rig} not found")
    os.makedirs(a.out, exist_ok=True)
    csv_path = os.path.join(a.out, "flights.csv")
    rows = list(csv.DictReader(open(csv_path))) if os.path.exists(csv_path) else []
    if a.rejudge:
        old = {(r["mission"], float(r["wind_m_s"]), r["policy"]): r for r in rows}
        rows = []
        for w in [float(x) for x in a.winds.split(",")]:
            for m in missions:
                for pol in a.policies.split(","):
                    name = os.path.basename(m).removesuffix(".toml")
                    d = os.path.join(a.out, f"{name}-w{w:g}-{pol}")
                    if not os.path.exists(os.path.join(d, "result.json")):
                        continue
                    prev = old.get((name, w, pol), {})
                    if prev.get("delay_ms"):
                        a.delay_ms = float(prev["delay_ms"])
                    a.settle_s = float(prev.get("settle_s") or a.settle_s)
                    rows.append(judged_row(a, d, tomllib.load(open(m, "rb")), m, w, pol, 0))
        with open(csv_path + ".part", "w", newline="") as f:
            wr = csv.DictWriter(f, fieldnames=FIELDS)
            wr.writeheader()
            wr.writerows(rows)
        os.replace(csv_path + ".part", csv_path)
        open(os.path.join(a.out, "flights.md"), "w").write(table(rows))
        print(table(rows))
        return
    done = {(r["mission"], float(r["wind_m_s"]), r["policy"]) for r in rows}
    for w in [float(x) for x in a.winds.split(",")]:
        for m in missions:
            for pol in a.policies.split(","):
                name = os.path.basename(m).removesuffix(".toml")
                if (name, w, pol) in done:
                    continue
                d = os.path.join(a.out, f"{name}-w{w:g}-{pol}")
                t0 = time.monotonic()
                try:
                    row = fly_one(a, m, w, pol, d)
                except Exception as e:  # one flight's failure is reported, the rest fly
                    print(f"{name} wind {w:g} {pol}: FAILED to fly: {e}", flush=True)
                    continue
                rows.append(row)
                with open(csv_path + ".part", "w", newline="") as f:
                    wr = csv.DictWriter(f, fieldnames=FIELDS)
                    wr.writeheader()
                    wr.writerows(rows)
                os.replace(csv_path + ".part", csv_path)
                print(f"{name} wind {w:g} {pol}: {row['outcome']} judged "
                      f"{fmt(row['judged_impact_error_m'])} m, predicted "
                      f"{fmt(row['predicted_impact_error_m'])} m ({time.monotonic() - t0:.0f} s)",
                      flush=True)
    open(os.path.join(a.out, "flights.md"), "w").write(table(rows))
    print(table(rows))


if __name__ == "__main__":
    main()
