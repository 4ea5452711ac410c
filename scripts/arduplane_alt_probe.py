#!/usr/bin/env python3
"""Measures how a real ArduPlane SITL in GUIDED answers altitude-change commands, with and
without a companion holding a bank setpoint (SET_ATTITUDE_TARGET), and writes the raw time
series (CSV) and a summary (text).

Starts ArduPlane SITL instance I with ../shared/arduplane/rig.sh (armed, GUIDED loiter at
--alt m), connects to its SERIAL0 (tcp 5760+10I) as a companion (sysid 245, compid 191), asks
for GLOBAL_POSITION_INT, VFR_HUD and ATTITUDE at 10 Hz, reads the TECS / roll parameters, then
flies these cases one after another (each from the altitude the previous one ended at):

  c_down, c_up    SET_POSITION_TARGET_GLOBAL_INT, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, type_mask
                  4091 (every field ignored but z): to ALT-60 m, then back to ALT
  a_down, a_up    COMMAND_LONG MAV_CMD_GUIDED_CHANGE_ALTITUDE (43001), param7 = the height above
                  home (COMMAND_LONG is run as COMMAND_INT with frame GLOBAL_RELATIVE_ALT),
                  param3 = 0 (as fast as it can): to ALT-60 m, then back to ALT
  b_down, b_up    the same while SET_ATTITUDE_TARGET streams at 2 Hz as skydrop's companion
                  sends it (type_mask 254, q = a pure roll of --bank deg, thrust 0), from 10 s
                  before b_down to the end of b_up
  b_release       no command: the bank stream stops; 40 s of GUIDED taking the roll back
  a_r2_up         43001 with param3 = 2 m/s: to ALT+30 m (a finite rate request)
  a_r5_down       43001 with param3 = 5 m/s: to ALT-30 m
  a_restore       43001 with param3 = 0: back to ALT
  c_after_a       SET_POSITION_TARGET_GLOBAL_INT to ALT-30 m once 43001 has set GUIDED's
                  altitude target (no mode change in between): does it still act?
  c_after_reset   DO_SET_MODE LOITER, then GUIDED (mode entry clears that target), then
                  SET_POSITION_TARGET_GLOBAL_INT to ALT-30 m again

Each case logs 3 s (b_down: 10 s, the bank settling) before its command and ends 20 s after the
altitude first came within 2 m of the target and stayed within 2 m for the last 5 s, or at
--case-timeout vehicle seconds. Times are the vehicle's (GLOBAL_POSITION_INT.time_boot_ms).

  ~/arduplane/venv/bin/python scripts/arduplane_alt_probe.py \\
      [--instance 6] [--alt 120] [--speedup 1] [--bank 20] [--case-timeout 120] \\
      [--out docs/results/arduplane/alt-change-probe]

Writes OUT.csv (t_s from the case's command, case, relative_alt_m, climb_m_s (VFR_HUD),
roll_deg, airspeed_m_s; decimated to stay under 300 kB) and OUT.txt (the figures per case,
the parameters, the command line). Needs pymavlink and an ArduPlane SITL built by
../shared/arduplane/build.sh (ARDUPLANE_HOME, default ~/arduplane). Stops the SITL it started.
"""
import argparse
import math
import os
import shlex
import subprocess
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from arduplane_flights import kill  # noqa: E402  (SIGTERM, then SIGKILL after 2 s)

from pymavlink import mavutil  # noqa: E402

M = mavutil.mavlink
GUIDED, LOITER = 15, 12
CMD_GUIDED_CHANGE_ALTITUDE = 43001
ALT_ONLY_MASK = 0xFFF & ~M.POSITION_TARGET_TYPEMASK_Z_IGNORE  # 4091
PARAMS = ["TECS_CLMB_MAX", "TECS_SINK_MAX", "TECS_SINK_MIN", "TECS_HDEM_TCONST",
          "TECS_TIME_CONST", "TECS_PITCH_MAX", "TECS_PITCH_MIN", "ALT_HOLD_RTL", "RTL_ALTITUDE",
          "AIRSPEED_CRUISE", "TRIM_ARSPD_CM", "AIRSPEED_MIN", "AIRSPEED_MAX", "ROLL_LIMIT_DEG",
          "PTCH_LIM_MAX_DEG", "PTCH_LIM_MIN_DEG", "THR_MAX", "TRIM_THROTTLE", "ARSPD_USE"]
