"""A minimal event-driven mocap → MAVLink bridge, as a lab's Python glue is: one velocity
setpoint per mocap datagram (a P controller on the drone's fieldpilot-json pose), sent with
pymavlink. The baseline of benches/reaction.rs.

    python bridge.py LISTEN_HOST:PORT VEHICLE_HOST:PORT
"""

import json
import os
import socket
import sys
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

listen, vehicle = sys.argv[1], sys.argv[2]
host, port = listen.rsplit(":", 1)
link = mavutil.mavlink_connection("udpout:" + vehicle, source_system=255, source_component=190)
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.bind((host, int(port)))
print("ready", flush=True)
hover = (0.0, 0.0, -1.0)
gain = 1.0
while True:
    data, _ = sock.recvfrom(65536)
    body = json.loads(data)["bodies"][0]
    x, y, z = body["pos"]
    vx, vy, vz = (gain * (h - p) for h, p in zip(hover, (x, y, z)))
    link.mav.set_position_target_local_ned_send(
        int(time.monotonic() * 1000) & 0xFFFFFFFF, 1, 1, 1, 0x05C7,
        0.0, 0.0, 0.0, vx, vy, vz, 0.0, 0.0, 0.0, 0.0, 0.0,
    )
