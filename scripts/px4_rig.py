#!/usr/bin/env python3
"""Starts a real PX4 SITL (SIH airplane, built outside the repo by ../shared/px4/build.sh) and
flies it up to a loiter, ready for `skydrop fly` (issue 38). Also measures how PX4 fixed-wing
tracks offboard path setpoints (--probe), the measurement behind the companion's PX4 setpoint
form (EXPERIMENTS.md section 11).

  .venv/bin/python scripts/px4_rig.py [--px4-home ~/px4] [--instance 0] [--alt 100]
      [--airspeed 18] [--param NAME=VALUE ...] [--probe 'nz,nz,...' --probe-s 15]
      [--hold] [--ready-file F]

Starts PX4 (PX4_DAEMON=1, a fresh working dir, PX4_HOME_ALT=0: at this PX4 commit TECS's
altitude reference starts at 0 m AMSL and slews at 3 m/s, see ../shared/px4/README.md), waits
for its HEARTBEAT on the GCS link (udp 14550+i... PX4 sends to 14550), sets the parameters,
takes off (MAV_CMD_NAV_TAKEOFF, arm), climbs to --alt and waits for AUTO.LOITER. Prints
PX4_PID=<pid> and READY once loitering (and writes --ready-file). With --hold it then keeps the
GCS link alive until killed (SIGTERM stops PX4 too).

--probe flies, for each N_z in the list, --probe-s seconds of OFFBOARD with
SET_POSITION_TARGET_GLOBAL_INT streamed at 20 Hz: position = the vehicle's own, velocity =
its ground velocity, acceleration = g N_z across it (positive = to the RIGHT of the
velocity), and prints the turn rate and bank PX4 flew (positive = right, clockwise) against
the coordinated-turn rate g N_z / V. PX4 main @ 02e73e3b flies the opposite side:
`probe nz +0.30 cmd_rate +9.34 deg/s flown -9.06 deg/s roll -16.2 deg (atan +16.7) ...`
(docs/results/px4/path-probe-*.txt), which is why the companion mirrors it.
"""
import argparse
import math
import os
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

mav = mavutil.mavlink
G0 = 9.80665
INT_TYPES = (mav.MAV_PARAM_TYPE_INT32, mav.MAV_PARAM_TYPE_UINT8, mav.MAV_PARAM_TYPE_INT8,
             mav.MAV_PARAM_TYPE_UINT16, mav.MAV_PARAM_TYPE_INT16, mav.MAV_PARAM_TYPE_UINT32)


