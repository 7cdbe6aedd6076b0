//! Intent → MAVLink, MAVLink → telemetry. **Pure**: no sockets, time as an argument. The
//! `mavlink` crate does the framing; this module decides what goes in the messages
//! (PROTOCOLS.md D1–D7).

use super::flavour::{self, Flavour, FlightMode};
use crate::geometry::{Quat, QuatExt, Vec3, Vec3Ext};
use mavlink::dialects::common::{
    MavAutopilot, MavCmd, MavEstimatorType, MavFrame, MavLandedState, MavMessage, MavModeFlag,
    MavResult, MavState, MavType, PositionTargetTypemask, COMMAND_LONG_DATA, HEARTBEAT_DATA,
    ODOMETRY_DATA, SET_POSITION_TARGET_LOCAL_NED_DATA, VISION_POSITION_ESTIMATE_DATA,
};
use serde::{Deserialize, Serialize};

/// Velocity + yaw rate, position, acceleration and yaw ignored (0x05C7 = 1479). Holding heading
/// is yaw_rate = 0, not "ignore both", so no autopilot default yaw behaviour applies.
pub fn velocity_yaw_rate_mask() -> PositionTargetTypemask {
    PositionTargetTypemask::POSITION_TARGET_TYPEMASK_X_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_Y_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_Z_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AX_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AY_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AZ_IGNORE
        | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_IGNORE
}

/// The frame velocity setpoints are expressed in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SetpointFrame {
    /// MAV_FRAME_LOCAL_NED: velocities in NED (the default).
    #[default]
    LocalNed,
    /// MAV_FRAME_BODY_NED: velocities rotated by the vehicle's yaw.
    BodyNed,
}

/// Our identity on the link.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Identity {
    pub system_id: u8,
    pub component_id: u8,
}

impl Default for Identity {
    /// 255/190: ArduPilot's `SYSID_MYGCS` default and MAV_COMP_ID_MISSIONPLANNER.
    fn default() -> Self {
        Identity {
            system_id: 255,
            component_id: 190,
        }
    }
}

/// The vehicle being talked to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Target {
    pub system_id: u8,
    pub component_id: u8,
    pub flavour: Flavour,
}

/// The GCS heartbeat (1 Hz).
/// TIMESYNC: a request (`tc1` = 0, `ts1` = our clock) or an answer.
pub fn timesync(target: &Target, tc1: i64, ts1: i64) -> MavMessage {
    MavMessage::TIMESYNC(mavlink::dialects::common::TIMESYNC_DATA {
        tc1,
        ts1,
        target_system: target.system_id,
        target_component: target.component_id,
    })
}

pub fn gcs_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_GCS,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// A velocity (m/s) and yaw-rate (rad/s) setpoint. Non-finite values are refused: a NaN or
/// out-of-range setpoint is never sent. BODY_NED is deprecated in the message definitions in
/// favour of BODY_FRD, but it is what PX4 and ArduCopter implement for this message (D3).
#[allow(deprecated)]
pub fn velocity_setpoint(
    target: &Target,
    time_boot_ms: u32,
    vel: Vec3,
    yaw_rate: f64,
    frame: SetpointFrame,
) -> Option<MavMessage> {
    if !vel.is_finite() || !yaw_rate.is_finite() {
        return None;
    }
    Some(MavMessage::SET_POSITION_TARGET_LOCAL_NED(
        SET_POSITION_TARGET_LOCAL_NED_DATA {
            time_boot_ms,
            x: 0.0,
            y: 0.0,
            z: 0.0,
            vx: vel.x as f32,
            vy: vel.y as f32,
            vz: vel.z as f32,
            afx: 0.0,
            afy: 0.0,
            afz: 0.0,
            yaw: 0.0,
            yaw_rate: yaw_rate as f32,
            type_mask: velocity_yaw_rate_mask(),
            target_system: target.system_id,
            target_component: target.component_id,
            coordinate_frame: match frame {
                SetpointFrame::LocalNed => MavFrame::MAV_FRAME_LOCAL_NED,
                SetpointFrame::BodyNed => MavFrame::MAV_FRAME_BODY_NED,
            },
        },
    ))
}