BAND_M = 2.0
SRC_COMMIT = "2598e9d4b2e7630e779019c0fd18a904f790d08e"
# What ArduPlane's source (SRC_COMMIT, V4.7.0-dev) does with each command; file:line there.
SOURCE_NOTES = """\
MAV_CMD_GUIDED_CHANGE_ALTITUDE (43001)
  * COMMAND_LONG is run as a COMMAND_INT (libraries/GCS_MAVLink/GCS_Common.cpp:5257-5272):
    43001 stores no location (command_long_stores_location, :5211-5226), so the frame is the
    default MAV_FRAME_GLOBAL_RELATIVE_ALT (:5259); param1-4 pass through (:5298-5301) and
    z = param7 (:5305). The ACK carries the handler's result (:5327).
  * ArduPlane/GCS_MAVLink_Plane.cpp:689-719 (compiled in: AP_PLANE_OFFBOARD_GUIDED_SLEW_ENABLED
    1, ArduPlane/config.h:209; dispatched at :783): FAILED unless in GUIDED (:691-693);
    DENIED for z == -1 or z == 0 (:695-698) and for a frame other than GLOBAL[_INT],
    GLOBAL_RELATIVE_ALT[_INT], GLOBAL_TERRAIN_ALT[_INT] (:700-703, GCS_Common.cpp:7247-7268);
    sets guided_state.target_location's altitude to z in that frame (:707-709) and
    target_alt_rate = |param3| m/s, or 1000 m/s when param3 == 0 ("maximum rate", :711-717).
    param1/2/4-6 are not read.
  * ArduPlane/mode_guided.cpp:161-191 (ModeGuided::update_target_altitude, run by
    adjust_altitude_target at 10 Hz, ArduPlane/Plane.cpp:79): while that target is set, each
    call puts the TECS altitude target at the final target clamped to the CURRENT altitude
    +- rate * dt (:168-185): with param3 == 0 the whole step at once; with a finite param3 the
    demand leads the aircraft by only rate * 0.1 s. Mode entry clears it
    (ArduPlane/mode.cpp:62-63); until then it overrides every other altitude source in GUIDED.
  * TECS then limits the demand's rate to TECS_CLMB_MAX and TECS_SINK_MAX (each scaled down
    while pitch or throttle saturates; libraries/AP_TECS/AP_TECS.cpp:538-539, 555-561, 588-606)
    and lags it first-order by TECS_HDEM_TCONST (:576-580).
SET_POSITION_TARGET_GLOBAL_INT (86)
  * ArduPlane/GCS_MAVLink_Plane.cpp:1145-1181: ignored outside GUIDED (:1153-1156); a frame the
    table above does not know is refused whole with a STATUSTEXT (:1161-1166); only
    POSITION_TARGET_TYPEMASK_Z_IGNORE (bit 2) is looked at (:1171): when clear, alt (in the
    message's frame) becomes the new altitude through handle_change_alt_request (:1172-1180).
    lat_int/lon_int, velocities, accelerations and yaw are never read. No ACK.
  * handle_change_alt_request (:509-523): next_WP_loc's altitude = that altitude (as AMSL),
    and reset_offset_altitude(), so Mode::update_target_altitude (ArduPlane/mode.cpp:189-230)
    hands next_WP_loc's altitude straight to TECS (:210-213 / :227-228) - unless 43001's
    target is set, which ModeGuided::update_target_altitude applies instead (above).
SET_ATTITUDE_TARGET (82)
  * ArduPlane/GCS_MAVLink_Plane.cpp:1055-1121: ignored outside GUIDED (:1062-1064); type_mask is
    inverted (:1087); 254 leaves bit 0 (body roll rate) clear, which ArduPlane reads as
    "partial, including roll" (:1092-1098): the roll of q becomes forced_rpy_cd.x. (By the
    MAVLink definition 254 sets ATTITUDE_IGNORE; ArduPlane's reading is its own.) Bit 6 set:
    throttle ignored, so TECS keeps the throttle (:1114-1120).
  * ArduPlane/mode_guided.cpp:40-43: that roll, clamped to ROLL_LIMIT_DEG, replaces the
    navigation roll for 3 s after the last message; pitch and throttle stay TECS's
    (:78-100), so altitude commands still act."""


