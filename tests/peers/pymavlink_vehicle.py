"""A quadcopter autopilot written with pymavlink, for tests: not fieldpilot's mock.

It behaves, as a ground station sees it, like PX4 or ArduCopter do according to their source
(the rules are those of ../shared/PROTOCOLS.md D, with the firmware sources cited there), and it
is its own motion-capture rig: it streams its true pose as fieldpilot-json datagrams, and takes a
position estimate only from what the ground station forwards back to it — so a frame, axis or
unit mistake in the forwarded pose shows as a measured error here.

    python pymavlink_vehicle.py --flavour px4|ardupilot --gcs 127.0.0.1:14550 \
        --mocap-to 127.0.0.1:PORT --body drone1 [--sysid 1] [--also FLAVOUR:SYSID:BODY:N:E ...]

It prints one JSON line `{"ready": true}` when it starts, a line `{"mode": NAME}` on each mode
change, and, when its standard input closes, a summary line `{"summary": {...}}` and exits.

`--also` flies more vehicles from this process (each its own MAVLink socket and system id, all
reporting to the same `--gcs` port, as drones behind one router or on one ground-station port
do; starting N m north and E m east), and the rig's datagrams then carry every body. The
summary line is then `{"summaries": {BODY: {...}, ...}}`, mode lines `{"mode": NAME, "body": BODY}`.
"""

import argparse
import json
import math
import os
import select
import socket
import sys
import threading
import time

os.environ["MAVLINK20"] = "1"  # ODOMETRY (331) needs MAVLink 2
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402

# PX4 custom_mode: main << 16 | sub << 24 (px4_custom_mode.h).
PX4_MAIN = {"POSCTL": 3, "AUTO": 4, "OFFBOARD": 6}
PX4_SUB = {"TAKEOFF": 2, "LOITER": 3, "LAND": 6}
# ArduCopter mode numbers (Copter/mode.h).
COPTER = {"STABILIZE": 0, "GUIDED": 4, "LOITER": 5, "LAND": 9, "BRAKE": 17}
COPTER_NAME = {v: k for k, v in COPTER.items()}

FRAME_LOCAL_NED, FRAME_BODY_NED, FRAME_LOCAL_FRD, FRAME_BODY_FRD = 1, 8, 20, 12
ESTIMATOR_MOCAP = 6
REAL32 = 9


def px4_mode(main, sub=0):
    return (PX4_MAIN[main] << 16) | ((PX4_SUB[sub] if sub else 0) << 24)


def quat_to_yaw(w, x, y, z):
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def rotate(q, v):
    """Rotates body-frame `v` into the world by unit quaternion q = (w, x, y, z)."""
    w, x, y, z = q
    vx, vy, vz = v
    # v' = q v q*, expanded.
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


