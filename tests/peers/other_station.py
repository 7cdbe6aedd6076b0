"""Another ground station on the same vehicle (a QGroundControl, a MAVROS), for tests/vehicle_peer.rs.

pymavlink on `udpin:LISTEN` (a router's output, e.g. `MAVProxy --out`), as system 254 /
component 190. Once it hears the vehicle's heartbeat it sends, every `--period-ms`, a
COMMAND_LONG the vehicle refuses: MAV_CMD_DO_SET_MODE to a main mode that does not exist (PX4's
Commander answers UNSUPPORTED, ArduCopter's mode table too). It counts the acks it gets and to
whom they are addressed. Prints {"ready": true}, then on standard input's end one summary line.

    python other_station.py --listen 127.0.0.1:PORT [--period-ms 5]
"""

import argparse
import json
import sys
import threading
import time

from pymavlink import mavutil

SYSTEM, COMPONENT = 254, 190


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--listen", required=True)
    p.add_argument("--period-ms", type=float, default=5.0)
    args = p.parse_args()
    conn = mavutil.mavlink_connection(
        "udpin:" + args.listen, source_system=SYSTEM, source_component=COMPONENT
    )
    mav = mavutil.mavlink
    done = threading.Event()

    def wait_stdin():
        sys.stdin.read()
        done.set()

    threading.Thread(target=wait_stdin, daemon=True).start()
    print(json.dumps({"ready": True}), flush=True)
    s = {"sent": 0, "acks_to_us": 0, "acks_to_others": 0, "refused": 0, "vehicle": None}
    period = args.period_ms * 1e-3
    next_send = 0.0
    while not done.is_set():
        m = conn.recv_match(blocking=True, timeout=period / 2)
        if m is not None:
            kind = m.get_type()
            if kind == "HEARTBEAT" and m.autopilot != mav.MAV_AUTOPILOT_INVALID:
                s["vehicle"] = m.get_srcSystem()
            elif kind == "COMMAND_ACK":
                if (m.target_system, m.target_component) == (SYSTEM, COMPONENT):
                    s["acks_to_us"] += 1
                    s["refused"] += m.result != mav.MAV_RESULT_ACCEPTED
                else:
                    s["acks_to_others"] += 1
        now = time.monotonic()
        if s["vehicle"] is not None and now >= next_send:
            next_send = now + period
            # param1: custom mode enabled; param2: a main mode neither firmware has.
            conn.mav.command_long_send(
                s["vehicle"], 1, mav.MAV_CMD_DO_SET_MODE, 0,
                mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 99, 0, 0, 0, 0, 0)
            s["sent"] += 1
    print(json.dumps({"summary": s}), flush=True)


if __name__ == "__main__":
    main()