/// A MAVLink 2 frame's bytes around its payload: 10 of header, 2 of checksum, and 13 of
/// signature when signed.
pub fn frame_overhead(signed: bool) -> usize {
    12 + if signed { 13 } else { 0 }
}

/// The most bytes a velocity setpoint (SET_POSITION_TARGET_LOCAL_NED) takes on the wire
/// (MAVLink 2 trims a payload's trailing zeros: often fewer).
pub fn setpoint_frame_len(signed: bool) -> usize {
    SET_POSITION_TARGET_LOCAL_NED_DATA::ENCODED_LEN + frame_overhead(signed)
}

/// The most bytes the vehicle's mocap pose ([`external_pose`]) takes on the wire.
pub fn external_pose_frame_len(flavour: Flavour, signed: bool) -> usize {
    let payload = match flavour {
        Flavour::Px4 => VISION_POSITION_ESTIMATE_DATA::ENCODED_LEN,
        Flavour::Ardupilot => ODOMETRY_DATA::ENCODED_LEN,
    };
    payload + frame_overhead(signed)
}

/// The vehicle's own mocap pose for its EKF: VISION_POSITION_ESTIMATE for PX4, ODOMETRY for
/// ArduPilot (its preferred input).
///
/// ArduPilot's `GCS_MAVLINK::handle_odometry` drops ODOMETRY silently unless `frame_id` is
/// MAV_FRAME_LOCAL_FRD (20) and `child_frame_id` MAV_FRAME_BODY_FRD (12); it fuses the position
/// as NED and rotates the velocity by `q`, so the velocity is sent in the body frame
/// (PROTOCOLS.md D4). A covariance whose first element is NaN means "unknown" (the MAVLink spec;
/// an all-zero one would claim a perfect measurement).
pub fn external_pose(flavour: Flavour, usec: u64, pos: Vec3, att: Quat, vel: Vec3) -> MavMessage {
    let (roll, pitch, yaw) = att.to_euler();
    let mut unknown = [0.0f32; 21];
    unknown[0] = f32::NAN;
    match flavour {
        Flavour::Px4 => MavMessage::VISION_POSITION_ESTIMATE(VISION_POSITION_ESTIMATE_DATA {
            usec,
            x: pos.x as f32,
            y: pos.y as f32,
            z: pos.z as f32,
            roll: roll as f32,
            pitch: pitch as f32,
            yaw: yaw as f32,
            covariance: unknown,
            reset_counter: 0,
        }),
        Flavour::Ardupilot => {
            let cov = unknown;
            let body = att.inverse_transform_vector(&vel);
            MavMessage::ODOMETRY(ODOMETRY_DATA {
                time_usec: usec,
                x: pos.x as f32,
                y: pos.y as f32,
                z: pos.z as f32,
                q: [att.w as f32, att.i as f32, att.j as f32, att.k as f32],
                vx: body.x as f32,
                vy: body.y as f32,
                vz: body.z as f32,
                rollspeed: f32::NAN,
                pitchspeed: f32::NAN,
                yawspeed: f32::NAN,
                pose_covariance: cov,
                velocity_covariance: cov,
                frame_id: MavFrame::MAV_FRAME_LOCAL_FRD,
                child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
                reset_counter: 0,
                estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_VISION,
                quality: 100,
            })
        }
    }
}

/// The vehicle commands fieldpilot issues.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "command")]
pub enum VehicleCommand {
    Arm,
    Disarm {
        force: bool,
    },
    /// Climb to `altitude_m` above the take-off point (PX4: also set MIS_TAKEOFF_ALT).
    Takeoff {
        altitude_m: f64,
    },
    Land,
    SetMode {
        mode: FlightMode,
    },
}

