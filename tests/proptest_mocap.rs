//! Random, truncated and oversized datagrams never panic a decoder: they decode or return an
//! error.

use fieldpilot::geometry::AxisMap;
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
                bodies: vec![BodySample {
                    id: Some(name.into()),
                    name: None,
                    pos: Vec3::new(x, 0.0, -1.0),
                    att: Quat::IDENTITY,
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
