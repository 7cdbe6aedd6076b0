"""Reads a QTM real-time server with qtm-rt (Qualisys' own Python SDK) and prints what it got.

    python qtm_client.py HOST PORT FRAMES

Connects (protocol 1.25, qtm-rt's default), reads the 6D parameters (the body names, in index
order), streams FRAMES frames of 6D over the TCP connection (qtm-rt's default), and prints one
JSON object: {"names": [...], "frames": [{"frame": n, "bodies": [[x, y, z, [r0..r8]], ...]}]}
(positions in mm, the rotation matrix as QTM sends it, NaN as null).
"""

import asyncio
import json
import math
import sys
import xml.etree.ElementTree as ET

import qtm_rt


async def main(host, port, count):
    conn = await qtm_rt.connect(host, port=port, timeout=5)
    if conn is None:
        print(json.dumps({"error": "could not connect"}))
        return 1
    xml = await conn.get_parameters(parameters=["6d"])
    root = ET.fromstring(xml)
    names = [b.find("Name").text for b in root.iter("Body")]
    frames = []
    done = asyncio.get_running_loop().create_future()

    def clean(v):
        return None if isinstance(v, float) and math.isnan(v) else v

    def on_packet(packet):
        info, bodies = packet.get_6d()
        frames.append({
            "frame": packet.framenumber,
            "bodies": [[clean(p.x), clean(p.y), clean(p.z), [clean(v) for v in r.matrix]] for p, r in bodies],
        })
        if len(frames) >= count and not done.done():
            done.set_result(True)

    await conn.stream_frames(components=["6d"], on_packet=on_packet)
    await asyncio.wait_for(done, 10)
    await conn.stream_frames_stop()
    conn.disconnect()
    print(json.dumps({"names": names, "frames": frames}))
    return 0


if __name__ == "__main__":
    sys.exit(asyncio.run(main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))))