impl VehicleCommand {
    /// The MAV_CMD and its seven parameters for `flavour`.
    pub fn encode(&self, flavour: Flavour) -> (MavCmd, [f32; 7]) {
        match *self {
            VehicleCommand::Arm => (
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            ),
            VehicleCommand::Disarm { force } => (
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                [
                    0.0,
                    if force { 21196.0 } else { 0.0 },
                    0.0,
                    0.0,
                    0.0,
                    0.0,
                    0.0,
                ],
            ),
            // ArduCopter: p7 is the height above home. PX4 reads a finite p7 as an AMSL
            // altitude (Navigator's NAV_TAKEOFF handling): indoors that depends on the EKF
            // origin's altitude, so PX4 gets NaN ("use MIS_TAKEOFF_ALT"), which the link sets
            // first and sees confirmed by PARAM_VALUE (PROTOCOLS.md D5).
            VehicleCommand::Takeoff { altitude_m } => (
                MavCmd::MAV_CMD_NAV_TAKEOFF,
                [
                    0.0,
                    0.0,
                    0.0,
                    f32::NAN,
                    f32::NAN,
                    f32::NAN,
                    match flavour {
                        Flavour::Ardupilot => altitude_m as f32,
                        Flavour::Px4 => f32::NAN,
                    },
                ],
            ),
            VehicleCommand::Land => (
                MavCmd::MAV_CMD_NAV_LAND,
                [0.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN, f32::NAN],
            ),
            VehicleCommand::SetMode { mode } => {
                let [p1, p2, p3] = flavour::set_mode_params(flavour, mode);
                (
                    MavCmd::MAV_CMD_DO_SET_MODE,
                    [p1, p2, p3, 0.0, 0.0, 0.0, 0.0],
                )
            }
        }
    }
}

/// COMMAND_LONG for `cmd` with `confirmation` (0 on first send, incremented on every retry).
pub fn command_long(target: &Target, cmd: MavCmd, p: [f32; 7], confirmation: u8) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: p[0],
        param2: p[1],
        param3: p[2],
        param4: p[3],
        param5: p[4],
        param6: p[5],
        param7: p[6],
        command: cmd,
        target_system: target.system_id,
        target_component: target.component_id,
        confirmation,
    })
}

/// ArduPilot without GPS needs an EKF origin before it estimates position (PROTOCOLS.md D7).
#[allow(deprecated)]
pub fn set_gps_origin(target: &Target, lat_deg: f64, lon_deg: f64, alt_m: f64) -> MavMessage {
    MavMessage::SET_GPS_GLOBAL_ORIGIN(mavlink::dialects::common::SET_GPS_GLOBAL_ORIGIN_DATA {
        latitude: (lat_deg * 1e7) as i32,
        longitude: (lon_deg * 1e7) as i32,
        altitude: (alt_m * 1000.0) as i32,
        target_system: target.system_id,
        time_usec: 0,
    })
}

/// PARAM_SET of a REAL32 parameter (the vehicle answers with PARAM_VALUE).
pub fn param_set(target: &Target, name: &str, value: f32) -> MavMessage {
    MavMessage::PARAM_SET(mavlink::dialects::common::PARAM_SET_DATA {
        param_value: value,
        target_system: target.system_id,
        target_component: target.component_id,
        param_id: name.into(),
        param_type: mavlink::dialects::common::MavParamType::MAV_PARAM_TYPE_REAL32,
    })
}

/// MAV_CMD_REQUEST_MESSAGE for message `id` (GPS_GLOBAL_ORIGIN = 49: ArduPilot answers it once
/// its EKF origin is set, which confirms an origin we sent).
/// MAV_CMD_SET_MESSAGE_INTERVAL: message `id` at `hz` (param2 is the interval in µs).
pub fn set_message_interval(target: &Target, id: u32, hz: f64) -> MavMessage {
    let p = [id as f32, (1e6 / hz) as f32, 0.0, 0.0, 0.0, 0.0, 0.0];
    command_long(target, MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, p, 0)
}

pub fn request_message(target: &Target, id: u32) -> MavMessage {
    let p = [id as f32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    command_long(target, MavCmd::MAV_CMD_REQUEST_MESSAGE, p, 0)
}

/// Landed state, as the autopilot reports it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Landed {
    #[default]
    Unknown,
    OnGround,
    InAir,
    TakingOff,
    Landing,
}

