#!/usr/bin/env python3
"""A real MAVLink peer for skydrop-sitl: what MAVProxy / QGroundControl users do against
ArduPlane SITL, done with pymavlink.

    sitl_peer.py tcp:127.0.0.1:5760

wait_heartbeat, set_mode('GUIDED') by name (pymavlink's ArduPlane mode mapping), full
parameter download, mission download, fence download (mission_type 1), a fence upload and
its read-back. Exits 0 on success; otherwise prints what failed and exits 1.
"""
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
os.environ.setdefault("MAVLINK_DIALECT", "ardupilotmega")

from pymavlink import mavutil  # noqa: E402

FENCE = mavutil.mavlink.MAV_MISSION_TYPE_FENCE
MISSION = mavutil.mavlink.MAV_MISSION_TYPE_MISSION


def fail(msg):
    print(f"sitl_peer: FAIL: {msg}", file=sys.stderr)
    sys.exit(1)


def recv(m, types, timeout=5.0, cond=None):
    end = time.time() + timeout
    while time.time() < end:
        r = m.recv_match(type=types, blocking=True, timeout=max(0.05, end - time.time()))
        if r is not None and (cond is None or cond(r)):
            return r
    return None


def download(m, ty):
    m.mav.mission_request_list_send(m.target_system, m.target_component, mission_type=ty)
    c = recv(m, "MISSION_COUNT", cond=lambda r: r.mission_type == ty)
    if c is None:
        fail(f"no MISSION_COUNT for mission_type {ty}")
    items = []
    for seq in range(c.count):
        for _attempt in range(3):
            m.mav.mission_request_int_send(m.target_system, m.target_component, seq, mission_type=ty)
            it = recv(m, "MISSION_ITEM_INT", timeout=2, cond=lambda r: r.seq == seq and r.mission_type == ty)
            if it is not None:
                break
        else:
            fail(f"no MISSION_ITEM_INT {seq} of mission_type {ty}")
        items.append(it)
    m.mav.mission_ack_send(m.target_system, m.target_component, 0, mission_type=ty)
    return items


def main():
    url = sys.argv[1] if len(sys.argv) > 1 else "tcp:127.0.0.1:5760"
    m = mavutil.mavlink_connection(url, source_system=255, dialect="ardupilotmega")
    hb = m.wait_heartbeat(timeout=10)
    if hb is None:
        fail("no HEARTBEAT within 10 s")
    if hb.type != mavutil.mavlink.MAV_TYPE_FIXED_WING or hb.autopilot != mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        fail(f"not an ArduPlane heartbeat: type {hb.type} autopilot {hb.autopilot}")
    if m.flightmode != "LOITER":
        fail(f"expected to start in LOITER, got {m.flightmode}")
    if m.target_system != 1:
        fail(f"vehicle system id {m.target_system}, expected 1")

    m.set_mode("GUIDED")
    ack = recv(m, "COMMAND_ACK", cond=lambda r: r.command == mavutil.mavlink.MAV_CMD_DO_SET_MODE)
    if ack is None or ack.result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
        fail(f"set_mode('GUIDED') not accepted: {ack}")
    if recv(m, "HEARTBEAT", cond=lambda r: r.custom_mode == 15) is None or m.flightmode != "GUIDED":
        fail(f"HEARTBEAT never showed GUIDED (flightmode {m.flightmode})")

    # Full parameter download, as MAVProxy does at connect.
    m.param_fetch_all()
    seen = {}
    count = None
    end = time.time() + 10
    while time.time() < end and (count is None or len(seen) < count):
        p = recv(m, "PARAM_VALUE", timeout=2)
        if p is None:
            break
        count = p.param_count
        seen[p.param_index] = (p.param_id, p.param_value)
    if count is None or len(seen) != count:
        fail(f"parameter download incomplete: {len(seen)} of {count}")
    names = {n for n, _ in seen.values()}
    for want in ("ROLL_LIMIT_DEG", "GUID_TIMEOUT", "WP_LOITER_RAD", "SIM_WIND_N", "SIM_ETA_TURN"):
        if want not in names:
            fail(f"parameter {want} missing")

    mission = download(m, MISSION)
    if len(mission) < 2 or mission[1].command != mavutil.mavlink.MAV_CMD_NAV_WAYPOINT:
        fail(f"mission should be home + target NAV_WAYPOINT, got {[i.command for i in mission]}")

    fence = download(m, FENCE)
    if not fence or any(i.command != mavutil.mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION for i in fence):
        fail(f"fence should be circle exclusion zones, got {[i.command for i in fence]}")
    if any(i.frame != 0 or i.z != 0 or i.param1 <= 0 for i in fence):
        fail("fence items must have frame 0, z 0 and a radius in param1")

    # Upload a fence the way MAVProxy's fence module does, then read it back.
    home = mission[0]
    up = [(home.x + 20000, home.y, 150.0), (home.x - 30000, home.y + 10000, 222.5)]
    m.mav.mission_count_send(m.target_system, m.target_component, len(up), mission_type=FENCE)
    acked = False
    end = time.time() + 10
    while time.time() < end and not acked:
        r = recv(m, ["MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"], timeout=2)
        if r is None:
            continue
        if r.get_type() == "MISSION_ACK":
            if r.type != mavutil.mavlink.MAV_MISSION_ACCEPTED:
                fail(f"fence upload refused: {r}")
            acked = True
            continue
        x, y, rad = up[r.seq]
        m.mav.mission_item_int_send(
            m.target_system, m.target_component, r.seq, 0,
            mavutil.mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, 0, 1,
            rad, 0, 0, 0, x, y, 0, mission_type=FENCE)
    if not acked:
        fail("fence upload never acknowledged")
    back = download(m, FENCE)
    got = [(i.x, i.y, i.param1) for i in back]
    if got != up:
        fail(f"fence read-back differs: sent {up}, got {got}")
    print(f"sitl_peer: OK ({count} params, {len(mission)} mission items, {len(fence)} fence items, fence upload round-tripped)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
