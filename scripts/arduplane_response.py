#!/usr/bin/env python3
"""Measures an autopilot's response to skydrop's GUIDED bank setpoints from `skydrop fly`
flight logs (flight.tlog), to compare it with skydrop-sitl's airframe (issue 15, section 3;
EXPERIMENTS.md section 9). Reads every DIR/*/flight.tlog given (the directories that
scripts/arduplane_flights.py writes) and prints, pooled over the flights:

- bank response: the first-order lag tau (s) of the achieved N_z = tan(roll) (ATTITUDE)
  towards the commanded one (SET_ATTITUDE_TARGET's roll), least squares on
  dN_z/dt = (N_z,cmd - N_z) / tau, and the dead time that fits best (0-300 ms);
- turn efficiency eta: the course rate (GLOBAL_POSITION_INT vx, vy) over g N_z / V, least
  squares through the origin on samples with |N_z| > 0.1 (skydrop-sitl: psi_dot = eta g N_z / V);
- height and airspeed in turns: the mean change of relative_alt (m) and VFR_HUD airspeed (m/s)
  per unit |N_z|, against the same flight's wings-level mean (and the wings-level spread).

  .venv/bin/python scripts/arduplane_response.py runs/arduplane/*/ [--json OUT.json]

Needs pymavlink. Only the policy's own flight is used (from its first setpoint to the release)."""
import argparse
import bisect
import glob
import json
import math
import os
import sys

os.environ.setdefault("MAVLINK20", "1")
G = 9.80665


def read(path):
    from pymavlink import mavutil
    m = mavutil.mavlink_connection(path, dialect="ardupilotmega")
    att, pos, hud, cmd = [], [], [], []
    last_t = None
    while True:
        x = m.recv_match(blocking=False)
        if x is None:
            break
        t = x.get_type()
        if t == "ATTITUDE":
            att.append((x.time_boot_ms / 1000.0, math.tan(x.roll)))
            last_t = x.time_boot_ms / 1000.0
        elif t == "GLOBAL_POSITION_INT":
            pos.append((x.time_boot_ms / 1000.0, x.vx / 100.0, x.vy / 100.0, x.relative_alt / 1000.0))
            last_t = x.time_boot_ms / 1000.0
        elif t == "VFR_HUD" and last_t is not None:
            hud.append((last_t, x.airspeed))
        elif t == "SET_ATTITUDE_TARGET":
            q0, q1 = x.q[0], x.q[1]
            cmd.append((x.time_boot_ms / 1000.0, math.tan(2.0 * math.atan2(q1, q0))))
        elif t == "COMMAND_LONG" and x.command in (211, 183) and cmd:
            break  # the release: the policy's flight is over
    return att, pos, hud, cmd


def cmd_at(cmd, cmd_t, t, dead):
    """The commanded N_z in force at vehicle time t - dead (the newest setpoint before it);
    `cmd_t` holds the setpoints' times."""
    i = bisect.bisect_right(cmd_t, t - dead)
    return cmd[i - 1][1] if i else None


