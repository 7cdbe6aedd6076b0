"""A ground station flight with MAVSDK (the C++ library, through its `mavsdk` Python binding).

Run by tests/gcs.rs against the mock vehicle: discover it, wait until it reports ready, arm, take
off to 1 m, fly north at 0.5 m/s for 2 s in offboard (PX4) / guided (ArduPilot) velocity
control, stop offboard, land and wait for the disarm. Every step has a deadline; each prints one
JSON line the Rust test reads. Exit status 0 only if every step happened.

    python mavsdk_flight.py udpout://127.0.0.1:PORT
"""

import json
import sys
import time

from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.offboard import Offboard, VelocityNedYaw
from mavsdk.plugins.telemetry import LandedState, Telemetry


def say(step, **kw):
    print(json.dumps({"step": step, **kw}), flush=True)


def wait_for(what, cond, timeout_s):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = cond()
        if value:
            return value
        time.sleep(0.05)
    say("timeout", waiting_for=what)
    sys.exit(1)


def main(url):
    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    say("version", mavsdk=mavsdk.version())
    result = mavsdk.add_any_connection(url)
    if int(result) != 0:
        say("connect_failed", result=str(result))
        sys.exit(1)
    system = mavsdk.first_autopilot(15.0)
    if system is None:
        say("timeout", waiting_for="an autopilot")
        sys.exit(1)
    say("discovered", system_id=system.get_system_id(), autopilot=str(system.autopilot_type()))
    telemetry, action, offboard = Telemetry(system), Action(system), Offboard(system)

    health = wait_for("ready to arm", lambda: (lambda h: h if h.is_armable and h.is_local_position_ok else None)(telemetry.health()), 15)
    say("ready", local_position_ok=health.is_local_position_ok, armable=health.is_armable)

    action.set_takeoff_altitude(1.0)
    action.arm()
    wait_for("armed", telemetry.armed, 5)
    say("armed")

    action.takeoff()
    wait_for("1 m altitude", lambda: -telemetry.position_velocity_ned().position.down_m > 0.9, 20)
    say("took_off", altitude_m=-telemetry.position_velocity_ned().position.down_m)

    offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
    offboard.start()
    start = telemetry.position_velocity_ned().position
    offboard.set_velocity_ned(VelocityNedYaw(0.5, 0.0, 0.0, 0.0))
    time.sleep(2.0)  # the command: 0.5 m/s north for 2 s
    offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
    end = telemetry.position_velocity_ned().position
    say("flew_north", north_m=end.north_m - start.north_m, east_m=end.east_m - start.east_m)
    offboard.stop()
    say("offboard_stopped")

    action.land()
    wait_for("landed and disarmed", lambda: not telemetry.armed() and telemetry.landed_state() == LandedState.ON_GROUND, 30)
    say("landed", altitude_m=-telemetry.position_velocity_ned().position.down_m)
    say("done")


if __name__ == "__main__":
    main(sys.argv[1])
