//! The mocap hot path allocates nothing per frame in steady state: decode → NED mapping → world
//! model → snapshot written in place. Counted with a global allocator wrapper (this test binary
//! only).

use fieldpilot::geometry::AxisMap;
use fieldpilot::mocap::ingest::natnet_to_mocap;
use fieldpilot::mocap::natnet::{self, Frame, RigidBody, Version};
use fieldpilot::mocap::world::{World, WorldConfig, WorldSnapshot};
use fieldpilot::mocap::MocapFrame;
use std::alloc::{GlobalAlloc, Layout, System};
use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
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
            let before = ALLOCATIONS.load(Ordering::Relaxed);
            let (_, payload) = natnet::split_header(&wire).unwrap();
            natnet::decode_frame(payload, v, &mut decoded).unwrap();
            natnet_to_mocap(&decoded, &names, &map, 10_000_000, &mut mocap);
            assert_eq!(world.ingest(&mocap, k as f64 / 120.0), 10);
            world.publish_into(&mut snapshot);
            let after = ALLOCATIONS.load(Ordering::Relaxed);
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