impl From<MavLandedState> for Landed {
    fn from(s: MavLandedState) -> Landed {
        match s {
            MavLandedState::MAV_LANDED_STATE_ON_GROUND => Landed::OnGround,
            MavLandedState::MAV_LANDED_STATE_IN_AIR => Landed::InAir,
            MavLandedState::MAV_LANDED_STATE_TAKEOFF => Landed::TakingOff,
            MavLandedState::MAV_LANDED_STATE_LANDING => Landed::Landing,
            _ => Landed::Unknown,
        }
    }
}

/// What the vehicle last told us (published on a `watch`).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Telemetry {
    pub system_id: u8,
    pub flavour: Option<Flavour>,
    pub armed: bool,
    pub mode: Option<FlightMode>,
    pub custom_mode: u32,
    pub landed: Landed,
    /// LOCAL_POSITION_NED: position and velocity, NED.
    pub pos_ned: Option<Vec3>,
    pub vel_ned: Option<Vec3>,
    /// ATTITUDE: roll, pitch, yaw, rad.
    pub attitude: Option<[f64; 3]>,
    pub battery_v: Option<f64>,
    pub battery_pct: Option<i8>,
    /// Caller's clock of the last vehicle heartbeat, s.
    pub heartbeat_s: Option<f64>,
    /// Caller's clock of the vehicle's last message of any kind, s: the link's sign of life (a
    /// lossy Wi-Fi loses three 1 Hz heartbeats in a row long before it loses every one of the
    /// vehicle's tens of messages a second).
    pub rx_s: Option<f64>,
    pub last_statustext: Option<String>,
    /// Messages from the vehicle, and how many its sequence numbers say were lost.
    pub received: u64,
    pub lost: u64,
    /// The newest sequence number seen.
    #[serde(skip)]
    pub last_seq: Option<u8>,
    /// Frames in a row behind it.
    #[serde(skip)]
    pub behind: u8,
    /// The sequence numbers unwrapped: the newest frame's index, and the index of the frame
    /// applied last (behind the newest when it came late). An answer in a frame the vehicle
    /// sent before a request reached it (a late copy of an earlier ACK) has an index at most
    /// the newest one when the request was sent.
    #[serde(skip)]
    pub newest_index: u64,
    #[serde(skip)]
    pub frame_index: u64,
    /// Which of the last 128 sequence numbers up to the newest arrived (bit k: newest − k),
    /// and how many of those bits are known (since the first frame).
    #[serde(skip)]
    pub seen: u128,
    #[serde(skip)]
    pub seen_span: u8,
}

impl Telemetry {
    /// Applies one message from the vehicle (already checked to be from it) at `now_s`.
    pub fn apply(&mut self, seq: u8, msg: &MavMessage, now_s: f64) {
        self.received += 1;
        self.rx_s = Some(now_s);
        match self.last_seq {
            Some(newest) => {
                let ahead = seq.wrapping_sub(newest);
                self.frame_index = self.newest_index;
                if ahead != 0 && ahead < 128 {
                    // The frames between were lost, or are late.
                    self.lost += u64::from(ahead - 1);
                    self.last_seq = Some(seq);
                    self.behind = 0;
                    self.newest_index += u64::from(ahead);
                    self.frame_index = self.newest_index;
                    self.seen = (self.seen << ahead) | 1;
                    self.seen_span = (u16::from(self.seen_span) + u16::from(ahead)).min(128) as u8;
                } else if ahead >= 128 {
                    // Behind the newest by `k`: a late frame — one counted lost when it was
                    // skipped, unless it came already or is from before the first one seen;
                    // or, 16 in a row, a rebooted vehicle numbering from 0 again.
                    let k = 256 - u16::from(ahead);
                    self.frame_index = self.newest_index.saturating_sub(u64::from(k));
                    let bit = 1u128 << k.min(127);
                    if k < u16::from(self.seen_span) && self.seen & bit == 0 {
                        self.lost = self.lost.saturating_sub(1);
                        self.seen |= bit;
                    }
                    self.behind += 1;
                    if self.behind >= 16 {
                        self.last_seq = Some(seq);
                        self.behind = 0;
                        self.newest_index += 1;
                        self.frame_index = self.newest_index;
                        self.seen = 1;
                        self.seen_span = 1;
                    }
                }
            }
            None => {
                self.last_seq = Some(seq);
                self.seen = 1;
                self.seen_span = 1;
            }
        }
        match msg {
            MavMessage::HEARTBEAT(h) => {
                let flavour = Flavour::from_autopilot(h.autopilot as u8).or(self.flavour);
                self.flavour = flavour;
                self.armed = h
                    .base_mode
                    .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                self.custom_mode = h.custom_mode;
                self.mode = flavour.map(|f| flavour::decode_mode(f, h.custom_mode));
                self.heartbeat_s = Some(now_s);
            }
            MavMessage::LOCAL_POSITION_NED(p) => {
                self.pos_ned = Some(Vec3::new(p.x.into(), p.y.into(), p.z.into()));
                self.vel_ned = Some(Vec3::new(p.vx.into(), p.vy.into(), p.vz.into()));
            }
            MavMessage::ATTITUDE(a) => {
                self.attitude = Some([a.roll.into(), a.pitch.into(), a.yaw.into()]);
            }
            MavMessage::EXTENDED_SYS_STATE(e) => self.landed = e.landed_state.into(),
            MavMessage::SYS_STATUS(s) => {
                if s.voltage_battery != u16::MAX {
                    self.battery_v = Some(f64::from(s.voltage_battery) / 1000.0);
                }
                if s.battery_remaining >= 0 {
                    self.battery_pct = Some(s.battery_remaining);
                }
            }
            MavMessage::STATUSTEXT(t) => {
                let text = t
                    .text
                    .to_str()
                    .unwrap_or("")
                    .trim_end_matches('\0')
                    .to_string();
                self.last_statustext = Some(text);
            }
            _ => {}
        }
    }

