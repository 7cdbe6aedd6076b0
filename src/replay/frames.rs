//! The replay's encoders: each recorded setpoint and vision-pose frame sent to a vehicle
//! (`/mavlink/NAME/tx`) is encoded again by the link's own encoders
//! ([`crate::link::codec::velocity_setpoint`], [`crate::link::codec::external_pose`]) from what
//! the replay computed, and compared byte for byte.
//!
//! A setpoint frame carries the command of the last step before it was sent (a step's frame
//! leaves within it; the stream's timer repeats the latest). A pose frame carries the vehicle's
//! body as one of the last few steps read it (a pose held for the radio leaves a step or two
//! later). What the replay takes from the recorded frame itself is what no step decides: the
//! header (system and component id, sequence), the addressee, the clock fields (`time_boot_ms`,
//! `usec`: the link's clock) and the setpoint's coordinate frame. A signed frame's signature
//! cannot be made again without the key: its payload is compared instead. Setpoint frames after
//! a step that did not fly (the autopilot's take-off or landing) are not compared, nor are zero
//! setpoints no step sent (the link holds the vehicle with them while the loop stalls, and as
//! its stream starts): those are counted apart.

use crate::control::Command;
use crate::geometry::{Quat, Vec3};
use crate::link::codec::{self, SetpointFrame, Target};
use crate::link::flavour::Flavour;
use crate::record::read::Msg;
use mavlink::dialects::common::{MavFrame, MavMessage};
use mavlink::{MavHeader, Message as _};
use serde::Serialize;

/// How far back a pose frame's body is looked for, in steps.
const POSE_LOOKBACK: usize = 8;

/// One step as the replay made it, for the frames sent after it.
#[derive(Clone, Copy, Debug)]
pub struct Sent {
    pub log_ns: u64,
    /// The replayed command (`None`: the step did not fly).
    pub cmd: Option<Command>,
    /// The vehicle's body as the step read it.
    pub body: Option<(Vec3, Quat, Vec3)>,
}

/// One vehicle's frames compared.
#[derive(Clone, Debug, Default, Serialize)]
pub struct FramesReport {
    /// Setpoint frames recorded, compared (after a flown step), and identical.
    pub setpoints: u64,
    pub setpoints_compared: u64,
    pub setpoints_identical: u64,
    /// Zero setpoints no step sent: the link's own holds (while the loop stalls, or as the
    /// stream starts), counted apart.
    pub setpoints_held: u64,
    /// Vision-pose frames (VISION_POSITION_ESTIMATE or ODOMETRY) the same way.
    pub poses: u64,
    pub poses_compared: u64,
    pub poses_identical: u64,
    /// The first frame that differs.
    pub first_difference: Option<String>,
}

/// Whether `got` (a frame we encoded) is the recorded `raw` frame: all of it, or its payload
/// when the recorded one is signed.
fn same(raw: &mavlink::MAVLinkMessageRaw, header: MavHeader, msg: &MavMessage) -> bool {
    let version = raw.version();
    match raw {
        mavlink::MAVLinkMessageRaw::V2(r) if r.incompatibility_flags() & 0x01 != 0 => {
            let mut payload = [0u8; 255];
            let n = msg.ser(version, &mut payload);
            payload[..n] == *r.payload()
        }
        _ => {
            let mut out = Vec::with_capacity(64);
            let _ = mavlink::write_versioned_msg(&mut out, version, header, msg);
            let recorded = match raw {
                mavlink::MAVLinkMessageRaw::V1(r) => r.raw_bytes(),
                mavlink::MAVLinkMessageRaw::V2(r) => r.raw_bytes(),
            };
            out == recorded
        }
    }
}

/// The recorded frames `tx` (one vehicle's, in order) against the steps `sent` made.
pub fn compare(tx: &[&Msg], sent: &[Sent]) -> FramesReport {
    let mut r = FramesReport::default();
    let mut k = 0usize; // steps with log_ns ≤ the frame's
    for m in tx {
        while k < sent.len() && sent[k].log_ns <= m.log_ns {
            k += 1;
        }
        let mut reader =
            mavlink::MavlinkReader::with_capacity(mavlink::consts::MAX_FRAME_SIZE, &m.data[..]);
        while let Ok(raw) = reader.read_any_raw_message_signed::<MavMessage>(None) {
            let Ok(msg) = MavMessage::parse(raw.version(), raw.message_id(), raw.payload()) else {
                continue;
            };
            let header = MavHeader {
                system_id: raw.system_id(),
                component_id: raw.component_id(),
                sequence: raw.sequence(),
            };
            let at = m.log_ns;
            match &msg {
                MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) => {
                    r.setpoints += 1;
                    let Some(cmd) = k.checked_sub(1).and_then(|i| sent[i].cmd) else {
                        continue;
                    };
                    let target = Target {
                        system_id: d.target_system,
                        component_id: d.target_component,
                        flavour: Flavour::Px4,
                    };
                    #[allow(deprecated)]
                    let frame = if d.coordinate_frame == MavFrame::MAV_FRAME_BODY_NED {
                        SetpointFrame::BodyNed
                    } else {
                        SetpointFrame::LocalNed
                    };
                    let ours = codec::velocity_setpoint(
                        &target,
                        d.time_boot_ms,
                        cmd.vel_ned,
                        cmd.yaw_rate,
                        frame,
                    );
                    let identical = ours.is_some_and(|o| same(&raw, header, &o));
                    if !identical && [d.vx, d.vy, d.vz, d.yaw_rate] == [0.0; 4] {
                        r.setpoints_held += 1;
                        continue;
                    }
                    r.setpoints_compared += 1;
                    if identical {
                        r.setpoints_identical += 1;
                    } else if r.first_difference.is_none() {
                        r.first_difference = Some(format!(
                            "the setpoint frame sent at log time {at} ns (sequence {}): recorded velocity [{}, {}, {}] yaw rate {}, replayed {:?} yaw rate {}",
                            header.sequence, d.vx, d.vy, d.vz, d.yaw_rate, cmd.vel_ned.as_slice(), cmd.yaw_rate
                        ));
                    }
                }
                MavMessage::VISION_POSITION_ESTIMATE(_) | MavMessage::ODOMETRY(_) => {
                    r.poses += 1;
                    let (flavour, usec) = match &msg {
                        MavMessage::ODOMETRY(d) => (Flavour::Ardupilot, d.time_usec),
                        MavMessage::VISION_POSITION_ESTIMATE(d) => (Flavour::Px4, d.usec),
                        _ => continue,
                    };
                    let recent = &sent[k.saturating_sub(POSE_LOOKBACK)..k];
                    let bodies: Vec<_> = recent.iter().filter_map(|s| s.body).collect();
                    if bodies.is_empty() {
                        continue;
                    }
                    r.poses_compared += 1;
                    let hit = bodies.iter().rev().any(|&(pos, att, vel)| {
                        same(
                            &raw,
                            header,
                            &codec::external_pose(flavour, usec, pos, att, vel),
                        )
                    });
                    if hit {
                        r.poses_identical += 1;
                    } else if r.first_difference.is_none() {
                        r.first_difference = Some(format!(
                            "the vision pose frame sent at log time {at} ns (sequence {}) is none of the last {} steps' bodies encoded",
                            header.sequence,
                            bodies.len()
                        ));
                    }
                }
                _ => {}
            }
        }
    }
    r
}