def px4_mode(hb):
    if hb is None:
        return None
    main, sub = (hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF
    names = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STAB"}
    subs = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND"}
    n = names.get(main, str(main))
    return n + "." + subs.get(sub, str(sub)) if main == 4 else n


class Px4:
    def __init__(self, url, sysid=245):
        self.m = mavutil.mavlink_connection(url, source_system=sysid, source_component=190)
        self.hb = self.gpi = self.att = self.hud = None
        self.acks, self.params = {}, {}
        self.t_hb = 0.0
        self.stream = None
        self.texts = []
        self.tlog = None  # a file: every message received is written to it (tlog format)

    def record(self, path):
        """Writes every message received from now on to `path` as a tlog (pymavlink's UDP
        link does not honour setup_logfile)."""
        self.tlog = open(path, "wb")

    def pump(self, seconds, until=None):
        end = time.time() + seconds
        t_sp = 0.0
        while time.time() < end:
            now = time.time()
            if now - self.t_hb >= 1.0:
                self.m.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                self.t_hb = now
            if self.stream and now - t_sp >= 0.05:
                self.stream()
                t_sp = now
            msg = self.m.recv_match(blocking=True, timeout=0.02)
            if msg is not None and self.tlog is not None and msg.get_type() != "BAD_DATA":
                self.tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + msg.get_msgbuf())
            if msg is not None:
                t = msg.get_type()
                if t == "HEARTBEAT" and msg.autopilot == mav.MAV_AUTOPILOT_PX4:
                    self.hb = msg
                elif t == "GLOBAL_POSITION_INT":
                    self.gpi = msg
                elif t == "ATTITUDE":
                    self.att = msg
                elif t == "VFR_HUD":
                    self.hud = msg
                elif t == "COMMAND_ACK":
                    self.acks[msg.command] = msg.result
                elif t == "PARAM_VALUE":
                    v = msg.param_value
                    if msg.param_type in INT_TYPES:
                        v = struct.unpack("<i", struct.pack("<f", v))[0]
                    self.params[msg.param_id] = v
                elif t == "STATUSTEXT":
                    self.texts.append(msg.text)
                    print(f"   px4: {msg.text}", flush=True)
            if until and until():
                return True
        return bool(until and until())

    def armed(self):
        return bool(self.hb and self.hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)

    def mode(self):
        return px4_mode(self.hb)

    def rel_alt(self):
        return self.gpi.relative_alt / 1000.0 if self.gpi else float("nan")

    def command(self, cmd, *p, wait=3.0):
        p = list(p) + [0] * (7 - len(p))
        self.acks.pop(cmd, None)
        self.m.mav.command_long_send(self.hb.get_srcSystem(), 1, cmd, 0, *p)
        self.pump(wait, lambda: cmd in self.acks)
        return self.acks.get(cmd)

    def set_mode(self, main, sub=0):
        return self.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def set_param(self, name, value):
        self.params.pop(name, None)
        self.m.mav.param_request_read_send(self.hb.get_srcSystem(), 1, name.encode(), -1)
        self.pump(3, lambda: name in self.params)
        if name not in self.params:
            raise RuntimeError(f"PX4 has no parameter {name}")
        is_int = isinstance(self.params[name], int)
        for _ in range(5):
            self.params.pop(name, None)
            if is_int:
                raw = struct.unpack("<f", struct.pack("<i", int(value)))[0]
                self.m.mav.param_set_send(self.hb.get_srcSystem(), 1, name.encode(), raw,
                                          mav.MAV_PARAM_TYPE_INT32)
            else:
                self.m.mav.param_set_send(self.hb.get_srcSystem(), 1, name.encode(), float(value),
                                          mav.MAV_PARAM_TYPE_REAL32)
            if self.pump(2, lambda: name in self.params) and abs(self.params[name] - value) < 1e-3:
                return
        raise RuntimeError(f"{name} was not set to {value}")


