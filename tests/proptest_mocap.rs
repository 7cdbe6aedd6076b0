//! Random, truncated and oversized datagrams never panic a decoder: they decode or return an
//! error.

use fieldpilot::geometry::{AxisMap, Vec3Ext};
use fieldpilot::geometry::{Quat, Vec3};
use fieldpilot::mocap::natnet::{self, Frame, Version};
use fieldpilot::mocap::{json, world::World, world::WorldConfig, BodySample, MocapFrame};
use proptest::prelude::*;

fn versions() -> impl Strategy<Value = Version> {
    prop_oneof![
        Just(Version::V3_0),
        Just(Version::V3_1),
        Just(Version::V4_0),
        Just(Version::V4_1),
        (0u8..8, 0u8..5).prop_map(|(a, b)| Version::new(a, b)),
    ]
}

/// A valid frame with some bytes flipped or cut: the interesting near-valid inputs.
fn mutated_frame() -> impl Strategy<Value = (Vec<u8>, Version)> {
    (
        versions(),
        0usize..20,
        prop::collection::vec((any::<usize>(), any::<u8>()), 0..8),
        any::<usize>(),
    )
        .prop_map(|(v, n, flips, cut)| {
            let frame = Frame {
                frame_number: 5,
                bodies: (0..n)
                    .map(|i| natnet::RigidBody {
                        id: i as i32,
                        tracked: true,
                        ..Default::default()
                    })
                    .collect(),
                ..Frame::default()
            };
            let mut buf = Vec::new();
            natnet::encode_frame(
                &frame,
                if v.is_supported() { v } else { Version::V4_1 },
                &mut buf,
            );
            for (at, b) in flips {
                let i = at % buf.len();
                buf[i] = b;
            }
            buf.truncate(cut % (buf.len() + 1));
            (buf, v)
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(3000))]

    #[test]
    fn random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..2048), v in versions()) {
        let mut f = Frame::default();
        if let Ok((_, payload)) = natnet::split_header(&bytes) {
            let _ = natnet::decode_frame(payload, v, &mut f);
            let _ = natnet::decode_modeldef(payload, v);
            let _ = natnet::decode_server_info(payload);
        }
        let _ = natnet::decode_frame(&bytes, v, &mut f);
        let _ = natnet::decode_modeldef(&bytes, v);
        let _ = json::decode(&bytes, &AxisMap::default());
    }

    #[test]
    fn mutated_frames_never_panic((bytes, v) in mutated_frame()) {
        let mut f = Frame::default();
        if let Ok((_, payload)) = natnet::split_header(&bytes) {
            if natnet::decode_frame(payload, v, &mut f).is_ok() {
                prop_assert!(f.bodies.len() <= 100_000);
            }
        }
    }

    #[test]
    fn the_world_model_survives_any_finite_or_non_finite_input(
        samples in prop::collection::vec(
            (prop_oneof![Just(f64::NAN), Just(f64::INFINITY), -1e9..1e9f64], -1e3..1e3f64, any::<bool>(), -5i64..5, 0u8..4),
            1..50,
        )
    ) {
        let mut w = World::new(WorldConfig::default());
        let mut t = 0.0;
        for (x, dt, tracked, dn, name) in samples {
            t += dt * 1e-3;
            let f = MocapFrame {
                frame_number: Some(dn),
                timestamp_s: t,
                latency_s: None,
                sent_s: None,
                bodies: vec![BodySample {
                    id: Some(name.into()),
                    name: None,
                    pos: Vec3::new(x, 0.0, -1.0),
                    att: Quat::identity(),
                    tracked,
                }],
            };
            w.ingest(&f, t);
            let s = w.publish();
            for b in &s.bodies {
                prop_assert!(b.pos.is_finite() && b.vel.is_finite());
            }
        }
    }
}

proptest! {
    /// Whatever a source stamps its frames with (its clock stepping, NaN, the same time again,
    /// going back) and however late they arrive, a capture time is never later than the
    /// arrival nor more than `MAX_CORRECTION_S` before it, and it is finite.
    #[test]
    fn a_capture_time_stays_within_its_bound_of_the_arrival(
        frames in prop::collection::vec(
            (
                0.0..0.02f64,
                prop_oneof![12 => Just(0u8), 1 => Just(1), 1 => Just(2), 1 => Just(3)],
                -2.0..2.0f64,
                prop_oneof![4 => Just(0.0), 1 => 0.0..0.3f64],
            ),
            1..400,
        )
    ) {
        use fieldpilot::mocap::capture::{Clock, MAX_CORRECTION_S};
        let mut c = Clock::default();
        let (mut clock, mut sent) = (100.0, 5.0);
        for (dt, odd, jump, late) in frames {
            clock += dt;
            sent += dt;
            let stamp = match odd {
                1 => f64::NAN,
                2 => clock - dt, // the same time as the last
                3 => {
                    clock += jump; // the source's clock steps
                    clock
                }
                _ => clock,
            };
            let arrival = sent + late;
            if let Some(got) = c.captured(stamp, arrival) {
                prop_assert!(got.is_finite());
                prop_assert!(
                    got <= arrival && got >= arrival - MAX_CORRECTION_S - 1e-9,
                    "{got} for an arrival at {arrival}"
                );
            }
        }
    }
}

