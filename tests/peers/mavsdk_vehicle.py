"""The vehicle's side of TIMESYNC by MAVSDK (its C++ core, through the `mavsdk` Python binding).

Run by tests/vehicle_peer.rs: a MAVSDK instance configured as an autopilot (system 1, component 1,
heartbeats as MAVSDK's autopilot sends them) reaches the daemon's link, waits for the ground
station it finds there, and turns on MAVSDK's own time synchronisation with it
(`System.enable_timesync`, MAVSDK's `Timesync`: it asks every 5 s with `tc1 = 0`, takes an
answer whose round trip is under 10 ms as the offset to the other side's clock and shifts its
own clock by it, and answers the other side's questions with that clock only once it has). So
the daemon's `link.clock_offset_s` is set only if MAVSDK took the daemon's answers, and is near 0
only if both sides read TIMESYNC's units and fields alike.

It prints one JSON line when ready, one when it finds the ground station, and, when its standard
input closes, a summary of the TIMESYNC and vision messages the ground station sent it.

    python mavsdk_vehicle.py --gcs 127.0.0.1:PORT
"""

import argparse
import json
import sys
import threading
import time

from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.mavlink_direct import MavlinkDirect


def say(**kw):
    print(json.dumps(kw), flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--gcs", required=True, help="the daemon's link address, HOST:PORT")
    args = ap.parse_args()
    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.AUTOPILOT))
    result = mavsdk.add_any_connection(f"udpout://{args.gcs}")
    if int(result) != 0:
        say(error=f"connection: {result}")
        sys.exit(1)
    say(ready=True, mavsdk=mavsdk.version())
    end = time.monotonic() + 20
    gcs = None
    while gcs is None and time.monotonic() < end:
        gcs = next(iter(mavsdk.get_systems()), None)
        time.sleep(0.05)
    if gcs is None:
        say(error="no ground station within 20 s")
        sys.exit(1)
    gcs.enable_timesync()
    say(ground_station=gcs.get_system_id())

    seen = {"requests": 0, "answers": 0, "vision": 0, "bad": 0}
    lock = threading.Lock()

    def on_timesync(m, _):
        try:
            f = json.loads(m.fields_json)
        except ValueError:
            with lock:
                seen["bad"] += 1
            return
        with lock:
            seen["requests" if int(f.get("tc1", -1)) == 0 else "answers"] += 1

    def on_vision(_m, _):
        with lock:
            seen["vision"] += 1

    direct = MavlinkDirect(gcs)
    direct.subscribe_message("TIMESYNC", on_timesync)
    direct.subscribe_message("VISION_POSITION_ESTIMATE", on_vision)
    sys.stdin.read()
    with lock:
        say(summary=dict(seen, connected=gcs.is_connected()))


if __name__ == "__main__":
    main()
