"""The ROS 2 benchmark's outside processes (benches/ros2.rs; run as benches/ros2_load.py), each its own process:

  send ADDR HZ SECONDS BODIES OUT   fieldpilot-json datagrams to ADDR: body b0 moves by 0.1 mm a
                                    frame (its north coordinate is the frame number × 1e-4), the
                                    others stand; OUT gets "seq monotonic_ns" per datagram sent
  write TOPIC HZ SECONDS OUT        the floor: a Cyclone DDS writer of PoseStamped on TOPIC, the
                                    same encoding (ENU y = seq × 1e-4); OUT as above
  read TOPIC SECONDS OUT            a Cyclone DDS reader (reliable, keep-last 1000) on TOPIC;
                                    OUT gets "seq monotonic_ns" per sample taken

Times are CLOCK_MONOTONIC (time.monotonic_ns), one clock for every process of the machine.
"""

import json
import os
import socket
import sys
import time

PRINT_READY = "ready"


def cyclone_types():
    """The ROS 2 types, as the tests' Cyclone peer defines them (tests/peers/ros2_peer.py)."""
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "peers"))
    from ros2_peer import Header, Point, Pose, PoseStamped, Quaternion, Time

    return Time, Header, Point, Quaternion, Pose, PoseStamped


def qos():
    from cyclonedds.core import Policy, Qos

    return Qos(Policy.Reliability.Reliable(0), Policy.Durability.Volatile, Policy.History.KeepLast(1000))


def send(addr, hz, seconds, bodies, out):
    host, port = addr.rsplit(":", 1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    n = int(hz * seconds)
    rows = []
    print(PRINT_READY, flush=True)
    t0 = time.monotonic()
    for seq in range(1, n + 1):
        msg = {
            "t": time.monotonic(),
            "frame": seq,
            "axes": "ned",
            "bodies": [{"name": "b0", "pos": [seq * 1e-4, 0.0, -1.0]}]
            + [{"name": f"b{i}", "pos": [0.1 * i, 1.0, -1.0]} for i in range(1, bodies)],
        }
        data = json.dumps(msg).encode()
        rows.append((seq, time.monotonic_ns()))
        sock.sendto(data, (host, int(port)))
        delay = t0 + seq / hz - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    with open(out, "w") as f:
        f.writelines(f"{s} {t}\n" for s, t in rows)


def write(topic, hz, seconds, out):
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.pub import DataWriter
    from cyclonedds.topic import Topic

    Time, Header, Point, Quaternion, Pose, PoseStamped = cyclone_types()
    dp = DomainParticipant(0)
    w = DataWriter(dp, Topic(dp, topic, PoseStamped), qos=qos())
    time.sleep(2.0)  # discovery
    n = int(hz * seconds)
    rows = []
    print(PRINT_READY, flush=True)
    t0 = time.monotonic()
    for seq in range(1, n + 1):
        m = PoseStamped(
            header=Header(stamp=Time(sec=0, nanosec=0), frame_id="world"),
            pose=Pose(position=Point(x=0.0, y=seq * 1e-4, z=1.0),
                      orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
        )
        rows.append((seq, time.monotonic_ns()))
        w.write(m)
        delay = t0 + seq / hz - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    with open(out, "w") as f:
        f.writelines(f"{s} {t}\n" for s, t in rows)


def read(topic, seconds, out):
    from cyclonedds.core import WaitSet, ReadCondition, SampleState, ViewState, InstanceState
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic
    from cyclonedds.util import duration

    PoseStamped = cyclone_types()[-1]
    dp = DomainParticipant(0)
    r = DataReader(dp, Topic(dp, topic, PoseStamped), qos=qos())
    ws = WaitSet(dp)
    ws.attach(ReadCondition(r, SampleState.Any | ViewState.Any | InstanceState.Any))
    rows = []
    print(PRINT_READY, flush=True)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        ws.wait(duration(milliseconds=100))
        for s in r.take(N=1000):
            if not hasattr(s, "pose"):
                continue  # an InvalidSample: the writer went away
            rows.append((round(s.pose.position.y / 1e-4), time.monotonic_ns()))
    with open(out, "w") as f:
        f.writelines(f"{s} {t}\n" for s, t in rows)


if __name__ == "__main__":
    cmd = sys.argv[1]
    if cmd == "send":
        send(sys.argv[2], float(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5]), sys.argv[6])
    elif cmd == "write":
        write(sys.argv[2], float(sys.argv[3]), float(sys.argv[4]), sys.argv[5])
    elif cmd == "read":
        read(sys.argv[2], float(sys.argv[3]), sys.argv[4])
    else:
        sys.exit(f"unknown command {cmd}")
