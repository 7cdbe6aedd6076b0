//! The whole lab loop in one process, over real loopback sockets: a mock PX4 vehicle (position
//! from mocap only), the mock NatNet rig streaming its true pose plus a target and an obstacle,
//! the NatNet client and world model, the MAVLink link, and the supervisor's fixed-rate loop with
//! `epfc-safe` — driven only through supervisor requests.

use fieldpilot::control::{ControllerKind, Gains, Limits, SafeParams};
use fieldpilot::geometry::{Quat, Vec3};
use fieldpilot::link::flavour::Flavour;
use fieldpilot::link::session::{self, LinkConfig};
use fieldpilot::mocap::ingest::{run_natnet, SourceConfig};
use fieldpilot::mocap::world::{BodyConfig, Role, World, WorldConfig, WorldSnapshot};
use fieldpilot::mock::rig::{Rig, RigBody, RigConfig};
use fieldpilot::mock::vehicle::{MockVehicle, PositionSource, VehicleConfig};
use fieldpilot::supervisor::machine::{Mode, Timeouts};
use fieldpilot::supervisor::tick::{
    self, Operator, Target, TrackSpec, VehicleSetup, VehicleStatus,
};
use std::time::Duration;
use tokio::sync::watch;
use tokio::time::{timeout, Instant};
use tokio_util::sync::CancellationToken;

const WAND: Vec3 = Vec3::new(2.5, 0.5, -1.0);
const POLE: Vec3 = Vec3::new(-1.5, 1.5, -1.0);

async fn until(
    rx: &mut watch::Receiver<Vec<VehicleStatus>>,
    what: &str,
    secs: u64,
    pred: impl Fn(&VehicleStatus) -> bool,
) -> VehicleStatus {
    timeout(Duration::from_secs(secs), async {
        loop {
            if let Some(s) = rx.borrow_and_update().first().filter(|s| pred(s)) {
                return s.clone();
            }
            rx.changed()
                .await
                .unwrap_or_else(|_| panic!("supervisor gone waiting for {what}"));
        }
    })
    .await
    .unwrap_or_else(|_| panic!("timed out waiting for {what}: {:?}", rx.borrow().first()))
}