def roll_quaternion(roll_rad):
    """skydrop's bank setpoint (src/companion/mod.rs fn setpoint): a pure roll, [w, x, y, z]."""
    return [math.cos(roll_rad / 2), math.sin(roll_rad / 2), 0.0, 0.0]


class Probe:
    def __init__(self, url, speedup):
        self.speedup = speedup
        self.conn = mavutil.mavlink_connection(url, source_system=245, source_component=191,
                                               autoreconnect=False)
        hb = self.conn.wait_heartbeat(timeout=20)
        if hb is None:
            raise RuntimeError(f"no HEARTBEAT on {url}")
        self.ts, self.tc = self.conn.target_system, self.conn.target_component
        self.t_boot = None       # newest vehicle time, s
        self.last = {}
        self.rows = []           # (t_boot, case, rel_alt, climb, roll_deg, airspeed)
        self.case = None
        self.bank_deg = None     # streaming SET_ATTITUDE_TARGET when set
        self.next_hb = self.next_att = 0.0
        self.texts = []
        self.boot_wall = time.monotonic()

    def pump(self, dt_wall):
        end = time.monotonic() + dt_wall
        while True:
            now = time.monotonic()
            if now >= self.next_hb:
                self.next_hb = now + 1.0
                self.conn.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER,
                                             M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            if self.bank_deg is not None and now >= self.next_att:
                self.next_att = now + 0.5 / self.speedup
                tb = int(1000 * (self.t_boot or 0.0)) & 0xFFFFFFFF
                self.conn.mav.set_attitude_target_send(
                    tb, self.ts, self.tc, 254, roll_quaternion(math.radians(self.bank_deg)),
                    0.0, 0.0, 0.0, 0.0)
            m = self.conn.recv_match(blocking=True,
                                     timeout=max(0.005, min(0.05, end - time.monotonic())))
            if m is not None and m.get_srcSystem() == self.ts:
                t = m.get_type()
                self.last[t] = m
                if t == "STATUSTEXT":
                    self.texts.append((self.t_boot, m.text))
                    print(f"  [{self.t_boot or 0:8.1f}] text: {m.text}", flush=True)
                elif t == "GLOBAL_POSITION_INT":
                    self.t_boot = m.time_boot_ms / 1000.0
                    if self.case is not None:
                        hud, att = self.last.get("VFR_HUD"), self.last.get("ATTITUDE")
                        self.rows.append((self.t_boot, self.case, m.relative_alt / 1000.0,
                                          hud.climb if hud else float("nan"),
                                          math.degrees(att.roll) if att else float("nan"),
                                          hud.airspeed if hud else float("nan")))
                yield m
            if time.monotonic() >= end:
                return

    def run(self, dt_wall):
        for _ in self.pump(dt_wall):
            pass

    def wait(self, pred, dt_wall):
        end = time.monotonic() + dt_wall
        while time.monotonic() < end:
            for m in self.pump(min(0.5, end - time.monotonic())):
                if pred(m):
                    return m
        return None

    def run_vehicle(self, dt):
        """Pump for dt vehicle seconds."""
        t0 = self.t_boot
        while self.t_boot is None or self.t_boot - t0 < dt:
            self.run(0.05)

    def command(self, cmd, params, tries=3):
        """COMMAND_LONG; returns (result, vehicle time sent, vehicle time acked) or (None, ..)."""
        p = list(params) + [0.0] * (7 - len(params))
        sent = self.t_boot
        for i in range(tries):
            self.conn.mav.command_long_send(self.ts, self.tc, cmd, i, *p)
            a = self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd,
                          max(1.0, 3.0 / self.speedup))
            if a is not None:
                return a.result, sent, self.t_boot
        return None, sent, None

    def set_interval(self, msgid, hz):
        return self.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, (msgid, 1e6 / hz))[0]

    def set_mode(self, n):
        self.command(M.MAV_CMD_DO_SET_MODE, (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, n))
        return self.wait(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == n,
                         max(3.0, 6.0 / self.speedup)) is not None

    def param(self, name):
        for _ in range(3):
            self.conn.mav.param_request_read_send(self.ts, self.tc, name.encode(), -1)
            m = self.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name,
                          max(1.0, 2.0 / self.speedup))
            if m is not None:
                return m.param_value
        return None

    def alt_only_target(self, rel_alt_m):
        tb = int(1000 * (self.t_boot or 0.0)) & 0xFFFFFFFF
        self.conn.mav.set_position_target_global_int_send(
            tb, self.ts, self.tc, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, ALT_ONLY_MASK,
            0, 0, rel_alt_m, 0, 0, 0, 0, 0, 0, 0, 0)

    def h(self):
        g = self.last.get("GLOBAL_POSITION_INT")
        return g.relative_alt / 1000.0 if g else None