def start_px4(px4_home, instance, run_dir):
    env = dict(os.environ, PX4_DAEMON="1", PX4_RUN_DIR=run_dir, PX4_HOME_ALT="0")
    log = open(os.path.join(run_dir, "px4.log"), "w")
    return subprocess.Popen([os.path.join(px4_home, "bin", "px4-sih-airplane"), str(instance)],
                            env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def take_off(p, alt):
    t0 = time.time()
    home_amsl = p.gpi.alt / 1000.0 - p.gpi.relative_alt / 1000.0
    while time.time() - t0 < 120 and not p.armed():
        p.command(mav.MAV_CMD_NAV_TAKEOFF, -1, 0, 0, float("nan"), float("nan"), float("nan"),
                  home_amsl + alt)
        p.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        p.pump(3, p.armed)
    if not p.armed():
        raise RuntimeError("PX4 did not arm")
    t0 = time.time()
    while time.time() - t0 < 240:
        p.pump(2)
        if p.rel_alt() > 0.9 * alt and p.mode() == "AUTO.LOITER":
            return
    raise RuntimeError(f"no loiter at {alt} m (alt {p.rel_alt():.1f}, mode {p.mode()})")


def probe(p, nzs, seconds):
    home = p.gpi
    state = {"nz": 0.0}

    def sp():
        g = p.gpi
        vn, ve = g.vx / 100.0, g.vy / 100.0
        v = max(math.hypot(vn, ve), 1.0)
        a = G0 * state["nz"]
        # position + velocity + acceleration used; yaw, yaw rate ignored (1024 | 2048)
        p.m.mav.set_position_target_global_int_send(
            0, p.hb.get_srcSystem(), 1, mav.MAV_FRAME_GLOBAL_INT, 1024 | 2048, g.lat, g.lon,
            state["alt"], vn, ve, 0.0, -a * ve / v, a * vn / v, 0.0, 0.0, 0.0)

    state["alt"] = p.gpi.alt / 1000.0
    p.stream = sp
    p.pump(1.5)
    r = p.set_mode(6)
    print(f"OFFBOARD ack {r} mode {p.mode()}", flush=True)
    out = []
    for nz in nzs:
        state["nz"] = nz
        p.pump(4)  # settle
        yaws, rolls, speeds, vs = [], [], [], []
        t_end = time.time() + seconds
        last = None
        while time.time() < t_end:
            p.pump(0.2)
            g = p.gpi
            crs = math.atan2(g.vy, g.vx)
            if last is not None:
                d = (crs - last[1] + math.pi) % (2 * math.pi) - math.pi
                yaws.append(d / max(time.time() - last[0], 1e-3))
            last = (time.time(), crs)
            rolls.append(math.degrees(p.att.roll))
            vs.append(math.hypot(g.vx, g.vy) / 100.0)
            if p.hud:
                speeds.append(p.hud.airspeed)
        v = sum(vs) / len(vs)
        flown = math.degrees(sum(yaws) / max(len(yaws), 1))
        cmd = math.degrees(G0 * nz / v)
        roll = sum(rolls) / len(rolls)
        asp = sum(speeds) / max(len(speeds), 1)
        line = (f"probe nz {nz:+.2f} cmd_rate {cmd:+.2f} deg/s flown {flown:+.2f} deg/s "
                f"roll {roll:+.1f} deg (atan {math.degrees(math.atan(nz)):+.1f}) "
                f"groundspeed {v:.1f} airspeed {asp:.1f} alt {p.rel_alt():.1f} mode {p.mode()}")
        print(line, flush=True)
        out.append(line)
    p.stream = None
    p.set_mode(4, 3)
    p.pump(3)
    del home
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--px4-home", default=os.environ.get("PX4_HOME", os.path.expanduser("~/px4")))
    ap.add_argument("--instance", type=int, default=0)
    ap.add_argument("--alt", type=float, default=100.0)
    ap.add_argument("--airspeed", type=float, default=0.0,
                    help="FW_AIRSPD_TRIM (and FW_AIRSPD_MAX >= it + 5); 0 = PX4's")
    ap.add_argument("--param", action="append", default=[], help="NAME=VALUE, set before take-off")
    ap.add_argument("--probe", default="")
    ap.add_argument("--probe-s", type=float, default=15.0)
    ap.add_argument("--hold", action="store_true")
    ap.add_argument("--ready-file", default="")
    a = ap.parse_args()
    run_dir = tempfile.mkdtemp(prefix="px4run_")
    proc = start_px4(a.px4_home, a.instance, run_dir)
    print(f"PX4_PID={proc.pid} log {run_dir}/px4.log", flush=True)

    def stop(*_):
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(10)
        except Exception:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except Exception:
                pass
        shutil.rmtree(run_dir, ignore_errors=True)

    signal.signal(signal.SIGTERM, lambda *_: (stop(), sys.exit(0)))
    try:
        p = Px4(f"udpin:0.0.0.0:{14550 + a.instance}")
        if not p.pump(90, lambda: p.hb is not None and p.gpi is not None):
            raise RuntimeError("no PX4 HEARTBEAT / GLOBAL_POSITION_INT on 14550")
        p.pump(5)
        params = [kv.split("=", 1) for kv in a.param]
        if a.airspeed > 0:
            params = [("FW_AIRSPD_MAX", a.airspeed + 6), ("FW_AIRSPD_TRIM", a.airspeed)] + params
        for name, value in params:
            p.set_param(name, float(value))
        p.pump(15)  # EKF and TECS settle (home at 0 m AMSL)
        take_off(p, a.alt)
        print(f"READY alt {p.rel_alt():.1f} m mode {p.mode()}", flush=True)
        if a.ready_file:
            open(a.ready_file, "w").write("ready\n")
        if a.probe:
            probe(p, [float(x) for x in a.probe.split(",")], a.probe_s)
        while a.hold:
            p.pump(1)
    finally:
        stop()


if __name__ == "__main__":
    main()