/// A valid QTM 6D packet (or VRPN message stream) with bytes flipped and cut.
fn mutated(valid: Vec<u8>, flips: Vec<(usize, u8)>, cut: usize) -> Vec<u8> {
    let mut buf = valid;
    for (at, b) in flips {
        let i = at % buf.len();
        buf[i] = b;
    }
    buf.truncate(cut % (buf.len() + 1));
    buf
}

fn qtm_frame(n: usize, residual: bool) -> Vec<u8> {
    use fieldpilot::mocap::qtm::{self, Body6d, Frame6d};
    let frame = Frame6d {
        timestamp_us: 1,
        frame: 2,
        bodies: (0..n)
            .map(|i| Body6d {
                pos_mm: [i as f32, 0.0, 1000.0],
                rot: qtm::quat_to_columns([0.0, 0.0, 0.0, 1.0]),
                residual: None,
            })
            .collect(),
        ..Frame6d::default()
    };
    let mut out = Vec::new();
    qtm::encode_6d(&frame, residual, &mut out);
    out
}

fn vrpn_stream(n: usize) -> Vec<u8> {
    use fieldpilot::mocap::vrpn::{self, Header, PosQuat};
    let mut out = Vec::new();
    vrpn::encode_description(vrpn::TYPE_DESCRIPTION, 0, vrpn::POS_QUAT, 0, 0, &mut out);
    for i in 0..n as i32 {
        vrpn::encode_description(
            vrpn::SENDER_DESCRIPTION,
            i,
            &format!("t{i}"),
            0,
            0,
            &mut out,
        );
        let r = PosQuat {
            sensor: 0,
            pos: [1.0, 2.0, 3.0],
            quat: [0.0, 0.0, 0.0, 1.0],
        };
        vrpn::encode_message(
            Header {
                sec: 1,
                usec: 2,
                sender: i,
                kind: 0,
            },
            0,
            &vrpn::encode_pos_quat(&r),
            &mut out,
        );
    }
    out
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(3000))]

    /// QTM: any bytes, and valid 6D packets mutated, decode or are an error; a decoded frame
    /// never claims more bodies than its bytes hold; XML of any text never panics.
    #[test]
    fn qtm_packets_never_panic(
        bytes in prop::collection::vec(any::<u8>(), 0..2048),
        n in 0usize..20,
        residual in any::<bool>(),
        flips in prop::collection::vec((any::<usize>(), any::<u8>()), 0..8),
        cut in any::<usize>(),
        xml in ".{0,200}",
    ) {
        use fieldpilot::mocap::qtm;
        let mut f = qtm::Frame6d::default();
        for b in [bytes.clone(), mutated(qtm_frame(n, residual), flips, cut)] {
            let _ = qtm::decode_6d(&b, &mut f);
            if let Ok(Some((_, payload, used))) = qtm::split_packet(&b) {
                prop_assert!(used <= b.len());
                if qtm::decode_6d(payload, &mut f).is_ok() {
                    prop_assert!(f.bodies.len() * 48 <= payload.len());
                    let mut m = MocapFrame::default();
                    fieldpilot::mocap::qtm_source::qtm_to_mocap(&f, &[], &AxisMap::default(), &mut m);
                    prop_assert_eq!(m.bodies.len(), f.bodies.len());
                }
            }
        }
        let _ = qtm::parse_6d_names(&xml);
        let _ = qtm::parse_6d_names(&format!("<The_6D><Body><Name>{xml}</Body>"));
        let _ = qtm::parse_stream_command(&xml);
    }

    /// VRPN: any bytes, and valid message streams mutated, split into messages or are an error,
    /// never reading past the buffer.
    #[test]
    fn vrpn_streams_never_panic(
        bytes in prop::collection::vec(any::<u8>(), 0..2048),
        n in 0usize..10,
        flips in prop::collection::vec((any::<usize>(), any::<u8>()), 0..8),
        cut in any::<usize>(),
    ) {
        use fieldpilot::mocap::vrpn;
        let _ = vrpn::check_cookie(&bytes);
        for b in [bytes.clone(), mutated(vrpn_stream(n), flips, cut)] {
            let mut names = vrpn::Names::default();
            let mut at = 0;
            while let Ok(Some((h, payload, used))) = vrpn::split_message(&b[at..]) {
                prop_assert!(used >= vrpn::HEADER && at + used <= b.len());
                at += used;
                if !names.learn(&h, payload) {
                    let _ = vrpn::decode_pos_quat(payload);
                }
            }
        }
    }
}
