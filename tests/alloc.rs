//! The hot paths allocate nothing in steady state: the mocap path per frame (decode → NED
//! mapping → world model → snapshot written in place) and the controller per step (`epfc-safe`
//! with its safety filter); and the recording's writer holds no more memory after hours of
//! chunks than after seconds. Counted per thread with a global allocator wrapper (this test
//! binary only), so tests running in parallel do not count each other.

use fieldpilot::geometry::AxisMap;
use fieldpilot::mocap::ingest::natnet_to_mocap;
use fieldpilot::mocap::natnet::{self, Frame, RigidBody, Version};
use fieldpilot::mocap::world::{World, WorldConfig, WorldSnapshot};
use fieldpilot::mocap::MocapFrame;
use std::alloc::{GlobalAlloc, Layout, System};
use std::collections::HashMap;

struct Counting;

thread_local! {
    // Const-initialised and without a destructor: safe to touch from inside the allocator.
    static ALLOCATIONS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
    // Bytes this thread allocated less what it freed.
    static LIVE: std::cell::Cell<isize> = const { std::cell::Cell::new(0) };
}

fn count() {
    let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
}

fn live(delta: isize) {
    let _ = LIVE.try_with(|c| c.set(c.get() + delta));
}

/// Heap bytes this thread holds (allocated by it and not freed).
fn live_bytes() -> isize {
    LIVE.with(|c| c.get())
}