def fly_case(p, name, target, send, pre_s, timeout_s, hold_s=20.0):
    """Log pre_s vehicle s, send (returns the ACK result or None), then log until settled."""
    p.case = name
    p.run_vehicle(pre_s)
    ack, t_sent, t_ack = send()
    t_cmd = t_sent if t_sent is not None else p.t_boot
    print(f"{name}: from {p.h():.1f} m to {target:.1f} m at t_boot {t_cmd:.1f} s, ACK {ack}",
          flush=True)
    t_reach = None
    while True:
        p.run(0.1)
        t = p.t_boot - t_cmd
        h = p.h()
        if t_reach is None and abs(h - target) <= BAND_M:
            t_reach = t
        if t > timeout_s:
            break
        if t_reach is not None and t >= t_reach + hold_s:
            recent = [r[2] for r in p.rows if r[1] == name and r[0] - t_cmd >= t - 5.0]
            if recent and max(abs(x - target) for x in recent) <= BAND_M:
                break
    p.case = None
    return {"case": name, "target": target, "ack": ack, "t_cmd_boot": t_cmd,
            "ack_delay_s": (t_ack - t_sent) if (t_ack is not None and t_sent is not None)
            else None}


def linfit(xs, ys):
    n = len(xs)
    if n < 3:
        return None
    mx, my = sum(xs) / n, sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    if sxx == 0:
        return None
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sxx


