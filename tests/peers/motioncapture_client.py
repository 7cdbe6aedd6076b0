"""Reads the mock rig with libmotioncapture (PyPI `motioncapture`, Crazyswarm2's mocap reader),
a NatNet client this project did not write: it asks the command port for SERVERINFO and MODELDEF,
then reads multicast frames on the data port it was told. Prints one JSON object with the bodies
of the last of `frames` frames, in the rig's own axes.

usage: motioncapture_client.py HOST:COMMAND_PORT INTERFACE_IP [FRAMES]"""
import json
import sys

import motioncapture

host, port = sys.argv[1].rsplit(":", 1)
interface = sys.argv[2]
want = int(sys.argv[3]) if len(sys.argv) > 3 else 60
mc = motioncapture.connect(
    "optitrack", {"hostname": host, "interface_ip": interface, "port_command": port}
)
bodies = {}
for _ in range(want):
    mc.waitForNextFrame()
    bodies = {
        name: {
            "pos": [float(x) for x in rb.position],
            "quat_wxyz": [rb.rotation.w, rb.rotation.x, rb.rotation.y, rb.rotation.z],
        }
        for name, rb in mc.rigidBodies.items()
    }
print(json.dumps({"frames": want, "bodies": bodies}))
