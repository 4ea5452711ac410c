#!/usr/bin/env python3
"""Asks a PX4 vehicle, item by item, what the companion relies on, and writes the answers as
CSV (issue 38: real PX4 SITL and skydrop-sitl's PX4 personality side by side, EXPERIMENTS.md
section 11).

  .venv/bin/python scripts/px4_compare.py --real [--speed 4] --out docs/results/px4/compare-real.csv
  .venv/bin/python scripts/px4_compare.py --sitl [--skydrop-sitl target/release/skydrop-sitl] \\
      --out docs/results/px4/compare-sitl.csv
  .venv/bin/python scripts/px4_compare.py --table A.csv B.csv   # the markdown table

--real starts PX4 SIH (scripts/px4_rig.py: home at 0 m AMSL, FW_AIRSPD_TRIM 20, SIH_T_MAX
15), flies it to a loiter at 100 m and asks on its onboard link (udp 14540); --sitl starts
`skydrop-sitl --personality px4 --preset small --speedup 4` on a free TCP port. The items: the
HEARTBEAT in Hold, TIMESYNC, WIND_COV and WIND stream requests, an integer parameter's encoding,
COM_OF_LOSS_T, OFFBOARD without and with a setpoint stream, the side and rate of a path
setpoint's turn, the offboard-loss failsafe, the gripper's acks, MAVFTP, SET_MODE, a mode that
needs RC.
"""
import argparse
import csv
import math
import os
import socket
import struct
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("MAVLINK20", "1")
HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import px4_rig  # noqa: E402
from pymavlink import mavutil  # noqa: E402

mav = mavutil.mavlink
G0 = 9.80665
OFFBOARD = 6 << 16
HOLD = (4 << 16) | (3 << 24)
RESULT = {v: k.removeprefix("MAV_RESULT_") for k, v in vars(mav).items()
          if k.startswith("MAV_RESULT_") and isinstance(v, int)}


class Probe:
    def __init__(self, url):
        self.m = mavutil.mavlink_connection(url, source_system=245, source_component=191)
        self.last = {}
        self.acks = []
        self.texts = []
        self.stream = None
        self.t_hb = 0.0

    def pump(self, seconds, until=None):
        end = time.time() + seconds
        t_sp = 0.0
        while time.time() < end:
            now = time.time()
            if now - self.t_hb > 1.0:
                self.m.mav.heartbeat_send(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                          0, 0, 0)
                self.t_hb = now
            if self.stream and now - t_sp >= 0.05:
                self.stream()
                t_sp = now
            msg = self.m.recv_match(blocking=True, timeout=0.02)
            if msg is not None:
                t = msg.get_type()
                if t == "HEARTBEAT" and msg.autopilot != mav.MAV_AUTOPILOT_PX4:
                    continue
                self.last[t] = (time.time(), msg)
                if t == "COMMAND_ACK":
                    self.acks.append((time.time(), msg))
                elif t == "STATUSTEXT":
                    self.texts.append(msg.text)
            if until is not None and until():
                return True
        return until is not None and until()

    def get(self, t):
        return self.last.get(t, (0, None))[1]

    def command(self, cmd, p, wait=3.0):
        n = len(self.acks)
        self.m.mav.command_long_send(1, 1, cmd, 0, *(list(p) + [0] * (7 - len(p))))
        self.pump(wait, lambda: any(a.command == cmd for _, a in self.acks[n:]))
        got = [a for _, a in self.acks[n:] if a.command == cmd]
        return got[0].result if got else None

    def mode(self):
        hb = self.get("HEARTBEAT")
        return px4_rig.px4_mode(hb) if hb else None

    def path_sp(self, a_left):
        def send():
            g = self.get("GLOBAL_POSITION_INT")
            if g is None:
                return
            vn, ve = g.vx / 100.0, g.vy / 100.0
            v = max(math.hypot(vn, ve), 1.0)
            self.m.mav.set_position_target_global_int_send(
                0, 1, 1, mav.MAV_FRAME_GLOBAL_INT, 1024 | 2048, g.lat, g.lon, g.alt / 1000.0,
                vn, ve, 0.0, a_left * ve / v, -a_left * vn / v, 0.0, 0.0, 0.0)
        return send


