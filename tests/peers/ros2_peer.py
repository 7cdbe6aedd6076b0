"""A ROS 2 peer on Eclipse Cyclone DDS (PyPI `cyclonedds`), with ROS 2's own type and topic names:
reads what fieldpilot's node publishes, sends it goals and calls its services.

Usage: ros2_peer.py VEHICLE BODY [BODY …] — then commands on stdin, one JSON line out for each:
  read SECONDS            samples per topic, with a reliable and with a best-effort reader each,
                          and the last sample of each
  goal X Y Z FRAME [N HZ] N goals (ENU) at HZ on PREFIX/VEHICLE/goal (reliable, keep-last 10);
                          the wand's pose samples taken meanwhile are counted
  call SERVICE            a std_srvs/Trigger call (rmw_cyclonedds' request header), its reply
  discovery               ros_discovery_info's nodes (transient local, as ROS 2 publishes it),
                          with their readers' and writers' gids in hex
  matched                 the GUIDs (hex) of the endpoints each of our readers and writers matched
  quit

Topics are named rather than discovered (PyPI cyclonedds 11.0.1 crashed here when taking builtin
discovery samples). Types follow common_interfaces (Jazzy); an empty request gets ROS 2's one
placeholder byte; Jazzy's Gid is 16 bytes.
"""

import json
import math
import sys
import time
from dataclasses import dataclass

from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float64, int32, int64, sequence, uint8, uint32, uint64
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point
    orientation: Quaternion


@dataclass
class PoseStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseStamped_"):
    header: Header
    pose: Pose


@dataclass
class Transform(IdlStruct, typename="geometry_msgs::msg::dds_::Transform_"):
    translation: Vector3
    rotation: Quaternion


@dataclass
class TransformStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TransformStamped_"):
    header: Header
    child_frame_id: str
    transform: Transform


@dataclass
class TFMessage(IdlStruct, typename="tf2_msgs::msg::dds_::TFMessage_"):
    transforms: sequence[TransformStamped]


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3
    angular: Vector3


@dataclass
class TwistStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TwistStamped_"):
    header: Header
    twist: Twist


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose
    covariance: array[float64, 36]


@dataclass
class TwistWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::TwistWithCovariance_"):
    twist: Twist
    covariance: array[float64, 36]