fn rig_bodies(drone: (Vec3, Quat), drone_tracked: bool) -> Vec<RigBody> {
    vec![
        RigBody {
            id: 1,
            name: "drone1".into(),
            pos: drone.0,
            att: drone.1,
            tracked: drone_tracked,
        },
        RigBody {
            id: 2,
            name: "wand".into(),
            pos: WAND,
            att: Quat::identity(),
            tracked: true,
        },
        RigBody {
            id: 3,
            name: "pole".into(),
            pos: POLE,
            att: Quat::identity(),
            tracked: true,
        },
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn takeoff_track_a_target_at_a_standoff_then_land_and_mocap_loss_lands() {
    let cancel = CancellationToken::new();
    // The vehicle: PX4, no position unless the mocap is forwarded to it.
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let vehicle_addr = sock.local_addr().unwrap();
    let vehicle = MockVehicle::spawn(
        VehicleConfig {
            position_source: PositionSource::External,
            ..VehicleConfig::new(Flavour::Px4)
        },
        sock,
    )
    .await
    .unwrap();
    // The rig streams the vehicle's true pose.
    // Like Motive, it reports 20 ms from mid-exposure to transmission in every frame.
    let rig = Rig::spawn(
        RigConfig {
            latency_s: 0.02,
            ..RigConfig::default()
        },
        rig_bodies((Vec3::zeros(), Quat::identity()), true),
    )
    .await
    .unwrap();
    let (occlude_tx, occlude_rx) = watch::channel(false);
    {
        let mut vs = vehicle.state.clone();
        let cancel = cancel.clone();
        let rig_bodies_tx = rig_sender(&rig);
        tokio::spawn(async move {
            let mut t = tokio::time::interval(Duration::from_millis(5));
            loop {
                tokio::select! { _ = cancel.cancelled() => return, _ = t.tick() => {} }
                let s = vs.borrow_and_update().clone();
                rig_bodies_tx(rig_bodies((s.pos, s.att), !*occlude_rx.borrow()));
            }
        });
    }
    // Mocap ingest.
    let base = Instant::now();
    let (world_tx, world_rx) = watch::channel(WorldSnapshot::default());
    let world = World::new(WorldConfig {
        bodies: vec![
            BodyConfig {
                name: Some("drone1".into()),
                id: None,
                role: Role::Vehicle,
                radius_m: 0.0,
                tracker: None,
            },
            BodyConfig {
                name: Some("wand".into()),
                id: None,
                role: Role::Target,
                radius_m: 0.0,
                tracker: None,
            },
            BodyConfig {
                name: Some("pole".into()),
                id: None,
                role: Role::Obstacle,
                radius_m: 0.1,
                tracker: None,
            },
        ],
        ..WorldConfig::default()
    });
    let src = SourceConfig {
        server: rig.addr,
        bind: "127.0.0.1:0".parse().unwrap(),
        ..SourceConfig::default()
    };
    tokio::spawn(run_natnet(src, world, world_tx, base, cancel.clone()));
    // The link and the supervisor.
    let link = session::spawn(
        LinkConfig {
            address: format!("udpout:{vehicle_addr}"),
            ..LinkConfig::default()
        },
        cancel.clone(),
    )
    .await
    .unwrap();
    let setup = VehicleSetup {
        name: "drone1".into(),
        body: "drone1".into(),
        flavour: Flavour::Px4,
        controller: ControllerKind::EpfcSafe,
        gains: Gains {
            lambda1: 1.2,
            eta3: 0.3,
            ..Gains::default()
        },
        safe: SafeParams {
            lag_s: 0.4,
            damping_ratio: Some(0.8),
            r_safe: 0.4,
            ..SafeParams::default()
        },
        limits: Limits {
            max_speed_xy: 1.5,
            max_speed_z: 1.0,
            ..Limits::default()
        },
        timeouts: Timeouts::default(),
        vehicle_radius_m: 0.2,
        fence: None,
        log_dir: Some(std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("lab-logs")),
        log_meta: serde_json::json!({"test": "lab"}).into(),
        rec: None,
    };
    let sup = tick::spawn(
        vec![(setup, link)],
        world_rx.clone(),
        base,
        tick::TickClock::at(50.0),
        &tokio::runtime::Handle::current(),
        cancel.clone(),
    );
    let mut st = sup.status.clone();
    until(&mut st, "landed and connected", 15, |s| {
        s.mode == Mode::Landed && s.connected
    })
    .await;
    // The vehicle's EKF needs its mocap pose for a moment before it may take off.
    until(&mut st, "pose forwarded for a second", 15, |s| {
        s.pose_forwarded_s.is_some_and(|t| t > 1.2)
    })
    .await;

    // Take off: answered once the vehicle accepted arm and take-off.
    sup.request("drone1", Operator::Takeoff { altitude_m: 1.0 })
        .await
        .unwrap();
    let s = until(&mut st, "hovering at 1 m", 30, |s| s.mode == Mode::Hovering).await;
    assert!(s.position_ned.unwrap().z < -0.85, "{:?}", s.position_ned);
    // The vehicle converts the vision stamps with TIMESYNC (the link answers its requests):
    // stamped with the capture time (arrival − the rig's 20 ms), each pose is 20 ms old and a
    // little more on the vehicle's clock when it arrives — not 0 (the arrival time).
    let v = vehicle.state.borrow().clone();
    assert!(v.timesync_converged && v.vision_stamps > 10, "{v:?}");
    let age = v.vision_stamp_age_s.unwrap();
    assert!(
        (0.019..0.035).contains(&age),
        "a pose {age} s old on the vehicle's clock"
    );
    // Wrong-state requests change nothing.
    assert!(sup
        .request("drone1", Operator::Takeoff { altitude_m: 1.0 })
        .await
        .is_err());
    assert!(sup.request("nobody", Operator::Land).await.is_err());

    // Track the wand at a 1 m standoff, facing it.
    sup.request(
        "drone1",
        Operator::Track(TrackSpec {
            target: Target::Body("wand".into()),
            standoff_m: 1.0,
            face_target: true,
        }),
    )
    .await
    .unwrap();
    let closest = std::sync::Arc::new(std::sync::Mutex::new(f64::INFINITY));
    let s = {
        let closest = closest.clone();
        until(&mut st, "1 m from the wand", 40, move |s| {
            let d = s.position_ned.map_or(f64::INFINITY, |p| (p - WAND).norm());
            if let Ok(mut c) = closest.lock() {
                *c = c.min(d);
            }
            s.mode == Mode::Tracking
                && (d - 1.0).abs() < 0.15
                && s.velocity_ned.is_some_and(|v| v.norm() < 0.1)
        })
        .await
    };
    assert!(
        *closest.lock().unwrap() >= 0.75,
        "came within {} m of the wand",
        closest.lock().unwrap()
    );
    let p = s.position_ned.unwrap();
    let bearing = (WAND.y - p.y).atan2(WAND.x - p.x);
    let yaw_err = fieldpilot::geometry::wrap_pi(bearing - s.yaw_rad.unwrap()).abs();
    assert!(yaw_err < 0.2, "facing the wand: yaw error {yaw_err} rad");

    // Mocap lost for the vehicle: hold (failsafe), then land after 2 s.
    occlude_tx.send_replace(true);
    until(&mut st, "failsafe on mocap loss", 5, |s| {
        s.mode == Mode::Failsafe
    })
    .await;
    until(&mut st, "landing after 2 s without mocap", 10, |s| {
        s.mode == Mode::Landing
    })
    .await;
    let s = until(&mut st, "landed", 40, |s| s.mode == Mode::Landed).await;
    assert!(!s.armed);
    // The flight was logged, take-off to landing, and the report reads it.
    // The log thread writes asynchronously: wait until it has written everything queued.
    assert!(sup
        .logs
        .as_ref()
        .unwrap()
        .sync(std::time::Duration::from_secs(5)));
    let logs = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("lab-logs");
    let newest = std::fs::read_dir(&logs)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "csv"))
        .max_by_key(|p| std::fs::metadata(p).and_then(|m| m.modified()).ok())
        .expect("a flight log");
    let (r, _) = fieldpilot::flightlog::report(&newest).unwrap();
    assert!(r.rows > 200, "{} rows", r.rows);
    let modes: Vec<&str> = r.modes.iter().map(|(m, _)| m.as_str()).collect();
    for m in ["taking_off", "hovering", "tracking", "failsafe", "landing"] {
        assert!(modes.contains(&m), "{m} missing from {modes:?}");
    }
    assert!(r.min_obstacle_distance_m.unwrap() > 0.3);
    assert!(newest.with_extension("json").exists());
    cancel.cancel();
    vehicle.stop().await;
    rig.stop().await;
}

fn rig_sender(rig: &Rig) -> impl Fn(Vec<RigBody>) + Send + 'static {
    let tx = rig.bodies_sender();
    move |b| {
        tx.send_replace(b);
    }
}