def ask(p, rows, speed):
    def row(item, value):
        rows.append({"item": item, "value": value})
        print(f"{item}: {value}", flush=True)

    p.pump(3, lambda: p.get("HEARTBEAT") is not None and p.get("GLOBAL_POSITION_INT") is not None)
    hb = p.get("HEARTBEAT")
    row("HEARTBEAT in Hold", f"autopilot {hb.autopilot}, type {hb.type}, base_mode {hb.base_mode}, "
        f"custom_mode {hb.custom_mode} ({p.mode()})")
    ts1 = 123456789
    p.m.mav.timesync_send(0, ts1)
    ok = p.pump(3, lambda: p.get("TIMESYNC") is not None and p.get("TIMESYNC").ts1 == ts1
                and p.get("TIMESYNC").tc1 != 0)
    row("TIMESYNC", "answered, ts1 echoed" if ok else "no answer")
    r = p.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, [231, 200000])
    got = p.pump(3, lambda: p.get("WIND_COV") is not None)
    row("SET_MESSAGE_INTERVAL WIND_COV (231)", f"{RESULT.get(r, r)}, WIND_COV {'arrives' if got else 'absent'}")
    r = p.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, [168, 200000])
    got = p.pump(2, lambda: p.get("WIND") is not None)
    row("SET_MESSAGE_INTERVAL WIND (168)", f"{RESULT.get(r, r)}, WIND {'arrives' if got else 'absent'}")
    for name in ("MAV_SYS_ID", "SIM_DROP_PWM"):
        p.last.pop("PARAM_VALUE", None)
        p.m.mav.param_request_read_send(1, 1, name.encode(), -1)
        if p.pump(2, lambda: p.get("PARAM_VALUE") is not None and p.get("PARAM_VALUE").param_id == name):
            v = p.get("PARAM_VALUE")
            raw = struct.unpack("<i", struct.pack("<f", v.param_value))[0]
            row("integer parameter", f"{name}: type {v.param_type}, float field {v.param_value:.3g}, "
                f"its bytes as int32 {raw}")
            break
    p.last.pop("PARAM_VALUE", None)
    p.m.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
    p.pump(2, lambda: p.get("PARAM_VALUE") is not None)
    v = p.get("PARAM_VALUE")
    row("COM_OF_LOSS_T", f"{v.param_value:.2f} s" if v else "absent")
    r = p.command(mav.MAV_CMD_DO_SET_MODE, [1, 3, 0])
    p.pump(1)
    row("DO_SET_MODE POSCTL (no RC)", f"{RESULT.get(r, r)}, mode {p.mode()}")
    p.command(mav.MAV_CMD_DO_SET_MODE, [1, 4, 3])
    r = p.command(mav.MAV_CMD_DO_SET_MODE, [1, 6, 0])
    p.pump(1)
    row("DO_SET_MODE OFFBOARD, no setpoint stream", f"{RESULT.get(r, r)}, mode {p.mode()}")
    p.stream = p.path_sp(0.0)
    p.pump(1.0)
    r = p.command(mav.MAV_CMD_DO_SET_MODE, [1, 6, 0])
    p.pump(1, lambda: p.mode() == "OFFBOARD")
    row("DO_SET_MODE OFFBOARD, path setpoints at 20 Hz", f"{RESULT.get(r, r)}, mode {p.mode()}")
    # Acceleration g * 0.3 to the LEFT of the velocity, 8 s of vehicle time.
    p.stream = p.path_sp(G0 * 0.3)
    p.pump(3 / speed)
    rates, speeds, last = [], [], None
    end = time.time() + 8 / speed
    while time.time() < end:
        p.pump(0.25 / speed)
        g = p.get("GLOBAL_POSITION_INT")
        c = math.atan2(g.vy, g.vx)
        if last is not None and g.time_boot_ms > last[0]:
            d = (c - last[1] + math.pi) % (2 * math.pi) - math.pi
            rates.append(d / ((g.time_boot_ms - last[0]) / 1000.0))
        last = (g.time_boot_ms, c)
        speeds.append(math.hypot(g.vx, g.vy) / 100.0)
    flown = sum(rates) / len(rates)
    want = G0 * 0.3 / (sum(speeds) / len(speeds))
    row("path setpoint, acceleration g*0.3 to the left", f"turns {'right' if flown > 0 else 'left'}, "
        f"{math.degrees(abs(flown)):.1f} deg/s = {abs(flown) / want:.2f} x g*0.3/V")
    p.stream = None
    t0 = p.get("HEARTBEAT") and time.time()
    n_texts = len(p.texts)
    p.pump(6 / speed + 2, lambda: p.mode() not in ("OFFBOARD", None))
    row("setpoints stop in OFFBOARD", f"after {(time.time() - t0) * speed:.1f} s of vehicle time: "
        f"{p.mode()}; text: {'; '.join(t for t in p.texts[n_texts:] if 'ffboard' in t or 'ailsafe' in t)[:80]}")
    n = len(p.acks)
    p.m.mav.command_long_send(1, 1, mav.MAV_CMD_DO_GRIPPER, 0, 1, mav.GRIPPER_ACTION_RELEASE, 0, 0, 0, 0, 0)
    p.pump(3, lambda: len([a for _, a in p.acks[n:] if a.command == mav.MAV_CMD_DO_GRIPPER]) >= 2)
    acks = [(t, a.result) for t, a in p.acks[n:] if a.command == mav.MAV_CMD_DO_GRIPPER]
    row("MAV_CMD_DO_GRIPPER release", ", then ".join(
        f"{RESULT.get(r, r)}" + (f" (+{(t - acks[0][0]) * speed:.1f} s)" if i else "")
        for i, (t, r) in enumerate(acks)) or "no ack")
    # MAVFTP: a directory listing of "/" (opcode 3, session 0, size 1, offset 0).
    payload = bytearray(251)
    struct.pack_into("<HBBBBBBI", payload, 0, 1, 0, 3, 1, 0, 0, 0, 0)
    payload[12] = ord("/")
    p.last.pop("FILE_TRANSFER_PROTOCOL", None)
    p.m.mav.file_transfer_protocol_send(0, 1, 1, payload)
    got = p.pump(2, lambda: p.get("FILE_TRANSFER_PROTOCOL") is not None)
    ftp = "no answer"
    if got:
        pl = bytes(p.get("FILE_TRANSFER_PROTOCOL").payload)
        ftp = {128: "ACK", 129: "NAK"}.get(pl[3], f"opcode {pl[3]}")
        if pl[3] == 129:
            ftp += f" (error {pl[12]})"
    row("MAVFTP list /", ftp)
    p.m.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, (4 << 16) | (5 << 24))
    p.pump(2, lambda: p.mode() == "AUTO.RTL")
    row("SET_MODE message AUTO.RTL", f"mode {p.mode()}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--real", action="store_true")
    ap.add_argument("--sitl", action="store_true")
    ap.add_argument("--speed", type=float, default=4.0)
    ap.add_argument("--px4-home", default=os.environ.get("PX4_HOME", os.path.expanduser("~/px4")))
    ap.add_argument("--skydrop-sitl", default="target/release/skydrop-sitl")
    ap.add_argument("--out", default="")
    ap.add_argument("--table", nargs=2, metavar=("REAL", "SITL"))
    a = ap.parse_args()
    if a.table:
        real = {r["item"]: r["value"] for r in csv.DictReader(open(a.table[0]))}
        sitl = {r["item"]: r["value"] for r in csv.DictReader(open(a.table[1]))}
        print("| item | PX4 main @ 02e73e3b (SIH) | skydrop-sitl --personality px4 |")
        print("|---|---|---|")
        for k in real:
            print(f"| {k} | {real[k]} | {sitl.get(k, '')} |")
        return
    rows = []
    procs = []
    try:
        if a.real:
            os.environ["PX4_SIM_SPEED_FACTOR"] = str(a.speed)
            run_dir = tempfile.mkdtemp(prefix="px4run_")
            procs.append(px4_rig.start_px4(a.px4_home, 0, run_dir))
            gcs = px4_rig.Px4("udpin:0.0.0.0:14550")
            if not gcs.pump(90, lambda: gcs.hb is not None and gcs.gpi is not None):
                raise RuntimeError("no PX4")
            gcs.pump(5 / a.speed)
            for name, value in [("FW_AIRSPD_MAX", 26), ("FW_AIRSPD_TRIM", 20), ("SIH_T_MAX", 15)]:
                gcs.set_param(name, value)
            gcs.pump(15 / a.speed)
            px4_rig.take_off(gcs, 100.0)
            gcs.pump(5 / a.speed)
            p = Probe("udpin:0.0.0.0:14540")
        else:
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
            s.close()
            procs.append(subprocess.Popen(
                [a.skydrop_sitl, "--preset", "small", "--seed", "5", "--personality", "px4",
                 "--speedup", str(a.speed), "--tcp", f"127.0.0.1:{port}", "--out",
                 "udp:127.0.0.1:9"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                start_new_session=True))
            time.sleep(1.0)
            p = Probe(f"tcp:127.0.0.1:{port}")
        ask(p, rows, a.speed)
    finally:
        for pr in procs:
            try:
                os.killpg(pr.pid, 15)
            except Exception:
                pass
    if a.out:
        os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
        with open(a.out, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=["item", "value"])
            w.writeheader()
            w.writerows(rows)


if __name__ == "__main__":
    main()
