#!/usr/bin/env python3
"""pymavlink vehicle peer for cavepi-mavlink: pymavlink plays the Pixhawk for our Vehicle link.

Binds mavutil.mavlink_connection('udpin:HOST:0', source_system=1, source_component=1) and prints
{"port": N} on the first stdout line (--link tcp: 'tcpin:HOST:0', the same line; --link pty: a
pseudo-terminal in raw mode whose slave path it prints as {"path": "/dev/pts/N"}, standing in
for the Pixhawk's /dev/ttyACM0). Once the first datagram arrives it behaves like a minimal
ArduSub: HEARTBEAT (MAV_TYPE_SUBMARINE, MAV_AUTOPILOT_ARDUPILOTMEGA, base_mode with
CUSTOM_MODE_ENABLED and SAFETY_ARMED when armed, custom_mode) at 1 Hz, ATTITUDE and
SCALED_PRESSURE2 (PRESS hPa) at 10 Hz, SYS_STATUS at 1 Hz; it answers every COMMAND_LONG with
COMMAND_ACK ACCEPTED (and applies arm/disarm and DO_SET_MODE). It records what it receives
and, when it has been disarmed after having been armed (plus LINGER_S) or after DURATION_S,
prints one JSON object on the last stdout line:

    {"wire_protocol": str,
     "heartbeats": [{"t": s, "sysid": int, "compid": int, "type": int, "autopilot": int}],
     "manual_control": [{"t": s, "sysid": int, "target": int, "x": int, "y": int, "z": int, "r": int, "buttons": int}],
     "commands": [{"t": s, "sysid": int, "compid": int, "command": int, "params": [7 floats],
                   "confirmation": int, "target_system": int, "target_component": int}]}

Times are seconds since the first datagram. --hb-stop-s T stops the heartbeats (only) T s after
the first datagram, for the heartbeat-loss test. --ignore-commands N leaves the first N
COMMAND_LONG unanswered (retry test). Exit 0, or 3 when pymavlink is not importable.
Driven by crates/cavepi-mavlink/tests/pymavlink_vehicle.rs.
"""
import argparse
import json
import sys
import time


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--duration-s", type=float, default=8.0)
    ap.add_argument("--linger-s", type=float, default=0.3)
    ap.add_argument("--press", type=float, default=1070.55)
    ap.add_argument("--hb-stop-s", type=float, default=None)
    ap.add_argument("--ignore-commands", type=int, default=0)
    ap.add_argument("--link", choices=["udp", "tcp", "pty"], default="udp")
    args = ap.parse_args()
    try:
        from pymavlink import mavutil
    except ImportError as e:
        print(json.dumps({"error": f"pymavlink not importable: {e}"}))
        return 3
    mavlink = mavutil.mavlink
    if args.link == "udp":
        m = mavutil.mavlink_connection(f"udpin:{args.host}:0", source_system=1, source_component=1)
        print(json.dumps({"port": m.port.getsockname()[1]}), flush=True)
    elif args.link == "tcp":
        m = mavutil.mavlink_connection(f"tcpin:{args.host}:0", source_system=1, source_component=1)
        print(json.dumps({"port": m.listen.getsockname()[1]}), flush=True)
    else:
        import os
        import pty
        import tty

        class PtyMaster(mavutil.mavfile):
            """The master side of a pseudo-terminal as a pymavlink link (no pyserial needed)."""

            def recv(self, n=None):
                try:
                    return os.read(self.fd, n if n is not None else self.mav.bytes_needed())
                except (BlockingIOError, OSError):
                    return b""

            def write(self, buf):
                try:
                    os.write(self.fd, buf)
                except OSError:
                    pass

        master, slave = pty.openpty()
        tty.setraw(slave)  # no echo or line editing before the other side opens it
        os.set_blocking(master, False)
        m = PtyMaster(master, "pty", source_system=1, source_component=1)
        print(json.dumps({"path": os.ttyname(slave)}), flush=True)

    rec = {"heartbeats": [], "manual_control": [], "commands": []}
    armed, custom_mode, was_armed = False, 19, False
    ignore = args.ignore_commands
    t0 = None
    t_start = time.monotonic()
    next_hb = next_fast = next_slow = 0.0
    done_at = None
    while True:
        now = time.monotonic()
        if t0 is None and now - t_start > args.duration_s + 5.0:
            break
        if t0 is not None:
            t = now - t0
            if t > args.duration_s or (done_at is not None and now >= done_at):
                break
            if t >= next_hb and (args.hb_stop_s is None or t < args.hb_stop_s):
                base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
                m.mav.heartbeat_send(
                    mavlink.MAV_TYPE_SUBMARINE,
                    mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                    base,
                    custom_mode,
                    mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY,
                )
                next_hb = t + 1.0
            if t >= next_fast:
                ms = int(t * 1000)
                m.mav.attitude_send(ms, 0.01, -0.02, 1.25, 0.0, 0.0, 0.1)
                m.mav.scaled_pressure2_send(ms, args.press, 0.0, 1550)
                next_fast = t + 0.1
            if t >= next_slow:
                m.mav.sys_status_send(0, 0, 0, 0, 15800, 320, 76, 0, 0, 0, 0, 0, 0)
                next_slow = t + 1.0
        msg = m.recv_match(blocking=True, timeout=0.005)
        if msg is None or msg.get_type() == "BAD_DATA":
            continue
        if t0 is None:
            t0 = time.monotonic()
        t = time.monotonic() - t0
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            rec["heartbeats"].append(
                {"t": t, "sysid": msg.get_srcSystem(), "compid": msg.get_srcComponent(), "type": msg.type, "autopilot": msg.autopilot}
            )
        elif kind == "MANUAL_CONTROL":
            rec["manual_control"].append(
                {"t": t, "sysid": msg.get_srcSystem(), "target": msg.target, "x": msg.x, "y": msg.y, "z": msg.z, "r": msg.r, "buttons": msg.buttons}
            )
        elif kind == "COMMAND_LONG":
            params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
            rec["commands"].append(
                {
                    "t": t,
                    "sysid": msg.get_srcSystem(),
                    "compid": msg.get_srcComponent(),
                    "command": msg.command,
                    "params": params,
                    "confirmation": msg.confirmation,
                    "target_system": msg.target_system,
                    "target_component": msg.target_component,
                }
            )
            if ignore > 0:
                ignore -= 1
                continue
            if msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                armed = msg.param1 == 1.0
                was_armed = was_armed or armed
                if was_armed and not armed:
                    done_at = time.monotonic() + args.linger_s
            elif msg.command == mavlink.MAV_CMD_DO_SET_MODE:
                custom_mode = int(msg.param2)
            m.mav.command_ack_send(msg.command, mavlink.MAV_RESULT_ACCEPTED)
    rec["wire_protocol"] = m.WIRE_PROTOCOL_VERSION
    print(json.dumps(rec))
    return 0


if __name__ == "__main__":
    sys.exit(main())
