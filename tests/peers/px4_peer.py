#!/usr/bin/env python3
"""A real MAVLink peer for `skydrop-sitl --personality px4`: what a MAVSDK / QGroundControl
user does against PX4 SITL, done with pymavlink.

    px4_peer.py tcp:127.0.0.1:5760

HEARTBEAT (autopilot PX4, AUTO.LOITER), pymavlink's set_mode('OFFBOARD') refused without a
setpoint stream (TEMPORARILY_REJECTED) and accepted with one, the offboard-loss failsafe to
AUTO.RTL, WIND_COV on request (and WIND refused), an integer parameter as its raw bytes,
the full parameter download, MAV_CMD_DO_GRIPPER answered IN_PROGRESS then ACCEPTED.
Exits 0 on success; otherwise prints what failed and exits 1.
"""
import os
import struct
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
os.environ.setdefault("MAVLINK_DIALECT", "ardupilotmega")

from pymavlink import mavutil  # noqa: E402

mav = mavutil.mavlink
OFFBOARD = 6 << 16
HOLD = (4 << 16) | (3 << 24)
RTL = (4 << 16) | (5 << 24)


def fail(msg):
    print(f"px4_peer: FAIL: {msg}", file=sys.stderr)
    sys.exit(1)


def recv(m, types, timeout=5.0, cond=None, stream=None):
    end = time.time() + timeout
    last = 0.0
    while time.time() < end:
        if stream is not None and time.time() - last >= 0.1:
            stream()
            last = time.time()
        r = m.recv_match(type=types, blocking=True, timeout=0.05)
        if r is not None and (cond is None or cond(r)):
            return r
    return None


def ack_of(m, cmd, timeout=5.0, stream=None):
    return recv(m, "COMMAND_ACK", timeout, cond=lambda r: r.command == cmd, stream=stream)


def main():
    url = sys.argv[1] if len(sys.argv) > 1 else "tcp:127.0.0.1:5760"
    m = mavutil.mavlink_connection(url, source_system=255, dialect="ardupilotmega")
    hb = m.wait_heartbeat(timeout=10)
    if hb is None:
        fail("no HEARTBEAT within 10 s")
    if hb.autopilot != mav.MAV_AUTOPILOT_PX4 or hb.type != mav.MAV_TYPE_FIXED_WING:
        fail(f"not a PX4 fixed-wing heartbeat: type {hb.type} autopilot {hb.autopilot}")
    if hb.custom_mode != HOLD or m.flightmode != "LOITER":
        fail(f"expected AUTO.LOITER, got custom_mode {hb.custom_mode} ({m.flightmode})")

    # OFFBOARD without a setpoint stream: refused, as PX4's commander does.
    m.set_mode("OFFBOARD")
    a = ack_of(m, mav.MAV_CMD_DO_SET_MODE)
    if a is None or a.result != mav.MAV_RESULT_TEMPORARILY_REJECTED:
        fail(f"OFFBOARD without a stream: {a}")

    def setpoint():
        g = m.messages.get("GLOBAL_POSITION_INT")
        if g is None:
            return
        m.mav.set_position_target_global_int_send(
            0, m.target_system, m.target_component, mav.MAV_FRAME_GLOBAL_INT, 1024 | 2048,
            g.lat, g.lon, g.alt / 1000.0, g.vx / 100.0, g.vy / 100.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    if recv(m, "GLOBAL_POSITION_INT") is None:
        fail("no GLOBAL_POSITION_INT")
    recv(m, "NONE", timeout=0.5, stream=setpoint)
    m.set_mode("OFFBOARD")
    a = ack_of(m, mav.MAV_CMD_DO_SET_MODE, stream=setpoint)
    if a is None or a.result != mav.MAV_RESULT_ACCEPTED:
        fail(f"OFFBOARD with a stream: {a}")
    if recv(m, "HEARTBEAT", cond=lambda r: r.custom_mode == OFFBOARD, stream=setpoint) is None:
        fail("HEARTBEAT never showed OFFBOARD")
    # The stream stops: the failsafe returns (COM_OF_LOSS_T 1 s of vehicle time).
    if recv(m, "HEARTBEAT", timeout=8, cond=lambda r: r.custom_mode == RTL) is None:
        fail("no failsafe to AUTO.RTL after the setpoints stopped")

    # WIND_COV on request; PX4 has no WIND stream.
    m.mav.command_long_send(m.target_system, m.target_component, mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                            0, 231, 200000, 0, 0, 0, 0, 0)
    a = ack_of(m, mav.MAV_CMD_SET_MESSAGE_INTERVAL)
    if a is None or a.result != mav.MAV_RESULT_ACCEPTED:
        fail(f"SET_MESSAGE_INTERVAL WIND_COV: {a}")
    if recv(m, "WIND_COV", timeout=5) is None:
        fail("no WIND_COV after the request")
    m.mav.command_long_send(m.target_system, m.target_component, mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                            0, 168, 200000, 0, 0, 0, 0, 0)
    a = ack_of(m, mav.MAV_CMD_SET_MESSAGE_INTERVAL)
    if a is None or a.result == mav.MAV_RESULT_ACCEPTED:
        fail(f"SET_MESSAGE_INTERVAL WIND accepted on PX4: {a}")

    # An integer parameter's value is its raw bytes in the float.
    m.mav.param_request_read_send(m.target_system, m.target_component, b"SIM_DROP_PWM", -1)
    p = recv(m, "PARAM_VALUE", cond=lambda r: r.param_id == "SIM_DROP_PWM")
    if p is None:
        fail("no SIM_DROP_PWM")
    raw = struct.unpack("<i", struct.pack("<f", p.param_value))[0]
    if p.param_type == mav.MAV_PARAM_TYPE_REAL32 or raw != 1100:
        fail(f"SIM_DROP_PWM type {p.param_type} value {p.param_value} (bytes {raw}), want 1100")
    m.param_fetch_all()
    seen, count = {}, None
    end = time.time() + 10
    while time.time() < end and (count is None or len(seen) < count):
        q = recv(m, "PARAM_VALUE", timeout=2)
        if q is None:
            break
        count = q.param_count
        seen[q.param_index] = q.param_id
    if count is None or len(seen) != count or "COM_OF_LOSS_T" not in seen.values():
        fail(f"parameter download: {len(seen)} of {count}, COM_OF_LOSS_T present: "
             f"{'COM_OF_LOSS_T' in seen.values()}")

    # The payload deliverer: IN_PROGRESS at once, ACCEPTED after PD_GRIPPER_TO.
    m.mav.command_long_send(m.target_system, m.target_component, mav.MAV_CMD_DO_GRIPPER, 0,
                            1, mav.GRIPPER_ACTION_RELEASE, 0, 0, 0, 0, 0)
    a = ack_of(m, mav.MAV_CMD_DO_GRIPPER)
    if a is None or a.result != mav.MAV_RESULT_IN_PROGRESS:
        fail(f"gripper first ack: {a}")
    a = ack_of(m, mav.MAV_CMD_DO_GRIPPER, timeout=5)
    if a is None or a.result != mav.MAV_RESULT_ACCEPTED:
        fail(f"gripper final ack: {a}")
    print("px4_peer: OK")


if __name__ == "__main__":
    main()