def lag_fit(flights, dead):
    """Least squares of the exact discrete first-order step a1 - a0 = (c - a0)(1 - e^(-dt/tau))
    over samples of the median interval dt (10 Hz from ArduPlane, 2 Hz from a lockstep SITL)."""
    dts = sorted(t1 - t0 for att, _, _, _ in flights for (t0, _), (t1, _) in zip(att, att[1:]))
    if not dts:
        return None
    dt0 = dts[len(dts) // 2]
    sxx = sxy = syy = 0.0
    n = 0
    for att, _, _, cmd in flights:
        cmd_t = [c[0] for c in cmd]
        for (t0, a0), (t1, a1) in zip(att, att[1:]):
            c = cmd_at(cmd, cmd_t, t0, dead)
            if c is None or abs((t1 - t0) - dt0) > 0.2 * dt0:
                continue
            x, y = c - a0, a1 - a0
            sxx += x * x
            sxy += x * y
            syy += y * y
            n += 1
    if n < 10 or sxx == 0.0:
        return None
    k = sxy / sxx  # 1 - e^(-dt/tau)
    resid = syy - k * sxy
    tau = -dt0 / math.log(1.0 - k) if 0.0 < k < 1.0 else float("inf")
    return tau, resid / n, n


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dirs", nargs="+")
    ap.add_argument("--json")
    a = ap.parse_args()
    logs = []
    for d in a.dirs:
        logs += glob.glob(os.path.join(d, "flight.tlog")) or glob.glob(os.path.join(d, "*", "flight.tlog"))
    if not logs:
        sys.exit("error: no flight.tlog under the directories given")
    flights = [read(p) for p in sorted(set(logs))]
    # Bank response: the dead time with the least residual, and its tau.
    best = None
    for dead_ms in range(0, 301, 20):
        r = lag_fit(flights, dead_ms / 1000.0)
        if r and (best is None or r[1] < best[2]):
            best = (dead_ms, r[0], r[1], r[2])
    # Turn efficiency: course rate against g N_z / V.
    sxx = sxy = 0.0
    n_eta = 0
    lvl_h, turn = [], []
    for att, pos, hud, _ in flights:
        ai = 0
        for (t0, vx0, vy0, h0), (t1, vx1, vy1, h1) in zip(pos, pos[1:]):
            dt = t1 - t0
            if not (0.0 < dt <= 0.6):
                continue
            c0, c1 = math.atan2(vy0, vx0), math.atan2(vy1, vx1)
            rate = math.remainder(c1 - c0, 2 * math.pi) / dt
            v = math.hypot(vx0 + vx1, vy0 + vy1) / 2.0
            while ai + 1 < len(att) and att[ai + 1][0] <= (t0 + t1) / 2:
                ai += 1
            if not att or v < 5.0:
                continue
            nz = att[ai][1]
            if abs(nz) > 0.1:
                x = G * nz / v
                sxx += x * x
                sxy += x * rate
                n_eta += 1
        hi = 0
        samples = []
        att_t = [x[0] for x in att]
        for (t, _, _, h) in pos:
            while hi + 1 < len(hud) and hud[hi + 1][0] <= t:
                hi += 1
            if not att or not hud:
                continue
            # the first attitude sample at or after t (the last one past the end)
            j = min(bisect.bisect_left(att_t, t), len(att) - 1)
            samples.append((abs(att[j][1]), h, hud[hi][1]))
        level = [x for x in samples if x[0] < 0.05]
        if level:
            h0 = sum(x[1] for x in level) / len(level)
            v0 = sum(x[2] for x in level) / len(level)
            lvl_h += [(0.0, x[1] - h0, x[2] - v0, x[1], x[2]) for x in level]
            turn += [(x[0], x[1] - h0, x[2] - v0) for x in samples if x[0] >= 0.05]
    out = {"flights": len(flights)}
    if best:
        out["bank_lag_tau_s"] = best[1]
        out["bank_dead_time_ms"] = best[0]
        out["bank_samples"] = best[3]
    if n_eta:
        out["turn_efficiency_eta"] = sxy / sxx
        out["turn_samples"] = n_eta
    if lvl_h and turn:
        snz = sum(x[0] for x in turn)
        # Against each flight's own wings-level mean.
        out["height_change_per_nz_m"] = sum(x[1] for x in turn) / snz
        out["airspeed_change_per_nz_m_s"] = sum(x[2] for x in turn) / snz
        out["level_height_sd_m"] = math.sqrt(sum(x[1] ** 2 for x in lvl_h) / len(lvl_h))
        out["level_airspeed_sd_m_s"] = math.sqrt(sum(x[2] ** 2 for x in lvl_h) / len(lvl_h))
        out["turn_samples_mean_nz"] = snz / len(turn)
    print(json.dumps(out, indent=1))
    if a.json:
        json.dump(out, open(a.json, "w"), indent=1)


if __name__ == "__main__":
    main()