class Vehicle:
    def __init__(self, args):
        self.args = args
        self.px4 = args.flavour == "px4"
        self.conn = mavutil.mavlink_connection(
            "udpout:" + args.gcs, source_system=args.sysid, source_component=1
        )
        self.t0 = time.monotonic()
        self.components = [
            (mavutil.mavlink.MAVLink(self.conn, srcSystem=args.sysid, srcComponent=c), t)
            for c, t in ((191, mav.MAV_TYPE_ONBOARD_CONTROLLER), (100, mav.MAV_TYPE_CAMERA))
        ] if args.companion else []
        # True state (NED, m, m/s, rad).
        self.pos = [args.north, args.east, 0.0]
        self.vel = [0.0, 0.0, 0.0]
        self.yaw = args.yaw
        self.armed = False
        self.mode = px4_mode("POSCTL") if self.px4 else COPTER["STABILIZE"]
        self.target_alt = None  # climbing to this height above home (m)
        self.setpoint = None  # (t, (vn, ve, vd), yaw_rate)
        self.setpoint_times = []
        self.landed_since = None
        self.origin = None
        self.params = {"MIS_TAKEOFF_ALT": 2.5} if self.px4 else {"GUID_TIMEOUT": 3.0}
        self.vision_t = None
        self.vision_pos = None
        self.last_hb = 0.0
        self.last_slow = 0.0
        self.last_fast = 0.0
        # SET_MESSAGE_INTERVAL, by message id: interval s (None: not sent). Both autopilots take
        # it (PX4 MavlinkReceiver::set_message_interval, ArduPilot
        # GCS_MAVLINK::handle_command_set_message_interval); 50 Hz until asked.
        self.intervals = {}
        self.last_sent = {}
        # What the test reads.
        self.s = {
            "flavour": args.flavour,
            "modes": [self.mode_name()],
            "max_alt_m": 0.0,
            "armed_ever": False,
            "vision_used": 0,
            "vision_dropped": 0,
            "vision_max_err_m": 0.0,
            "vision_max_yaw_err_deg": 0.0,
            "vision_vel_max_angle_deg": 0.0,
            "vision_vel_compared": 0,
            "odometry_frames": [],
            "setpoints": 0,
            "setpoints_rejected": 0,
            "setpoint_frames": [],
            "takeoff_p7": [],
            "takeoff_target_m": None,
            "origin_set": False,
            "commands": [],
            "denied": [],  # the last 40 refusals: [command, result]
            "acks_to": {},  # acks sent, by the system they are addressed to
            "disarmed_on_ground": None,
            "foreign_frames": 0,
            "addressed_to_others": 0,
            "message_intervals_us": {},
        }

    # -- helpers ---------------------------------------------------------------------------
    def now(self):
        return time.monotonic() - self.t0

    def mode_name(self):
        if not self.px4:
            return COPTER_NAME.get(self.mode, str(self.mode))
        main, sub = (self.mode >> 16) & 0xFF, (self.mode >> 24) & 0xFF
        m = {v: k for k, v in PX4_MAIN.items()}.get(main, str(main))
        if main == PX4_MAIN["AUTO"]:
            return m + "." + {v: k for k, v in PX4_SUB.items()}.get(sub, str(sub))
        return m

    def set_mode(self, mode):
        if mode != self.mode:
            self.mode = mode
            name = self.mode_name()
            self.s["modes"].append(name)
            line = {"mode": name}
            if self.args.fleet:
                line["body"] = self.args.body
            print(json.dumps(line), flush=True)
            self.heartbeat()  # both autopilots announce a mode change at once

    def offboard(self):
        return self.mode == (px4_mode("OFFBOARD") if self.px4 else COPTER["GUIDED"])

    def has_position(self):
        """EKF2 / EKF3 with external vision only: a fresh fused pose is a position."""
        fresh = self.vision_t is not None and self.now() - self.vision_t < 0.5
        return fresh and (self.px4 or self.origin is not None)

    def on_ground(self):
        return self.pos[2] > -0.02

    def text(self, severity, msg):
        self.conn.mav.statustext_send(severity, msg.encode()[:50])

    def ack(self, cmd, result):
        # Addressed to the command's sender, as both firmwares do (PX4's
        # MavlinkReceiver::acknowledge, ArduPilot's GCS_MAVLINK::handle_command_long: msg.sysid,
        # msg.compid): behind a router, every other ground station sees the ack is not theirs.
        sys, comp = self.asker
        self.conn.mav.command_ack_send(cmd, result, 0, 0, sys, comp)
        self.s["acks_to"][str(sys)] = self.s["acks_to"].get(str(sys), 0) + 1
        if result != mav.MAV_RESULT_ACCEPTED:
            self.s["denied"] = (self.s["denied"] + [[cmd, result]])[-40:]

    # -- what the vehicle sends ------------------------------------------------------------
    def heartbeat(self):
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        self.conn.mav.heartbeat_send(
            mav.MAV_TYPE_QUADROTOR,
            mav.MAV_AUTOPILOT_PX4 if self.px4 else mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
            base,
            self.mode,
            mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY,
        )

    def other_components(self):
        """--companion: the drone's other components on the same link, as the autopilot
        forwards them (PX4 MAV_x_FORWARD, ArduPilot's routing): a companion computer running
        MAVROS (component 191, ONBOARD_CONTROLLER) and a camera (100), each with its own
        sequence numbers, no autopilot, disarmed, mode 0."""
        for mav_, mavtype in self.components:
            mav_.heartbeat_send(mavtype, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)

    def due(self, msg_id, t):
        """Whether message `msg_id` is due at `t` at the interval the ground station set."""
        interval = self.intervals.get(msg_id, 0.02)
        if interval is None or t - self.last_sent.get(msg_id, -1e9) < interval - 1e-3:
            return False
        self.last_sent[msg_id] = t
        return True

    def telemetry(self, t):
        ms = int(t * 1000)
        if self.due(mav.MAVLINK_MSG_ID_ATTITUDE, t):
            self.conn.mav.attitude_send(ms, 0.0, 0.0, self.yaw, 0.0, 0.0, 0.0)
        if self.has_position() and self.due(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, t):
            # The estimate is the fused vision pose, not the truth.
            p = self.vision_pos
            self.conn.mav.local_position_ned_send(ms, p[0], p[1], p[2], *self.vel)

    def slow(self):
        landed = mav.MAV_LANDED_STATE_ON_GROUND if self.on_ground() else mav.MAV_LANDED_STATE_IN_AIR
        self.conn.mav.extended_sys_state_send(0, landed)
        sensors = 0x1 | 0x2 | 0x4 | 0x8 | 0x20 | 0x200000
        self.conn.mav.sys_status_send(sensors, sensors, sensors, 200, 16200, -1, -1, 0, 0, 0, 0, 0, 0)

    def body(self):
        """This vehicle's true pose, as the rig sees it."""
        w, z = math.cos(self.yaw / 2.0), math.sin(self.yaw / 2.0)
        return {"name": self.args.body, "pos": self.pos, "quat": [0.0, 0.0, z, w]}

    # -- what the vehicle receives ---------------------------------------------------------
    def for_me(self, target, component=0):
        """Addressed to this autopilot (system and component 1) or to everyone, as ArduPilot's
        routing (MAVLink_routing::check_and_forward) and PX4's handlers take messages."""
        return target in (0, self.args.sysid) and component in (0, 1)

    def command_for_me(self, m):
        """PX4's MavlinkReceiver::evaluate_target_ok wants its own system id exactly (0 only
        for two capability requests); ArduPilot routes commands like any message."""
        if self.px4 and m.command not in (mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                                          mav.MAV_CMD_REQUEST_PROTOCOL_VERSION):
            return m.target_system == self.args.sysid and m.target_component in (0, 1)
        return self.for_me(m.target_system, m.target_component)

    def take_vision(self, pos, yaw, vel_ned=None):
        dyaw = math.degrees(abs(math.atan2(math.sin(yaw - self.yaw), math.cos(yaw - self.yaw))))
        self.s["vision_max_yaw_err_deg"] = max(self.s["vision_max_yaw_err_deg"], dyaw)
        err = math.dist(pos, self.pos)
        self.s["vision_max_err_m"] = max(self.s["vision_max_err_m"], err)
        speed, sent = math.hypot(*self.vel), math.hypot(*vel_ned) if vel_ned is not None else 0.0
        if vel_ned is not None and speed > 0.3 and sent > 0.1:
            cos = sum(a * b for a, b in zip(vel_ned, self.vel)) / (speed * sent)
            angle = math.degrees(math.acos(max(-1.0, min(1.0, cos))))
            self.s["vision_vel_max_angle_deg"] = max(self.s["vision_vel_max_angle_deg"], angle)
            self.s["vision_vel_compared"] += 1
        self.s["vision_used"] += 1
        self.vision_t = self.now()
        self.vision_pos = list(pos)

    def handle(self, m):
        kind = m.get_type()
        if kind == "BAD_DATA":
            return
        if m.get_srcSystem() != 255 and kind != "HEARTBEAT":
            self.s["foreign_frames"] += 1
        target = getattr(m, "target_system", None)
        if target is not None and not self.for_me(target):
            self.s["addressed_to_others"] += 1  # the ground station sent another's to us
        if kind == "VISION_POSITION_ESTIMATE":
            # PX4: fused by EKF2 (vehicle_visual_odometry); ArduPilot: supported.
            if self.px4 or self.origin is not None:
                self.take_vision((m.x, m.y, m.z), m.yaw)
            else:
                self.s["vision_dropped"] += 1
        elif kind == "ODOMETRY":
            self.s["odometry_frames"].append([m.frame_id, m.child_frame_id])
            self.s["odometry_frames"] = self.s["odometry_frames"][-3:]
            if self.px4:
                # EKF2 does not use an estimator_type MOCAP odometry.
                ok = m.frame_id in (FRAME_LOCAL_NED, FRAME_LOCAL_FRD) and m.estimator_type != ESTIMATOR_MOCAP
                vel = (m.vx, m.vy, m.vz) if m.child_frame_id != FRAME_BODY_FRD else rotate(m.q, (m.vx, m.vy, m.vz))
            else:
                # GCS_MAVLINK::handle_odometry: LOCAL_FRD / BODY_FRD only, velocity in body axes.
                ok = m.frame_id == FRAME_LOCAL_FRD and m.child_frame_id == FRAME_BODY_FRD and self.origin is not None
                vel = rotate(m.q, (m.vx, m.vy, m.vz))
            if ok:
                self.take_vision((m.x, m.y, m.z), quat_to_yaw(*m.q), vel)
            else:
                self.s["vision_dropped"] += 1
        elif kind == "SET_GPS_GLOBAL_ORIGIN" and self.for_me(m.target_system):
            if not self.px4 and self.origin is None:
                # Copter takes the first origin only, and answers with GPS_GLOBAL_ORIGIN.
                self.origin = (m.latitude, m.longitude, m.altitude)
                self.s["origin_set"] = True
                self.conn.mav.gps_global_origin_send(*self.origin)
        elif kind == "PARAM_SET" and self.for_me(m.target_system, m.target_component):
            name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else m.param_id.decode().rstrip("\x00")
            if name in self.params:
                self.params[name] = m.param_value
                self.param_value(name)
        elif kind == "PARAM_REQUEST_READ" and self.for_me(m.target_system, m.target_component):
            name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else m.param_id.decode().rstrip("\x00")
            if name in self.params:
                self.param_value(name)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED" and self.for_me(m.target_system, m.target_component):
            self.setpoint_msg(m)
        elif kind == "COMMAND_LONG" and self.command_for_me(m):
            self.command(m)

    def param_value(self, name):
        names = sorted(self.params)
        self.conn.mav.param_value_send(name.encode(), self.params[name], REAL32, len(names), names.index(name))

    def setpoint_msg(self, m):
        self.s["setpoint_frames"] = sorted(set(self.s["setpoint_frames"]) | {m.coordinate_frame})
        force = m.type_mask & mav.POSITION_TARGET_TYPEMASK_FORCE_SET
        vel_ignored = m.type_mask & 0x38 == 0x38
        if self.px4:
            frame_ok = m.coordinate_frame in (FRAME_LOCAL_NED, FRAME_BODY_NED)
        else:
            frame_ok = m.coordinate_frame in (FRAME_LOCAL_NED, 7, FRAME_BODY_NED, 9)
        if force or vel_ignored or not frame_ok or not all(math.isfinite(v) for v in (m.vx, m.vy, m.vz)):
            self.s["setpoints_rejected"] += 1
            return
        if not self.px4:
            if self.mode != COPTER["GUIDED"]:
                self.s["setpoints_rejected"] += 1  # targets are taken in GUIDED only
                return
            # A velocity target switches GUIDED to velocity control (a take-off in progress
            # ends there: ModeGuided::set_velaccel starts the velocity controller).
            self.target_alt = None
        v = (m.vx, m.vy, m.vz)
        if m.coordinate_frame in (FRAME_BODY_NED, 9):
            c, s = math.cos(self.yaw), math.sin(self.yaw)
            v = (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])
        yaw_rate = 0.0 if m.type_mask & 0x800 else m.yaw_rate
        t = self.now()
        self.setpoint = (t, v, yaw_rate)
        self.s["setpoints"] += 1

    def command(self, m):
        c = m.command
        self.asker = (m.get_srcSystem(), m.get_srcComponent())
        self.s["commands"].append(c)
        self.s["commands"] = self.s["commands"][-40:]
        if c == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            if m.param1 == 1.0:
                if self.armed:
                    return self.ack(c, mav.MAV_RESULT_ACCEPTED)
                if not self.has_position():
                    self.text(mav.MAV_SEVERITY_CRITICAL, "Arming denied: no local position" if self.px4 else "PreArm: Need Position Estimate")
                    return self.ack(c, mav.MAV_RESULT_DENIED if self.px4 else mav.MAV_RESULT_FAILED)
                if not self.px4 and self.mode not in (COPTER["GUIDED"], COPTER["LOITER"], COPTER["STABILIZE"]):
                    return self.ack(c, mav.MAV_RESULT_FAILED)
                self.armed = True
                self.s["armed_ever"] = True
                self.landed_since = self.now()
                return self.ack(c, mav.MAV_RESULT_ACCEPTED)
            if not self.on_ground() and m.param2 != 21196:
                self.text(mav.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
                return self.ack(c, mav.MAV_RESULT_DENIED)
            self.disarm()
            return self.ack(c, mav.MAV_RESULT_ACCEPTED)
        if c == mav.MAV_CMD_DO_SET_MODE:
            if not int(m.param1) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return self.ack(c, mav.MAV_RESULT_UNSUPPORTED)
            if self.px4:
                # Commander casts p2 / p3 to uint8 (a packed custom_mode word becomes 0).
                main, sub = int(m.param2) & 0xFF, int(m.param3) & 0xFF
                if main == PX4_MAIN["OFFBOARD"]:
                    sp = self.setpoint
                    if sp is None or self.now() - sp[0] > 1.0:  # COM_OF_LOSS_T
                        self.text(mav.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
                        return self.ack(c, mav.MAV_RESULT_TEMPORARILY_REJECTED)
                    self.set_mode(px4_mode("OFFBOARD"))
                elif main == PX4_MAIN["AUTO"] and sub in PX4_SUB.values():
                    self.set_mode((main << 16) | (sub << 24))
                elif main == PX4_MAIN["POSCTL"]:
                    self.set_mode(px4_mode("POSCTL"))
                else:
                    return self.ack(c, mav.MAV_RESULT_UNSUPPORTED)
            else:
                mode = int(m.param2)
                if mode not in COPTER_NAME:
                    return self.ack(c, mav.MAV_RESULT_UNSUPPORTED)
                if mode in (COPTER["GUIDED"], COPTER["LOITER"], COPTER["BRAKE"]) and not self.has_position():
                    return self.ack(c, mav.MAV_RESULT_FAILED)
                self.set_mode(mode)
            return self.ack(c, mav.MAV_RESULT_ACCEPTED)
        if c == mav.MAV_CMD_NAV_TAKEOFF:
            self.s["takeoff_p7"].append(m.param7 if math.isfinite(m.param7) else None)  # JSON has no NaN
            if not self.armed:
                return self.ack(c, mav.MAV_RESULT_DENIED)
            if self.px4:
                # Navigator: a finite p7 is an AMSL altitude; NaN = MIS_TAKEOFF_ALT above home.
                home_amsl = 488.0
                alt = m.param7 - home_amsl if math.isfinite(m.param7) else self.params["MIS_TAKEOFF_ALT"]
                self.target_alt = max(alt, 0.0)
                self.set_mode(px4_mode("AUTO", "TAKEOFF"))
            else:
                if self.mode != COPTER["GUIDED"] or not self.on_ground():
                    return self.ack(c, mav.MAV_RESULT_FAILED)
                self.target_alt = m.param7  # above home
            self.s["takeoff_target_m"] = self.target_alt
            return self.ack(c, mav.MAV_RESULT_ACCEPTED)
        if c == mav.MAV_CMD_NAV_LAND:
            self.set_mode(px4_mode("AUTO", "LAND") if self.px4 else COPTER["LAND"])
            return self.ack(c, mav.MAV_RESULT_ACCEPTED)
        if c == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, us = int(m.param1), m.param2
            if us == 0:
                self.intervals.pop(msg_id, None)  # the default rate
            else:
                self.intervals[msg_id] = None if us < 0 else us * 1e-6  # -1: stop sending
            self.s["message_intervals_us"][str(msg_id)] = us
            return self.ack(c, mav.MAV_RESULT_ACCEPTED)
        if c == mav.MAV_CMD_REQUEST_MESSAGE:
            want = int(m.param1)
            if want == mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN and self.origin is not None:
                self.conn.mav.gps_global_origin_send(*self.origin)
                return self.ack(c, mav.MAV_RESULT_ACCEPTED)
            return self.ack(c, mav.MAV_RESULT_DENIED)
        return self.ack(c, mav.MAV_RESULT_UNSUPPORTED)

    def disarm(self):
        self.armed = False
        self.target_alt = None
        self.s["disarmed_on_ground"] = self.on_ground()

    # -- flight ----------------------------------------------------------------------------
    def step(self, dt):
        t = self.now()
        want = [0.0, 0.0, 0.0]
        yaw_rate = 0.0
        if self.armed:
            if self.px4:
                if self.mode == px4_mode("AUTO", "TAKEOFF"):
                    if self.climb(want):
                        self.set_mode(px4_mode("AUTO", "LOITER"))
                elif self.mode == px4_mode("OFFBOARD"):
                    if self.setpoint_age() <= 1.0:
                        want, yaw_rate = list(self.setpoint[1]), self.setpoint[2]
                    else:
                        # Offboard lost (COM_OF_LOSS_T 1 s): failsafe to Hold.
                        self.text(mav.MAV_SEVERITY_WARNING, "Failsafe: offboard control lost, holding")
                        self.set_mode(px4_mode("AUTO", "LOITER"))
                elif self.mode == px4_mode("AUTO", "LAND"):
                    want[2] = 0.7  # MPC_LAND_SPEED
            else:
                if self.mode == COPTER["GUIDED"]:
                    if self.target_alt is not None:
                        if self.climb(want):
                            self.target_alt = None  # take-off done: hold in GUIDED
                    elif self.setpoint_age() <= self.params["GUID_TIMEOUT"]:
                        want, yaw_rate = list(self.setpoint[1]), self.setpoint[2]
                elif self.mode == COPTER["LAND"]:
                    want[2] = 0.5  # LAND_SPEED
            if not self.has_position() and not self.on_ground():
                want = [0.0, 0.0, 0.5]  # lost its position: descend
        # First-order velocity response (tau 0.15 s).
        a = min(1.0, dt / 0.15)
        for i in range(3):
            self.vel[i] += a * (want[i] - self.vel[i])
            self.pos[i] += self.vel[i] * dt
        self.yaw = math.atan2(math.sin(self.yaw + yaw_rate * dt), math.cos(self.yaw + yaw_rate * dt))
        if self.pos[2] > 0.0:
            self.pos[2] = 0.0
            self.vel[2] = min(self.vel[2], 0.0)
        if not self.armed:
            self.vel = [0.0, 0.0, 0.0]
        self.s["max_alt_m"] = max(self.s["max_alt_m"], -self.pos[2])
        # Landed in a landing mode: both disarm by themselves (PX4 COM_DISARM_LAND 2 s).
        landing = self.mode in ((px4_mode("AUTO", "LAND"),) if self.px4 else (COPTER["LAND"],))
        if self.armed and landing and self.on_ground() and self.vel[2] < 0.05:
            if self.landed_since is None:
                self.landed_since = t
            if t - self.landed_since > (2.0 if self.px4 else 1.0):
                self.disarm()
                self.text(mav.MAV_SEVERITY_INFO, "Disarmed by landing")
        elif not self.on_ground():
            self.landed_since = None

    def climb(self, want):
        """Climbs towards the take-off height; true once there."""
        err = -self.target_alt - self.pos[2]
        want[2] = max(-1.0, min(1.0, 2.0 * err))
        return abs(err) < 0.05

    def setpoint_age(self):
        return math.inf if self.setpoint is None else self.now() - self.setpoint[0]

    def tick(self, dt):
        """Flies one loop iteration: the dynamics, then what is due to send."""
        t = self.now()
        self.step(dt)
        if t - self.last_hb >= 1.0:
            self.last_hb = t
            self.heartbeat()
            self.other_components()
        if t - self.last_fast >= 0.02:
            self.last_fast = t
            self.telemetry(t)
        if t - self.last_slow >= 0.2:
            self.last_slow = t
            self.slow()

    def summary(self):
        self.s["final_mode"] = self.mode_name()
        self.s["armed"] = self.armed
        self.s["final_alt_m"] = -self.pos[2]
        self.s["mis_takeoff_alt"] = self.params.get("MIS_TAKEOFF_ALT")
        return self.s


def run(vehicles, mocap_to):
    """Flies every vehicle until standard input closes; the rig streams all their bodies."""
    print(json.dumps({"ready": True}), flush=True)
    done = threading.Event()

    def wait_stdin():
        sys.stdin.read()
        done.set()

    threading.Thread(target=wait_stdin, daemon=True).start()
    rig = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    by_fd = {v.conn.port.fileno(): v for v in vehicles}
    t0 = time.monotonic()
    last, last_mocap, frame = 0.0, 0.0, 0
    while not done.is_set():
        ready, _, _ = select.select(list(by_fd), [], [], 0.005)
        for fd in ready:
            v = by_fd[fd]
            while True:
                m = v.conn.recv_match(blocking=False)
                if m is None:
                    break
                v.handle(m)
        t = time.monotonic() - t0
        for v in vehicles:
            v.tick(t - last)
        last = t
        if t - last_mocap >= 0.01:
            last_mocap = t
            frame += 1
            d = {"t": t, "frame": frame, "axes": "ned", "bodies": [v.body() for v in vehicles]}
            rig.sendto(json.dumps(d).encode(), mocap_to)
    if len(vehicles) == 1:
        print(json.dumps({"summary": vehicles[0].summary()}), flush=True)
    else:
        print(json.dumps({"summaries": {v.args.body: v.summary() for v in vehicles}}), flush=True)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--flavour", choices=["px4", "ardupilot"], required=True)
    p.add_argument("--gcs", required=True, help="the ground station's udpin address")
    p.add_argument("--mocap-to", required=True, help="where to send fieldpilot-json poses")
    p.add_argument("--body", default="drone1")
    p.add_argument("--sysid", type=int, default=1)
    p.add_argument("--yaw", type=float, default=0.0, help="initial heading, rad")
    p.add_argument("--companion", action="store_true",
                   help="a companion computer's and a camera's heartbeats on the link too")
    p.add_argument("--also", action="append", default=[], metavar="FLAVOUR:SYSID:BODY:N:E",
                   help="another vehicle on the same ground-station port")
    args = p.parse_args()
    args.north, args.east, args.fleet = 0.0, 0.0, bool(args.also)
    specs = [args]
    for spec in args.also:
        flavour, sysid, body, north, east = spec.split(":")
        specs.append(argparse.Namespace(**{**vars(args), "flavour": flavour, "sysid": int(sysid),
                                           "body": body, "north": float(north), "east": float(east)}))
    host, port = args.mocap_to.rsplit(":", 1)
    run([Vehicle(a) for a in specs], (host, int(port)))


if __name__ == "__main__":
    main()