def median(v):
    v = sorted(v)
    return v[len(v) // 2] if v else None


def analyse(info, rows):
    t0 = info["t_cmd_boot"]
    s = [(r[0] - t0, r[2], r[3], r[4], r[5]) for r in rows if r[1] == info["case"]]
    pre = [x for x in s if -1.0 <= x[0] <= 0.0] or [x for x in s if x[0] <= 0.0][-1:] or s[:1]
    post = [x for x in s if x[0] > 0.0]
    h0 = sum(x[1] for x in pre) / len(pre)
    tgt = info["target"]
    dh = tgt - h0
    sg = 1.0 if dh >= 0 else -1.0
    out = dict(info, h0=h0, dh=dh, h_end=post[-1][1] if post else None,
               duration_s=post[-1][0] if post else 0.0)

    def first(pred):
        return next((x[0] for x in post if pred(x)), None)
    prog = lambda x: (x[1] - h0) / dh if abs(dh) > 1e-6 else 0.0  # noqa: E731
    out["t_move_1m_s"] = first(lambda x: sg * (x[1] - h0) >= 1.0)
    out["t10_s"] = first(lambda x: prog(x) >= 0.1)
    out["t63_s"] = first(lambda x: prog(x) >= 0.632)
    out["t90_s"] = first(lambda x: prog(x) >= 0.9)
    out["t_within_2m_s"] = first(lambda x: abs(x[1] - tgt) <= BAND_M)
    last_out = None
    for x in post:
        if abs(x[1] - tgt) > BAND_M:
            last_out = x[0]
    out["t_settled_2m_s"] = (None if out["t_within_2m_s"] is None else
                             (last_out if last_out is not None else 0.0))
    if out["t_within_2m_s"] is not None:
        after = [sg * (x[1] - tgt) for x in post if x[0] >= (out["t10_s"] or 0.0)]
        out["overshoot_m"] = max(0.0, max(after)) if after else None
    else:
        out["overshoot_m"] = None
    mid = [x for x in post if 0.2 <= prog(x) <= 0.8]
    out["mid_samples"] = len(mid)
    out["rate_fit_m_s"] = linfit([x[0] for x in mid], [x[1] for x in mid])
    out["climb_median_mid_m_s"] = median([x[2] for x in mid])
    out["climb_peak_m_s"] = (max((sg * x[2] for x in post), default=None) or 0.0) * sg
    # the tail: |error| from 10 m down to 2 m, ln|e| against t
    tail = [x for x in post if BAND_M <= abs(tgt - x[1]) <= 10.0 and sg * (tgt - x[1]) > 0
            and (out["t63_s"] is not None and x[0] >= out["t63_s"])]
    sl = linfit([x[0] for x in tail], [math.log(abs(tgt - x[1])) for x in tail])
    out["tail_tau_s"] = (-1.0 / sl) if sl is not None and sl < 0 else None
    if abs(dh) < 3.0:
        # no real change asked for (b_release): only the motion, roll and airspeed below
        for k in ("t_move_1m_s", "t10_s", "t63_s", "t90_s", "t_within_2m_s", "t_settled_2m_s",
                  "overshoot_m", "rate_fit_m_s", "climb_median_mid_m_s", "tail_tau_s"):
            out[k] = None
    if post:
        out["moved_m"] = post[-1][1] - h0
    rolls = [x[3] for x in post]
    out["roll_mean_deg"] = sum(rolls) / len(rolls) if rolls else None
    out["roll_sd_deg"] = (math.sqrt(sum((r - out["roll_mean_deg"]) ** 2 for r in rolls) /
                                    len(rolls)) if rolls else None)
    out["roll_min_deg"], out["roll_max_deg"] = (min(rolls), max(rolls)) if rolls else (None,) * 2
    hs = [x[1] for x in post]
    out["alt_min_m"], out["alt_max_m"] = (min(hs), max(hs)) if hs else (None,) * 2
    asp = [x[4] for x in post]
    out["airspeed_min_m_s"], out["airspeed_max_m_s"] = (min(asp), max(asp)) if asp else (None,) * 2
    return out


def fmt(v, nd=2):
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--instance", type=int, default=6)
    ap.add_argument("--alt", type=float, default=120.0)
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--bank", type=float, default=20.0)
    ap.add_argument("--case-timeout", type=float, default=120.0)
    ap.add_argument("--out", default=os.path.join(HERE, "..", "docs", "results", "arduplane",
                                                  "alt-change-probe"))
    ap.add_argument("--rig", default=os.path.join(HERE, "..", "..", "shared", "arduplane",
                                                  "rig.sh"))
    a = ap.parse_args()
    py = sys.executable.replace(os.path.expanduser("~"), "~", 1)
    cmdline = " ".join([py, "scripts/arduplane_alt_probe.py"] +
                       [shlex.quote(x) for x in sys.argv[1:]])
    wall0 = time.time()
    rig = subprocess.run([a.rig, "-I", str(a.instance), "-a", f"{a.alt:g}", "-s",
                          f"{a.speedup:g}"], capture_output=True, text=True)
    pid, rig_dir = None, None
    for line in rig.stdout.splitlines():
        if line.startswith("ARDUPLANE_PID="):
            pid = int(line.split("=", 1)[1])
        elif line.startswith("started arduplane pid") and pid is None:
            pid = int(line.split()[3])
        elif line.startswith("RIG_DIR="):
            rig_dir = line.split("=", 1)[1]
    if rig.returncode != 0:
        if pid:
            kill(pid)
        sys.exit(f"rig.sh failed:\n{rig.stdout}\n{rig.stderr}")
    print(f"SITL pid {pid} in GUIDED at {a.alt:g} m (rig dir {rig_dir})", flush=True)
    results, params = [], {}
    try:
        p = Probe(f"tcp:127.0.0.1:{5760 + 10 * a.instance}", a.speedup)
        for msgid in (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_VFR_HUD,
                      M.MAVLINK_MSG_ID_ATTITUDE):
            p.set_interval(msgid, 10.0)
        p.run(1.0)
        hb = p.last.get("HEARTBEAT")
        if hb is None or hb.custom_mode != GUIDED:
            raise RuntimeError(f"not in GUIDED: {hb}")
        for n in PARAMS:
            params[n] = p.param(n)
        print("params:", params, flush=True)
        H, T = a.alt, a.case_timeout
        ch = lambda alt, rate=0.0: (lambda: p.command(  # noqa: E731
            CMD_GUIDED_CHANGE_ALTITUDE, (0, 0, rate, 0, 0, 0, alt)))

        def stop_bank():
            # the companion stops: its roll setpoint lapses 3 s after the last message
            p.bank_deg = None
            return None, p.t_boot, None

        def spt(alt):
            def send():
                t = p.t_boot
                p.alt_only_target(alt)
                return None, t, None
            return send
        cases = [("c_down", H - 60, spt(H - 60), 3.0, T),
                 ("c_up", H, spt(H), 3.0, T),
                 ("a_down", H - 60, ch(H - 60), 3.0, T),
                 ("a_up", H, ch(H), 3.0, T),
                 ("b_down", H - 60, ch(H - 60), 10.0, T),
                 ("b_up", H, ch(H), 3.0, T),
                 ("b_release", H, stop_bank, 0.0, 40.0),
                 ("a_r2_up", H + 30, ch(H + 30, 2.0), 3.0, T),
                 ("a_r5_down", H - 30, ch(H - 30, 5.0), 3.0, T),
                 ("a_restore", H, ch(H), 3.0, T),
                 ("c_after_a", H - 30, spt(H - 30), 3.0, 40.0),
                 ("c_after_reset", H - 30, spt(H - 30), 10.0, T)]
        for name, tgt, send, pre, tmo in cases:
            if name == "b_down":
                p.bank_deg = a.bank
            if name == "c_after_reset":
                # a mode change (LOITER, then GUIDED) clears 43001's altitude target
                if not (p.set_mode(LOITER) and p.set_mode(GUIDED)):
                    raise RuntimeError("LOITER -> GUIDED failed")
            info = fly_case(p, name, tgt, send, pre, tmo,
                            hold_s=40.0 if name == "b_release" else 20.0)
            r = analyse(info, p.rows)
            results.append(r)
            print("  " + ", ".join(f"{k} {fmt(v)}" for k, v in r.items()), flush=True)
        mode_end = p.last.get("HEARTBEAT").custom_mode
    finally:
        if pid:
            kill(pid)
    write(a, cmdline, params, results, p.rows, p.texts, mode_end, wall0)


def write(a, cmdline, params, results, rows, texts, mode_end, wall0):
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    t0 = {r["case"]: r["t_cmd_boot"] for r in results}
    lines = ["t_s,case,relative_alt_m,climb_m_s,roll_deg,airspeed_m_s"]
    lines += [f"{r[0] - t0[r[1]]:.2f},{r[1]},{r[2]:.2f},{r[3]:.2f},{r[4]:.1f},{r[5]:.1f}"
              for r in rows]
    step = 1
    while sum(len(x) + 1 for x in lines[1::step]) + len(lines[0]) > 290_000:
        step += 1
    keep = [lines[0]] + lines[1::step]
    open(a.out + ".csv", "w").write("\n".join(keep) + "\n")
    ap_commit = "n/a"
    src = os.environ.get("ARDUPLANE_SRC", os.path.expanduser("~/apbuild/ardupilot"))
    try:
        ap_commit = subprocess.run(["git", "-C", src, "rev-parse", "HEAD"], capture_output=True,
                                   text=True).stdout.strip() or "n/a"
    except OSError:
        pass
    o = [f"# ArduPlane SITL GUIDED altitude-change probe ({time.strftime('%Y-%m-%d', time.gmtime(wall0))})",
         "",
         f"command: {cmdline}",
         f"ArduPilot commit: {ap_commit} (built by ../shared/arduplane/build.sh)",
         f"rig: rig.sh -I {a.instance} -a {a.alt:g} -s {a.speedup:g}; companion on SERIAL0 tcp "
         f"{5760 + 10 * a.instance}; GLOBAL_POSITION_INT / VFR_HUD / ATTITUDE asked at 10 Hz; "
         f"CSV: one row per GLOBAL_POSITION_INT, decimation step {step}",
         f"bank setpoint in b_*: {a.bank:g} deg (SET_ATTITUDE_TARGET type_mask 254, 2 Hz)",
         f"mode at the end: {mode_end}", "", "## parameters (PARAM_REQUEST_READ)", ""]
    o += [f"  {k:18s} {fmt(v, 3) if v is not None else 'absent'}" for k, v in params.items()]
    o += ["", "## cases (times in vehicle seconds from the command; rates signed, m/s)", ""]
    keys = ["target", "h0", "h_end", "ack", "ack_delay_s", "t_move_1m_s", "t10_s", "t63_s",
            "t90_s", "t_within_2m_s", "t_settled_2m_s", "overshoot_m", "rate_fit_m_s",
            "climb_median_mid_m_s", "climb_peak_m_s", "tail_tau_s", "moved_m", "roll_mean_deg",
            "roll_sd_deg", "roll_min_deg", "roll_max_deg", "alt_min_m", "alt_max_m", "airspeed_min_m_s",
            "airspeed_max_m_s", "duration_s"]
    o.append("  " + "case".ljust(20) + "".join(r["case"].rjust(14) for r in results))
    for k in keys:
        o.append("  " + k.ljust(20) + "".join(fmt(r.get(k)).rjust(14) for r in results))
    o += ["", "ack: MAV_RESULT (0 ACCEPTED); SET_POSITION_TARGET_GLOBAL_INT has no ACK (n/a); "
          "ack_delay_s is quantised to the 0.1 s fixes (0.00: within one fix).",
          "b_release: no command; the bank stream stops at t = 0 (GUIDED's loiter takes the "
          "roll back 3 s later); c_after_reset: DO_SET_MODE LOITER then GUIDED before it.",
          "rate_fit: least-squares slope of relative_alt over 20-80 % of the change; "
          "tail_tau: time constant of |error| from 10 m to 2 m (ln|e| slope).", ""]
    if texts:
        o += ["## STATUSTEXT during the probe", ""]
        o += [f"  {fmt(t, 1)} s boot: {s}" for t, s in texts] + [""]
    o += ["## what the source says (ArduPilot " + SRC_COMMIT[:8] + ")", "", SOURCE_NOTES, ""]
    open(a.out + ".txt", "w").write("\n".join(o) + "\n")
    print(f"wrote {a.out}.csv ({len(keep) - 1} rows, step {step}) and {a.out}.txt")


if __name__ == "__main__":
    main()