    /// Seconds since the last vehicle heartbeat (∞ before the first).
    pub fn heartbeat_age(&self, now_s: f64) -> f64 {
        self.heartbeat_s.map_or(f64::INFINITY, |t| now_s - t)
    }

    /// Seconds since the vehicle's last message of any kind (∞ before the first).
    pub fn rx_age(&self, now_s: f64) -> f64 {
        self.rx_s.map_or(f64::INFINITY, |t| now_s - t)
    }
}

/// The typed outcome of a command.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "result")]
pub enum CommandOutcome {
    Accepted,
    /// The vehicle said no; `reason` is the STATUSTEXT it sent around the refusal, if any.
    Denied {
        code: String,
        reason: Option<String>,
    },
    TimedOut {
        attempts: u8,
    },
    /// No vehicle, or the link is down.
    NoLink,
    /// A parameter the command needs was not confirmed first (PX4's take-off height,
    /// MIS_TAKEOFF_ALT), so the command itself was not sent: `outcome` is the write's.
    ParamNotSet {
        name: &'static str,
        outcome: Box<CommandOutcome>,
    },
}

impl CommandOutcome {
    /// The outcome behind a parameter's (what the vehicle did: refused, did not answer, …).
    pub fn root(&self) -> &CommandOutcome {
        match self {
            CommandOutcome::ParamNotSet { outcome, .. } => outcome.root(),
            o => o,
        }
    }

    pub fn from_result(r: MavResult, reason: Option<String>) -> CommandOutcome {
        match r {
            MavResult::MAV_RESULT_ACCEPTED => CommandOutcome::Accepted,
            other => CommandOutcome::Denied {
                code: format!("{other:?}"),
                reason,
            },
        }
    }
}

