"""Reads the mock rig with python_natnet (PyPI `natnet`), a NatNet client this project did not
write, in unicast: NAT_CONNECT to the command port, frames on the command socket, keep-alives.
Prints one JSON object: the NatNet version, the rigid-body names from MODELDEF and the bodies of
the last frame, in the rig's own axes.

usage: natnet_client.py HOST:COMMAND_PORT"""
import json
import sys
import time

from natnet import NatNetClient

host, port = sys.argv[1].rsplit(":", 1)
names = {}
frames = []
client = NatNetClient(
    server_ip_address=host,
    local_ip_address="127.0.0.1",
    command_port=int(port),
    use_multicast=False,
)
client.on_data_description_received_event.handlers.append(
    lambda d: names.update({rb.id_num: rb.name for rb in d.rigid_bodies})
)
client.on_data_frame_received_event.handlers.append(frames.append)
client.connect(timeout=5.0)
client.request_modeldef()
client.run_async()
deadline = time.time() + 15
while time.time() < deadline and (len(frames) < 60 or not names):
    time.sleep(0.05)
client.stop_async()
version = str(client.protocol_version)
client.shutdown()
last = frames[-1] if frames else None
print(
    json.dumps(
        {
            "version": version,
            "frames": len(frames),
            "names": {str(k): v for k, v in names.items()},
            "bodies": [
                {
                    "id": rb.id_num,
                    "name": names.get(rb.id_num),
                    "pos": list(rb.pos),
                    "quat_xyzw": list(rb.rot),
                    "tracked": rb.tracking_valid,
                }
                for rb in (last.rigid_bodies if last else ())
            ],
        }
    )
)