@dataclass
class Odometry(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
    header: Header
    child_frame_id: str
    pose: PoseWithCovariance
    twist: TwistWithCovariance


@dataclass
class KeyValue(IdlStruct, typename="diagnostic_msgs::msg::dds_::KeyValue_"):
    key: str
    value: str


@dataclass
class DiagnosticStatus(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticStatus_"):
    level: uint8
    name: str
    message: str
    hardware_id: str
    values: sequence[KeyValue]


@dataclass
class DiagnosticArray(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticArray_"):
    header: Header
    status: sequence[DiagnosticStatus]


# rmw_cyclonedds puts {client guid (8 bytes), sequence number} before a request and its reply.
@dataclass
class TriggerRequest(IdlStruct, typename="std_srvs::srv::dds_::Trigger_Request_"):
    client_guid: uint64
    seq: int64
    structure_needs_at_least_one_member: uint8


@dataclass
class TriggerResponse(IdlStruct, typename="std_srvs::srv::dds_::Trigger_Response_"):
    client_guid: uint64
    seq: int64
    success: bool
    message: str


@dataclass
class Gid(IdlStruct, typename="rmw_dds_common::msg::dds_::Gid_"):
    data: array[uint8, 16]


@dataclass
class NodeEntitiesInfo(IdlStruct, typename="rmw_dds_common::msg::dds_::NodeEntitiesInfo_"):
    node_namespace: str
    node_name: str
    reader_gid_seq: sequence[Gid]
    writer_gid_seq: sequence[Gid]


@dataclass
class ParticipantEntitiesInfo(
    IdlStruct, typename="rmw_dds_common::msg::dds_::ParticipantEntitiesInfo_"
):
    gid: Gid
    node_entities_info_seq: sequence[NodeEntitiesInfo]


PREFIX = "fieldpilot"
KEEP = Policy.History.KeepLast(1000)
RELIABLE = Qos(Policy.Reliability.Reliable(0), Policy.Durability.Volatile, KEEP)
BEST_EFFORT = Qos(Policy.Reliability.BestEffort, Policy.Durability.Volatile, KEEP)


def out(obj):
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def stamp(h):
    return h.stamp.sec + h.stamp.nanosec * 1e-9


def xyz(p):
    return [p.x, p.y, p.z]


def quat(q):
    return [q.x, q.y, q.z, q.w]


def describe(name, s):
    if isinstance(s, PoseStamped):
        return {"frame_id": s.header.frame_id, "stamp": stamp(s.header),
                "position": xyz(s.pose.position), "orientation": quat(s.pose.orientation)}
    if isinstance(s, TFMessage):
        return {"children": [t.child_frame_id for t in s.transforms],
                "frames": [t.header.frame_id for t in s.transforms],
                "translations": {t.child_frame_id: xyz(t.transform.translation) for t in s.transforms}}
    if isinstance(s, Odometry):
        return {"frame_id": s.header.frame_id, "child_frame_id": s.child_frame_id,
                "stamp": stamp(s.header), "position": xyz(s.pose.pose.position),
                "orientation": quat(s.pose.pose.orientation), "linear": xyz(s.twist.twist.linear)}
    if isinstance(s, TwistStamped):
        return {"frame_id": s.header.frame_id, "stamp": stamp(s.header), "linear": xyz(s.twist.linear)}
    if isinstance(s, DiagnosticArray):
        return {"status": [{"level": int(d.level), "name": d.name, "message": d.message,
                            "hardware_id": d.hardware_id,
                            "values": {kv.key: kv.value for kv in d.values}} for d in s.status]}
    return str(s)


def main():
    vehicle = sys.argv[1]
    bodies = sys.argv[2:]
    dp = DomainParticipant(0)
    topics = {}
    for b in bodies:
        topics[f"bodies/{b}/pose"] = (f"rt/{PREFIX}/bodies/{b}/pose", PoseStamped)
    if vehicle != "-":
        topics[f"{vehicle}/odom"] = (f"rt/{PREFIX}/{vehicle}/odom", Odometry)
        topics[f"{vehicle}/setpoint"] = (f"rt/{PREFIX}/{vehicle}/setpoint", TwistStamped)
    topics["/tf"] = ("rt/tf", TFMessage)
    topics["/diagnostics"] = ("rt/diagnostics", DiagnosticArray)
    readers = {}
    for key, (name, ty) in topics.items():
        t = Topic(dp, name, ty)
        readers[key] = (DataReader(dp, t, qos=RELIABLE), DataReader(dp, t, qos=BEST_EFFORT))
    disc = DataReader(
        dp,
        Topic(dp, "ros_discovery_info", ParticipantEntitiesInfo),
        qos=Qos(Policy.Reliability.Reliable(0), Policy.Durability.TransientLocal,
                Policy.History.KeepLast(10)),
    )
    goal_writer = None
    services = {}
    if vehicle != "-":
        goal_writer = DataWriter(
            dp, Topic(dp, f"rt/{PREFIX}/{vehicle}/goal", PoseStamped),
            qos=Qos(Policy.Reliability.Reliable(0), Policy.Durability.Volatile, Policy.History.KeepLast(10)),
        )
        for s in ("takeoff", "land", "hover"):
            rq = DataWriter(dp, Topic(dp, f"rq/{PREFIX}/{vehicle}/{s}Request", TriggerRequest), qos=RELIABLE)
            rr = DataReader(dp, Topic(dp, f"rr/{PREFIX}/{vehicle}/{s}Reply", TriggerResponse), qos=RELIABLE)
            services[s] = (rq, rr)
    guid = 0x1234_5678_9ABC_DEF0
    seq = 0
    out({"ready": True})
    for line in sys.stdin:
        words = line.split()
        if not words:
            continue
        cmd = words[0]
        if cmd == "quit":
            return
        if cmd == "read":
            for rel, be in readers.values():
                rel.take(N=100000)
                be.take(N=100000)
            end = time.time() + float(words[1])
            counts = {k: [0, 0] for k in readers}
            last = {}
            while time.time() < end:
                for k, (rel, be) in readers.items():
                    for i, r in enumerate((rel, be)):
                        got = r.take(N=100000)
                        counts[k][i] += len(got)
                        if got and i == 0:
                            last[k] = describe(k, got[-1])
                time.sleep(0.02)
            out({"counts": counts, "last": last})
        elif cmd == "goal":
            x, y, z = (float(v) for v in words[1:4])
            frame = words[4]
            n = int(words[5]) if len(words) > 5 else 1
            hz = float(words[6]) if len(words) > 6 else 1.0
            rel = readers[f"bodies/{bodies[0]}/pose"][0] if bodies else None
            if rel:
                rel.take(N=100000)
            seen = 0
            t0 = time.time()
            for i in range(n):
                # The last goal of a flood is the one that counts.
                goal = PoseStamped(
                    header=Header(stamp=Time(sec=int(time.time()), nanosec=0), frame_id=frame),
                    pose=Pose(position=Point(x=x, y=y, z=z), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                )
                goal_writer.write(goal)
                if rel and i % 10 == 0:
                    seen += len(rel.take(N=100000))
                delay = t0 + (i + 1) / hz - time.time()
                if n > 1 and delay > 0:
                    time.sleep(delay)
            if rel:
                seen += len(rel.take(N=100000))
            out({"sent": n, "seconds": time.time() - t0, "poses_meanwhile": seen})
        elif cmd == "call":
            rq, rr = services[words[1]]
            rr.take(N=1000)
            seq += 1
            rq.write(TriggerRequest(client_guid=guid, seq=seq, structure_needs_at_least_one_member=0))
            end = time.time() + 20
            answer = None
            while time.time() < end and answer is None:
                for r in rr.take(N=100):
                    if r.client_guid == guid and r.seq == seq:
                        answer = {"success": bool(r.success), "message": r.message}
                time.sleep(0.02)
            out({"reply": answer})
        elif cmd == "discovery":
            # Each sample is a participant's whole list, sent again whenever it changes: the
            # last one a participant sent is its current list.
            end = time.time() + 5
            latest = {}
            while time.time() < end:
                got = disc.take(N=100)
                for p in got:
                    latest[bytes(p.gid.data).hex()] = [
                        {"namespace": n.node_namespace, "name": n.node_name,
                         "readers": [bytes(g.data).hex() for g in n.reader_gid_seq],
                         "writers": [bytes(g.data).hex() for g in n.writer_gid_seq]}
                        for n in p.node_entities_info_seq]
                if latest and not got:
                    break
                time.sleep(0.2)
            out({"nodes": [n for ns in latest.values() for n in ns]})
        elif cmd == "matched":
            # The daemon's endpoints that this peer's readers and writers matched, by topic:
            # its writers (our readers' matched publications) and readers (our writers'
            # matched subscriptions), as GUIDs in hex.
            ours = {"writers": {}, "readers": {}}
            for key, (rel, _) in readers.items():
                ours["writers"][key] = [rel.get_matched_publication_data(h).key.hex
                                        for h in rel.get_matched_publications()]
            if goal_writer is not None:
                ours["readers"]["goal"] = [goal_writer.get_matched_subscription_data(h).key.hex
                                           for h in goal_writer.get_matched_subscriptions()]
            for s, (rq, rr) in services.items():
                ours["readers"][s] = [rq.get_matched_subscription_data(h).key.hex
                                      for h in rq.get_matched_subscriptions()]
                ours["writers"][s] = [rr.get_matched_publication_data(h).key.hex
                                      for h in rr.get_matched_publications()]
            out(ours)
        else:
            out({"error": f"unknown command {cmd}"})


if __name__ == "__main__":
    main()