/// Allocations made by this thread so far.
fn allocations() -> usize {
    ALLOCATIONS.with(|c| c.get())
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        live(layout.size() as isize);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        live(-(layout.size() as isize));
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        live(new_size as isize - layout.size() as isize);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn the_mocap_hot_path_does_not_allocate_per_frame() {
    for v in [Version::V3_0, Version::V4_1] {
        let mut frame = Frame {
            bodies: (0..10)
                .map(|i| RigidBody {
                    id: i,
                    quat: [0.0, 0.0, 0.0, 1.0],
                    tracked: true,
                    ..RigidBody::default()
                })
                .collect(),
            ..Frame::default()
        };
        // Half the bodies named (MODELDEF), half known by id only.
        let names: HashMap<i32, String> = (0..5).map(|i| (i, format!("body{i}"))).collect();
        let mut wire = Vec::with_capacity(4096);
        let mut decoded = Frame::default();
        let mut mocap = MocapFrame::default();
        let mut world = World::new(WorldConfig::default());
        let mut snapshot = WorldSnapshot::default();
        let map = AxisMap::default();
        let mut step = |k: i32, count: bool| {
            frame.frame_number = k;
            frame.timestamp_s = k as f64 / 120.0;
            for (i, b) in frame.bodies.iter_mut().enumerate() {
                b.pos = [0.001 * k as f32, i as f32, 1.0];
            }
            natnet::encode_frame(&frame, v, &mut wire);
            let before = allocations();
            let (_, payload) = natnet::split_header(&wire).unwrap();
            natnet::decode_frame(payload, v, &mut decoded).unwrap();
            natnet_to_mocap(&decoded, &names, &map, 10_000_000, &mut mocap);
            assert_eq!(world.ingest(&mocap, k as f64 / 120.0), 10);
            world.publish_into(&mut snapshot);
            let after = allocations();
            if count {
                assert_eq!(
                    after,
                    before,
                    "{v}: frame {k} allocated {} times",
                    after - before
                );
            }
        };
        for k in 1..10 {
            step(k, false);
        }
        for k in 10..2000 {
            step(k, true);
        }
        assert_eq!(snapshot.bodies.len(), 10);
        assert!(snapshot.body("body0").is_some() && snapshot.body("id:7").is_some());
    }
}

/// QTM 6D packets and VRPN tracker reports: decode → NED → world → snapshot, nothing allocated
/// per frame once the buffers have grown to the rig's bodies.
#[test]
fn the_qtm_and_vrpn_paths_do_not_allocate_per_frame() {
    use fieldpilot::mocap::qtm::{self, Body6d, Frame6d};
    use fieldpilot::mocap::qtm_source::qtm_to_mocap;
    use fieldpilot::mocap::vrpn::{self, Header, PosQuat};
    use fieldpilot::mocap::vrpn_source::add_report;
    let map = AxisMap::default();
    let names: Vec<String> = (0..10).map(|i| format!("body{i}")).collect();
    let mut frame = Frame6d {
        bodies: vec![
            Body6d {
                rot: qtm::quat_to_columns([0.0, 0.0, 0.0, 1.0]),
                ..Body6d::default()
            };
            10
        ],
        ..Frame6d::default()
    };
    let (mut wire, mut decoded, mut mocap) = (
        Vec::with_capacity(4096),
        Frame6d::default(),
        MocapFrame::default(),
    );
    let mut world = World::new(WorldConfig::default());
    let mut snapshot = WorldSnapshot::default();
    for k in 1..2000u32 {
        frame.frame = k;
        frame.timestamp_us = i64::from(k) * 10_000;
        for (i, b) in frame.bodies.iter_mut().enumerate() {
            b.pos_mm = [k as f32, i as f32 * 100.0, 1000.0];
        }
        wire.clear();
        qtm::encode_6d(&frame, false, &mut wire);
        let before = allocations();
        let (_, payload, _) = qtm::split_packet(&wire).unwrap().unwrap();
        qtm::decode_6d(payload, &mut decoded).unwrap();
        qtm_to_mocap(&decoded, &names, &map, &mut mocap);
        assert_eq!(world.ingest(&mocap, f64::from(k) / 100.0), 10);
        world.publish_into(&mut snapshot);
        if k > 10 {
            assert_eq!(allocations(), before, "QTM frame {k}");
        }
    }
    // VRPN: one report per tracker per cycle.
    let mut world = World::new(WorldConfig::default());
    let mut stream = Vec::with_capacity(8192);
    let mut mocap = MocapFrame::default();
    for k in 1..2000i32 {
        stream.clear();
        for i in 0..10 {
            let r = PosQuat {
                sensor: 0,
                pos: [f64::from(k) * 1e-3, f64::from(i), 1.0],
                quat: [0.0, 0.0, 0.0, 1.0],
            };
            vrpn::encode_message(
                Header {
                    sec: k / 100,
                    usec: (k % 100) * 10_000,
                    sender: i,
                    kind: 0,
                },
                0,
                &vrpn::encode_pos_quat(&r),
                &mut stream,
            );
        }
        let before = allocations();
        let mut at = 0;
        let mut n = 0;
        while let Ok(Some((h, payload, used))) = vrpn::split_message(&stream[at..]) {
            at += used;
            let r = vrpn::decode_pos_quat(payload).unwrap();
            add_report(
                &r,
                &names[h.sender as usize],
                h.time_s(),
                &map,
                &mut mocap,
                n,
            );
            n += 1;
        }
        mocap.bodies.truncate(n);
        assert_eq!(world.ingest(&mocap, f64::from(k) / 100.0), 10);
        world.publish_into(&mut snapshot);
        if k > 10 {
            assert_eq!(allocations(), before, "VRPN cycle {k}");
        }
    }
}

#[test]
fn an_epfc_safe_step_does_not_allocate() {
    use fieldpilot::control::{
        Controller, ControllerKind, Gains, Goal, Limits, Obstacle, VehicleState,
    };
    use fieldpilot::geometry::Vec3;
    let mut c = Controller::new(
        ControllerKind::EpfcSafe,
        Gains::default(),
        Limits::default(),
    );
    // A lab's worth of obstacles around the path, two of them moving (other vehicles).
    let mut obstacles: Vec<Obstacle> = (0..8)
        .map(|i| Obstacle {
            pos: Vec3::new(
                1.0 + 0.4 * i as f64,
                if i % 2 == 0 { 0.3 } else { -0.3 },
                -1.0,
            ),
            vel: if i < 2 {
                Vec3::new(0.0, 0.2, 0.0)
            } else {
                Vec3::zeros()
            },
            radius: 0.1,
        })
        .collect();
    let goal = Goal::point(Vec3::new(5.0, 0.0, -1.0), 0.0);
    let mut state = VehicleState {
        pos: Vec3::new(0.0, 0.0, -1.0),
        vel: Vec3::zeros(),
        yaw: 0.0,
    };
    let dt = 0.01;
    let mut step = |state: &mut VehicleState, obstacles: &mut Vec<Obstacle>| {
        let cmd = c.step(state, &goal, obstacles, dt);
        state.vel = cmd.vel_ned;
        state.pos += dt * cmd.vel_ned;
        for o in obstacles.iter_mut() {
            o.pos += dt * o.vel;
        }
    };
    for _ in 0..10 {
        step(&mut state, &mut obstacles);
    }
    let before = allocations();
    for _ in 0..2000 {
        step(&mut state, &mut obstacles);
    }
    assert_eq!(allocations() - before, 0, "allocations in 2000 steps");
}

/// The soak's hour of recording grew the daemon by 9 MB when the writer kept each chunk's index
/// in memory (docs/performance.md#soak): an hour is 3 600 chunks; 70 channels as ten vehicles
/// record. The writer's heap after 3 600 chunks is what it was after 100.
#[test]
fn the_recording_writer_holds_no_more_memory_after_an_hour_of_chunks() {
    use fieldpilot::record::write::McapWriter;
    let dir = std::env::temp_dir().join(format!("fieldpilot-alloc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("hour.mcap");
    let spool_path = dir.join(".hour.chunk-index");
    let spool = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(true)
        .open(&spool_path)
        .unwrap();
    std::fs::remove_file(&spool_path).unwrap();
    let file = std::fs::File::create(&path).unwrap();
    let mut w = McapWriter::create(file, spool, "fieldpilot", "test").unwrap();
    let schema = w.add_schema("s", "jsonschema", b"{}").unwrap();
    let meta = std::collections::BTreeMap::new();
    let channels: Vec<u16> = (0..70)
        .map(|i| {
            w.add_channel(schema, &format!("/topic/{i}"), "json", &meta)
                .unwrap()
        })
        .collect();
    let data = [b'x'; 40];
    let mut seq = 0u32;
    let mut at = Vec::new();
    for chunk in 0..3_600u64 {
        for k in 0..20u64 {
            for &c in &channels {
                seq += 1;
                w.write_message(c, seq, chunk * 1_000_000_000 + k, &data)
                    .unwrap();
            }
        }
        w.flush().unwrap();
        if chunk == 99 || chunk == 3_599 {
            at.push(live_bytes());
        }
    }
    let growth = at[1] - at[0];
    w.finish().unwrap();
    let summary_len = std::fs::metadata(&path).unwrap().len();
    std::fs::remove_dir_all(&dir).unwrap();
    assert!(
        growth <= 4096,
        "the writer's heap grew {growth} B from chunk 100 to 3 600 (file {summary_len} B)"
    );
}