/// A vehicle's own heartbeat: an autopilot's, of an airframe — not a ground station's, and not
/// one of the peripherals that share a drone's system id (a companion computer, a camera, a
/// gimbal, …), even one that names an autopilot.
pub fn is_vehicle_heartbeat(m: &MavMessage) -> bool {
    use mavlink::dialects::common::{MavAutopilot, MavType as T};
    let MavMessage::HEARTBEAT(hb) = m else {
        return false;
    };
    let peripheral = matches!(
        hb.mavtype,
        T::MAV_TYPE_GCS
            | T::MAV_TYPE_ONBOARD_CONTROLLER
            | T::MAV_TYPE_GIMBAL
            | T::MAV_TYPE_CAMERA
            | T::MAV_TYPE_ADSB
            | T::MAV_TYPE_ANTENNA_TRACKER
            | T::MAV_TYPE_SERVO
            | T::MAV_TYPE_ODID
            | T::MAV_TYPE_FLARM
            | T::MAV_TYPE_CHARGING_STATION
            | T::MAV_TYPE_BATTERY
            | T::MAV_TYPE_IMU
            | T::MAV_TYPE_GPS
            | T::MAV_TYPE_WINCH
            | T::MAV_TYPE_GRIPPER
            | T::MAV_TYPE_RADIO
            | T::MAV_TYPE_OSD
            | T::MAV_TYPE_LOG
            | T::MAV_TYPE_ILLUMINATOR
            | T::MAV_TYPE_PARACHUTE
    );
    !peripheral && hb.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Only an airframe's autopilot is a vehicle: not a ground station, and not a peripheral on
    /// the drone's system id, even one that names an autopilot.
    #[test]
    fn a_vehicle_is_an_airframes_autopilot() {
        use mavlink::dialects::common::{
            MavAutopilot as A, MavModeFlag, MavState, MavType as T, HEARTBEAT_DATA,
        };
        let hb = |mavtype, autopilot| {
            MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype,
                autopilot,
                base_mode: MavModeFlag::empty(),
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            })
        };
        for (mavtype, autopilot, vehicle) in [
            (T::MAV_TYPE_QUADROTOR, A::MAV_AUTOPILOT_PX4, true),
            (T::MAV_TYPE_HEXAROTOR, A::MAV_AUTOPILOT_ARDUPILOTMEGA, true),
            (T::MAV_TYPE_GENERIC_MULTIROTOR, A::MAV_AUTOPILOT_PX4, true),
            (T::MAV_TYPE_GCS, A::MAV_AUTOPILOT_INVALID, false),
            (T::MAV_TYPE_GCS, A::MAV_AUTOPILOT_ARDUPILOTMEGA, false),
            (
                T::MAV_TYPE_ONBOARD_CONTROLLER,
                A::MAV_AUTOPILOT_INVALID,
                false,
            ),
            (T::MAV_TYPE_ONBOARD_CONTROLLER, A::MAV_AUTOPILOT_PX4, false),
            (T::MAV_TYPE_CAMERA, A::MAV_AUTOPILOT_INVALID, false),
            (T::MAV_TYPE_GIMBAL, A::MAV_AUTOPILOT_ARDUPILOTMEGA, false),
            (T::MAV_TYPE_QUADROTOR, A::MAV_AUTOPILOT_INVALID, false),
        ] {
            assert_eq!(
                is_vehicle_heartbeat(&hb(mavtype, autopilot)),
                vehicle,
                "{mavtype:?} {autopilot:?}"
            );
        }
        assert!(!is_vehicle_heartbeat(&gcs_heartbeat()));
    }

    fn target() -> Target {
        Target {
            system_id: 1,
            component_id: 1,
            flavour: Flavour::Px4,
        }
    }

    #[test]
    fn setpoint_mask_and_refusal_of_nan() {
        assert_eq!(velocity_yaw_rate_mask().bits(), 0x05C7);
        let m = velocity_setpoint(
            &target(),
            5,
            Vec3::new(1.0, -2.0, 0.5),
            0.25,
            SetpointFrame::LocalNed,
        )
        .unwrap();
        let MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) = m else {
            panic!("wrong message")
        };
        assert_eq!((d.vx, d.vy, d.vz, d.yaw_rate), (1.0, -2.0, 0.5, 0.25));
        assert_eq!(d.coordinate_frame, MavFrame::MAV_FRAME_LOCAL_NED);
        assert_eq!((d.target_system, d.target_component), (1, 1));
        assert!(velocity_setpoint(
            &target(),
            0,
            Vec3::new(f64::NAN, 0.0, 0.0),
            0.0,
            SetpointFrame::LocalNed
        )
        .is_none());
        assert!(velocity_setpoint(
            &target(),
            0,
            Vec3::zeros(),
            f64::INFINITY,
            SetpointFrame::BodyNed
        )
        .is_none());
    }

    #[test]
    fn commands_per_flavour() {
        let (c, p) = VehicleCommand::SetMode {
            mode: FlightMode::Offboard,
        }
        .encode(Flavour::Px4);
        assert_eq!(c, MavCmd::MAV_CMD_DO_SET_MODE);
        assert_eq!(&p[..3], &[1.0, 6.0, 0.0]);
        let (_, p) = VehicleCommand::SetMode {
            mode: FlightMode::Offboard,
        }
        .encode(Flavour::Ardupilot);
        assert_eq!(&p[..3], &[1.0, 4.0, 0.0]);
        let (c, p) = VehicleCommand::Takeoff { altitude_m: 1.5 }.encode(Flavour::Ardupilot);
        assert_eq!((c, p[6]), (MavCmd::MAV_CMD_NAV_TAKEOFF, 1.5));
        // PX4 reads a finite p7 as AMSL: NaN, the height goes in MIS_TAKEOFF_ALT.
        let (c, p) = VehicleCommand::Takeoff { altitude_m: 1.5 }.encode(Flavour::Px4);
        assert!(c == MavCmd::MAV_CMD_NAV_TAKEOFF && p[6].is_nan());
        let (_, p) = VehicleCommand::Disarm { force: true }.encode(Flavour::Px4);
        assert_eq!(p[1], 21196.0);
    }

    #[test]
    fn telemetry_from_heartbeats_and_loss_from_sequence() {
        let mut t = Telemetry::default();
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: flavour::custom_mode(Flavour::Px4, FlightMode::Offboard),
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
                | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        });
        t.apply(10, &hb, 1.0);
        assert_eq!(t.flavour, Some(Flavour::Px4));
        assert!(t.armed);
        assert_eq!(t.mode, Some(FlightMode::Offboard));
        t.apply(11, &hb, 2.0);
        t.apply(15, &hb, 3.0); // 12, 13, 14 lost
        t.apply(2, &hb, 4.0); // 13 behind 15: before the first frame seen, not a lost one
        assert_eq!(t.lost, 3);
        assert_eq!(t.received, 4);
        assert_eq!(t.heartbeat_age(4.5), 0.5);
        // 13 comes late (a reordering): it was counted lost, and is not any more; again, it
        // is not taken off twice.
        t.apply(13, &hb, 4.6);
        assert_eq!(t.lost, 2);
        t.apply(13, &hb, 4.7);
        assert_eq!(t.lost, 2);
        // The newest is still 15: 16 is no loss.
        t.apply(16, &hb, 4.8);
        assert_eq!(t.lost, 2);
    }
    #[test]
    fn ardupilot_odometry_is_local_frd_to_body_frd_with_body_velocity() {
        use mavlink::dialects::common::MavFrame;
        let att = Quat::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let vel = Vec3::new(0.3, 0.0, -0.1);
        let MavMessage::ODOMETRY(o) =
            external_pose(Flavour::Ardupilot, 7, Vec3::new(1.0, 2.0, -3.0), att, vel)
        else {
            panic!("ArduPilot gets ODOMETRY");
        };
        assert_eq!(o.frame_id, MavFrame::MAV_FRAME_LOCAL_FRD);
        assert_eq!(o.child_frame_id, MavFrame::MAV_FRAME_BODY_FRD);
        assert_eq!((o.x, o.y, o.z), (1.0, 2.0, -3.0), "position stays NED");
        let body = Vec3::new(o.vx.into(), o.vy.into(), o.vz.into());
        assert!(
            (att.transform_vector(&body) - vel).norm() < 1e-6,
            "{body:?}"
        );
        assert!(
            (body - vel).norm() > 0.1,
            "facing east, north is not forward"
        );
        assert!(o.pose_covariance[0].is_nan() && o.velocity_covariance[0].is_nan());
        let MavMessage::VISION_POSITION_ESTIMATE(v) =
            external_pose(Flavour::Px4, 7, Vec3::zeros(), att, vel)
        else {
            panic!("PX4 gets VISION_POSITION_ESTIMATE");
        };
        assert!(
            v.covariance[0].is_nan(),
            "unknown covariance, not a perfect one"
        );
    }
}
