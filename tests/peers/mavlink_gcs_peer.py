#!/usr/bin/env python3
"""pymavlink GCS peer for cavepi-mavlink: pymavlink flies our ArduSub emulator (SubEmulator).

Connects with mavutil.mavlink_connection('udpout:HOST:PORT', source_system=255) (the emulator
answers the last peer it heard from, as ArduSub SITL does), sends GCS heartbeats at 1 Hz
throughout, waits for the vehicle heartbeat, resolves mode names with pymavlink's own ArduSub
mapping (master.mode_mapping(), i.e. mavutil.mode_mapping_sub), sets ALT_HOLD with
master.set_mode() (COMMAND_LONG MAV_CMD_DO_SET_MODE) and MANUAL with SET_MODE (the BlueROV2
examples' way), arms with arducopter_arm(), switches the lights on (DO_SET_SERVO 9 and 10 at
1900), sends MANUAL_CONTROL at 20 Hz for FLY_S seconds (z=Z, r=R), then stops sending
MANUAL_CONTROL and waits for the pilot-input failsafe to disarm. Prints one JSON object:

    {"heartbeat": {...}, "mode_mapping": {name: number}, "wire_protocol": "2.0",
     "acks": [{"command": int, "result": int}], "mode_after_alt_hold": str, "mode_after_manual": str,
     "armed_after_arm": bool, "depth_start_m": float, "depth_end_m": float,
     "yaw_start_rad": float, "yaw_end_rad": float, "manual_sent": int,
     "disarmed_after_s": float | null, "attitude_hz": float}

Depth uses the CavePI autopilot's formula 100 * (press_abs - 1021.5) / (1000 * 9.81).
Exit 0 on success, 1 when a step timed out (the JSON says which in "error"), 3 when pymavlink is
not importable. Driven by crates/cavepi-mavlink/tests/pymavlink_gcs.rs.
"""
import argparse
import json
import sys
import time


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--fly-s", type=float, default=1.5)
    ap.add_argument("--z", type=int, default=200)
    ap.add_argument("--r", type=int, default=500)
    ap.add_argument("--failsafe-wait-s", type=float, default=6.0)
    args = ap.parse_args()
    try:
        from pymavlink import mavutil
    except ImportError as e:
        print(json.dumps({"error": f"pymavlink not importable: {e}"}))
        return 3
    mavlink = mavutil.mavlink
    out = {"acks": [], "error": None}
    m = mavutil.mavlink_connection(f"udpout:{args.host}:{args.port}", source_system=255, source_component=190)
    state = {"next_hb": 0.0, "depth": None, "yaw": None, "armed": None, "mode": None, "att": []}

    def gcs_heartbeat():
        now = time.monotonic()
        if now >= state["next_hb"]:
            m.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            state["next_hb"] = now + 1.0

    def pump(seconds, until=None):
        """Receive for up to `seconds`, keeping our heartbeat going; stop early when until() holds."""
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            gcs_heartbeat()
            msg = m.recv_match(blocking=True, timeout=0.01)
            if msg is not None:
                t = msg.get_type()
                if t == "HEARTBEAT" and msg.get_srcSystem() == m.target_system:
                    state["armed"] = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                    state["mode"] = mavutil.mode_string_v10(msg)
                elif t == "SCALED_PRESSURE2":
                    state["depth"] = 100.0 * (msg.press_abs - 1021.5) / (1000.0 * 9.81)
                elif t == "ATTITUDE":
                    state["yaw"] = msg.yaw
                    state["att"].append(time.monotonic())
                elif t == "COMMAND_ACK":
                    out["acks"].append({"command": msg.command, "result": msg.result})
            if until is not None and until():
                return True
        return until is None

    # Our datagrams teach the emulator where to send; then its heartbeat tells us who it is.
    hb = None
    t0 = time.monotonic()
    while hb is None and time.monotonic() - t0 < 5.0:
        gcs_heartbeat()
        hb = m.wait_heartbeat(timeout=0.2)
        if hb is None:
            state["next_hb"] = 0.0
    if hb is None:
        out["error"] = "no heartbeat"
        print(json.dumps(out))
        return 1
    out["heartbeat"] = {
        "type": hb.type,
        "autopilot": hb.autopilot,
        "sysid": hb.get_srcSystem(),
        "compid": hb.get_srcComponent(),
        "custom_mode": hb.custom_mode,
        "is_submarine": hb.type == mavlink.MAV_TYPE_SUBMARINE,
    }
    mapping = m.mode_mapping()
    out["mode_mapping"] = dict(mapping) if mapping else None
    out["wire_protocol"] = m.WIRE_PROTOCOL_VERSION

    def step(name, fn, until, seconds=3.0):
        fn()
        if not pump(seconds, until):
            out["error"] = out["error"] or f"timeout: {name}"

    def acked(n):
        return lambda: len(out["acks"]) >= n

    step("ALT_HOLD", lambda: m.set_mode(mapping["ALT_HOLD"]), lambda: state["mode"] == "ALT_HOLD")
    out["mode_after_alt_hold"] = state["mode"]
    out["setup_s"] = time.monotonic() - t0
    step(
        "MANUAL",
        lambda: m.mav.set_mode_send(m.target_system, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mapping["MANUAL"]),
        acked(2),
    )
    step("arm", m.arducopter_arm, acked(3))
    for servo in (9, 10):
        m.mav.command_long_send(
            m.target_system, m.target_component, mavlink.MAV_CMD_DO_SET_SERVO, 0, servo, 1900, 0, 0, 0, 0, 0
        )
    pump(0.2, lambda: state["depth"] is not None and state["yaw"] is not None)
    out["depth_start_m"], out["yaw_start_rad"] = state["depth"], state["yaw"]

    # Fly: MANUAL_CONTROL at 20 Hz.
    sent = 0
    state["att"] = []
    t_fly = time.monotonic()
    next_mc = t_fly
    while time.monotonic() - t_fly < args.fly_s:
        now = time.monotonic()
        if now >= next_mc:
            m.mav.manual_control_send(m.target_system, 0, 0, args.z, args.r, 0)
            sent += 1
            next_mc += 0.05
        pump(0.005)
    last_mc = time.monotonic()
    pump(0.15)
    # Heartbeats came during the flight: they must show MANUAL and armed.
    out["mode_after_manual"] = state["mode"]
    out["armed_after_arm"] = state["armed"]
    out["manual_sent"] = sent
    out["depth_end_m"], out["yaw_end_rad"] = state["depth"], state["yaw"]
    att = state["att"]
    out["attitude_hz"] = (len(att) - 1) / (att[-1] - att[0]) if len(att) > 1 else 0.0

    # Stop the sticks (heartbeats go on): the pilot-input failsafe must disarm.
    ok = pump(args.failsafe_wait_s, lambda: state["armed"] is False)
    out["disarmed_after_s"] = time.monotonic() - last_mc if ok else None
    if not ok:
        out["error"] = out["error"] or "timeout: failsafe disarm"
    print(json.dumps(out))
    return 0 if out["error"] is None else 1


if __name__ == "__main__":
    sys.exit(main())
