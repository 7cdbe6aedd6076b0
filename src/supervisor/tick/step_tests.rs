//! The step's pieces, each tested alone (observe → decide → plan the goal → gather obstacles →
//! control → command → record → publish): a vehicle on a link with no session behind it
//! ([`DetachedLink`]), whose reports the test writes and whose setpoints, poses and commands
//! the test reads, and a world snapshot built by hand.

use super::*;
use crate::control::epfc::Gains;
use crate::control::limits::{Fence, Limits};
use crate::control::safe::SafeParams;
use crate::geometry::{Quat, Vec3Ext};
use crate::link::session::DetachedLink;

const NAME: &str = "drone1";

fn setup(name: &str) -> VehicleSetup {
    VehicleSetup {
        name: name.into(),
        body: name.into(),
        flavour: Flavour::Px4,
        controller: ControllerKind::EpfcSafe,
        gains: Gains::default(),
        safe: SafeParams::default(),
        limits: Limits::default(),
        timeouts: Timeouts::default(),
        vehicle_radius_m: 0.2,
        fence: None,
        log_dir: None,
        log_meta: crate::flightlog::LogMeta {
            own: serde_json::json!({ "vehicle": name }),
            shared: Default::default(),
        },
        rec: None,
    }
}

fn vehicle(index: usize, setup: VehicleSetup) -> (Vehicle, DetachedLink) {
    let (handle, link) = DetachedLink::new();
    (new_vehicle(index, setup, handle), link)
}

/// The link reports a connected vehicle, with `edit` applied.
fn report(link: &DetachedLink, edit: impl FnOnce(&mut crate::link::session::LinkState)) {
    link.state.send_modify(|s| {
        s.connected = true;
        edit(s);
    });
}

/// A body sampled at `t` (mocap and arrival clocks alike), captured 20 ms before it arrived.
fn body(key: &str, role: Role, pos: [f64; 3], t: f64) -> BodyState {
    BodyState {
        key: key.into(),
        id: None,
        role: Some(role),
        radius_m: if role == Role::Obstacle { 0.3 } else { 0.0 },
        pos: Vec3::from(pos),
        vel: Vec3::zeros(),
        att: Quat::identity(),
        yaw: 0.0,
        tracked: true,
        t_s: t,
        received_s: t,
        captured_s: t - 0.02,
    }
}

/// An empty directory of this test process's own, for flight logs.
fn fresh_dir(test: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("fieldpilot-{test}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn world(bodies: Vec<BodyState>) -> WorldSnapshot {
    WorldSnapshot {
        seq: 1,
        bodies,
        stats: Default::default(),
    }
}

fn context<'a>(snapshot: &'a WorldSnapshot, now: f64, base: Instant) -> StepContext<'a> {
    StepContext {
        snapshot,
        now,
        mocap_base: base,
        period: 0.01,
        virtual_obstacles: &[],
        virtual_changed: None,
        logs: None,
        first_new_frame_s: None,
    }
}

#[test]
fn observe_reads_the_vehicle_from_its_own_reports_and_the_mocap() {
    let (mut v, link) = vehicle(0, setup(NAME));
    v.setup.fence = Some(Fence {
        min: Vec3::new(-2.0, -2.0, -3.0),
        max: Vec3::new(2.0, 2.0, 0.0),
        gain: 1.0,
    });
    v.track = Some(TrackSpec {
        target: Target::Body("wand".into()),
        standoff_m: 0.0,
        face_target: false,
    });
    // What fieldpilot asked for does not matter: the machine believes it is hovering.
    v.machine.mode = Mode::Hovering;
    report(&link, |s| {
        s.telemetry.armed = false;
        s.telemetry.landed = Landed::OnGround;
        s.telemetry.mode = Some(FlightMode::Hold);
    });
    let w = world(vec![body(NAME, Role::Vehicle, [3.0, 0.0, -1.0], 9.9)]);
    let o = observe(&v, w.body(NAME), &w, 10.0);
    assert!(o.link_connected && !o.armed && o.on_ground);
    assert_eq!(o.vehicle_mode, Some(FlightMode::Hold));
    assert!((o.mocap_age_s.unwrap() - 0.1).abs() < 1e-9);
    assert_eq!(o.position, Some(Vec3::new(3.0, 0.0, -1.0)));
    // The target is not in the mocap at all: infinitely old.
    assert_eq!(o.target_age_s, Some(f64::INFINITY));
    // 3 m north is outside a fence that ends at 2 m: the nearest point inside is on its edge.
    assert!(!o.inside_fence);
    assert_eq!(o.fence_point, Some(Vec3::new(2.0, 0.0, -1.0)));
    // An unknown landed state: an armed vehicle is taken to be flying, a disarmed one not.
    report(&link, |s| {
        s.telemetry.landed = Landed::Unknown;
        s.telemetry.armed = true;
    });
    let o = observe(&v, None, &w, 10.0);
    assert!(o.armed && !o.on_ground && o.mocap_age_s.is_none() && o.inside_fence);
    report(&link, |s| s.connected = false);
    assert!(!observe(&v, None, &w, 10.0).link_connected);
}

#[tokio::test]
async fn decide_holds_a_vehicle_whose_mocap_went_stale_and_logs_its_flight() {
    let dir = fresh_dir("decide");
    let logs = crate::flightlog::LogWriter::spawn(64).unwrap();
    let mut s = setup(NAME);
    s.log_dir = Some(dir.clone());
    let (mut v, mut link) = vehicle(0, s);
    report(&link, |s| {
        s.telemetry.landed = Landed::OnGround;
    });
    let base = Instant::now();
    let w = world(vec![body(NAME, Role::Vehicle, [0.0, 0.0, -1.0], 5.0)]);
    let mut ctx = context(&w, 5.0, base);
    ctx.logs = Some(&logs);
    // The link is up and the vehicle on the ground: landed, nothing logged.
    decide(&mut v, &ctx);
    assert_eq!(v.machine.mode, Mode::Landed);
    assert!(!v.logging);
    let o = observe(&v, w.body(NAME), &w, 5.0);
    let actions = v.machine.request(Request::Takeoff { altitude_m: 1.0 }, &o);
    assert_eq!(actions.map(|a| a.len()), Ok(2));
    report(&link, |s| {
        s.telemetry.armed = true;
        s.telemetry.landed = Landed::InAir;
    });
    // A take-off in progress opens the flight's log.
    ctx.now = 5.01;
    decide(&mut v, &ctx);
    assert_eq!(v.machine.mode, Mode::TakingOff);
    assert!(v.logging, "a take-off opens the flight log");
    // Its pose is 0.3 s old (over the 0.25 s mocap timeout): the autopilot's own hold.
    ctx.now = 5.3;
    decide(&mut v, &ctx);
    assert_eq!(v.machine.mode, Mode::Failsafe);
    assert_eq!(v.machine.failsafe, Some(Failsafe::MocapLost));
    let hold = link.next_command(CommandOutcome::Accepted).await;
    assert_eq!(
        hold,
        Some(VehicleCommand::SetMode {
            mode: FlightMode::Hold
        })
    );
    assert!(link.setpoint.borrow().is_none(), "the setpoints stop");
    // It lands itself (its own report): landed, and the log is closed.
    report(&link, |s| {
        s.telemetry.armed = false;
        s.telemetry.landed = Landed::OnGround;
    });
    ctx.now = 20.0;
    decide(&mut v, &ctx);
    decide(&mut v, &ctx);
    assert_eq!(v.machine.mode, Mode::Landed);
    assert!(!v.logging, "landing closes the flight log");
    assert!(logs.sync(Duration::from_secs(5)));
    let files: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().collect();
    assert!(
        files
            .iter()
            .any(|f| f.path().extension().is_some_and(|e| e == "csv")),
        "{files:?}"
    );
    logs.finish();
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn pose_due_forwards_at_30_hz_stamped_with_the_capture_time_while_the_link_is_up() {
    let (mut v, link) = vehicle(0, setup(NAME));
    let base = Instant::now();
    let due = |v: &mut Vehicle, t: f64| {
        let w = world(vec![body(NAME, Role::Vehicle, [1.0, 2.0, -1.0], t)]);
        let ctx = context(&w, t + 0.001, base);
        let me = w.body(NAME).cloned();
        pose_due(v, me.as_ref(), &ctx)
    };
    // No link: the pose is due, but "forwarded since" does not start (it would not arrive).
    assert!(due(&mut v, 1.0).is_some());
    assert_eq!(v.forwarding_since, None);
    report(&link, |_| {});
    let mut stamps = Vec::new();
    for k in 0..100 {
        let t = 2.0 + f64::from(k) * 0.01;
        if let Some(p) = due(&mut v, t) {
            assert_eq!(p.pos, Vec3::new(1.0, 2.0, -1.0));
            stamps.push((t, p.usec));
        }
    }
    assert!((29..=31).contains(&stamps.len()), "{} in 1 s", stamps.len());
    assert_eq!(v.forwarding_since, Some(2.001));
    // Each stamp is the capture time (20 ms before the arrival) on the TIMESYNC clock.
    for (t, usec) in stamps {
        let captured = base.into_std() + Duration::from_secs_f64(t - 0.02);
        let want = crate::link::timesync::instant_ns(captured) / 1000;
        assert!((usec as i64 - want).abs() <= 1, "{usec} vs {want}");
    }
    // A pose 0.3 s old is not forwarded, and (over half a second) the count starts again.
    let w = world(vec![body(NAME, Role::Vehicle, [1.0, 2.0, -1.0], 3.0)]);
    let me = w.body(NAME).cloned();
    assert!(pose_due(&mut v, me.as_ref(), &context(&w, 3.3, base)).is_none());
    assert_eq!(v.forwarding_since, Some(2.001));
    assert!(pose_due(&mut v, me.as_ref(), &context(&w, 3.6, base)).is_none());
    assert_eq!(v.forwarding_since, None);
}

#[test]
fn plan_goal_holds_the_hover_point_or_follows_the_track_target() {
    let (mut v, _link) = vehicle(0, setup(NAME));
    let me = body(NAME, Role::Vehicle, [0.0, 0.0, -1.0], 1.0);
    let mut wand = body("wand", Role::Target, [2.0, 1.0, -1.5], 1.0);
    wand.vel = Vec3::new(0.5, 0.0, 0.0);
    let w = world(vec![me.clone(), wand]);
    let ctx = context(&w, 1.0, Instant::now());
    v.machine.mode = Mode::Hovering;
    v.machine.hover_point = Some(Vec3::new(0.5, 0.5, -1.2));
    v.track = Some(TrackSpec {
        target: Target::Body("wand".into()),
        standoff_m: 0.7,
        face_target: true,
    });
    // Hovering: the hover point, whatever the track says.
    let g = plan_goal(&mut v, &me, &ctx);
    assert_eq!(g.pos, Vec3::new(0.5, 0.5, -1.2));
    assert_eq!(g.standoff_m, 0.0);
    v.machine.mode = Mode::Tracking;
    let g = plan_goal(&mut v, &me, &ctx);
    assert_eq!(
        (g.pos, g.vel),
        (Vec3::new(2.0, 1.0, -1.5), Vec3::new(0.5, 0.0, 0.0))
    );
    assert_eq!(g.standoff_m, 0.7);
    assert_eq!(g.yaw, YawMode::FaceTarget);
    // A target the mocap no longer has: the vehicle holds where it is.
    v.track = Some(TrackSpec {
        target: Target::Body("gone".into()),
        standoff_m: 0.0,
        face_target: false,
    });
    let g = plan_goal(&mut v, &me, &ctx);
    assert_eq!((g.pos, g.vel), (me.pos, Vec3::zeros()));
    v.track = Some(TrackSpec {
        target: Target::Point([1.0, -1.0, -2.0]),
        standoff_m: 0.0,
        face_target: false,
    });
    assert_eq!(plan_goal(&mut v, &me, &ctx).pos, Vec3::new(1.0, -1.0, -2.0));
}

#[test]
fn gather_obstacles_takes_what_is_within_reach_and_never_the_vehicle_itself() {
    let names = ["drone1", "drone2", "drone3"];
    let mut vs: Vec<Vehicle> = names
        .iter()
        .enumerate()
        .map(|(i, n)| vehicle(i, setup(n)).0)
        .collect();
    let now = 4.0;
    let w = world(vec![
        body("drone1", Role::Vehicle, [0.0, 0.0, -1.0], now),
        body("drone2", Role::Vehicle, [1.0, 0.0, -1.0], now),
        // Far beyond P* (5 m) and the safety filter's reach.
        body("drone3", Role::Vehicle, [60.0, 0.0, -1.0], now),
        body("pillar", Role::Obstacle, [0.0, 2.0, -1.0], now),
        // Not seen for 2 s: not avoided.
        body("stale", Role::Obstacle, [0.0, -2.0, -1.0], now - 2.0),
    ]);
    let virt = [VirtualObstacle {
        id: 1,
        position_ned: [3.0, 3.0, -1.0],
        radius_m: 0.5,
    }];
    let mut ctx = context(&w, now, Instant::now());
    ctx.virtual_obstacles = &virt;
    let mut frame = Frame::default();
    frame.gather(&mut vs, &ctx);
    let mut lane = Lane::default();
    let me = w.body("drone1").unwrap();
    gather_obstacles(&vs[0], me, &frame, &mut lane);
    let mut got: Vec<([f64; 3], f64)> = lane
        .obstacles
        .iter()
        .map(|o| (o.pos.to_array(), o.radius))
        .collect();
    got.sort_by(|a, b| a.0.partial_cmp(&b.0).unwrap());
    assert_eq!(
        got,
        vec![
            ([0.0, 2.0, -1.0], 0.3),
            ([1.0, 0.0, -1.0], 0.2),
            ([3.0, 3.0, -1.0], 0.5),
        ]
    );
}

#[test]
fn control_takes_dt_from_the_mocap_timestamps_unless_they_are_implausible() {
    let mut s = setup(NAME);
    s.limits.max_accel = Some(1.0);
    let (mut v, _link) = vehicle(0, s);
    let goal = Goal::point(Vec3::new(10.0, 0.0, -1.0), 0.0);
    let at = |v: &mut Vehicle, t: f64| {
        let b = body(NAME, Role::Vehicle, [0.0, 0.0, -1.0], t);
        control(v, &b, &goal, &[], 0.01).vel_ned.x
    };
    // The first step has no previous sample: one period, so 1 m/s² allows 0.01 m/s.
    let v1 = at(&mut v, 1.0);
    assert!((v1 - 0.01).abs() < 1e-9, "{v1}");
    // Two frames later (a skipped one): 20 ms of acceleration.
    let v2 = at(&mut v, 1.02);
    assert!((v2 - v1 - 0.02).abs() < 1e-9, "{v2}");
    // A second later (the mocap paused): not one second's worth, one period.
    let v3 = at(&mut v, 2.02);
    assert!((v3 - v2 - 0.01).abs() < 1e-9, "{v3}");
    // A sample from the past (the rig restarted its clock): one period.
    let v4 = at(&mut v, 0.5);
    assert!((v4 - v3 - 0.01).abs() < 1e-9, "{v4}");
}

#[test]
fn command_writes_the_setpoint_stamped_with_the_first_frame_it_reflects() {
    let (v, link) = vehicle(0, setup(NAME));
    let base = Instant::now();
    let w = world(vec![]);
    let mut ctx = context(&w, 3.0, base);
    let b = body(NAME, Role::Vehicle, [0.0, 0.0, -1.0], 2.995);
    // The step decimated a frame that arrived at 2.985: the setpoint reflects it too.
    ctx.first_new_frame_s = Some(2.985);
    assert_eq!(reflected_from(&b, &ctx), 2.985);
    let cmd = crate::control::Command {
        vel_ned: Vec3::new(0.3, -0.1, 0.0),
        yaw_rate: 0.2,
        sanitized: false,
    };
    command(&v, reflected_from(&b, &ctx), &cmd, None, base);
    let sp = link.setpoint.borrow().expect("a setpoint");
    assert_eq!((sp.vel_ned, sp.yaw_rate), (cmd.vel_ned, 0.2));
    let arrival = sp.mocap_arrival.expect("stamped");
    let want = base.into_std() + Duration::from_secs_f64(2.985);
    assert!(arrival.max(want) - arrival.min(want) < Duration::from_micros(1));
    // A sample older than the new frames (the body was not in them): its own arrival.
    ctx.first_new_frame_s = Some(2.999);
    assert_eq!(reflected_from(&b, &ctx), 2.995);
    // A pose due goes with it; with no session it is handed to the session's queue.
    let mut link = link;
    let pose = crate::link::session::VisionPose {
        usec: 42,
        pos: b.pos,
        att: b.att,
        vel: b.vel,
    };
    command(&v, 2.995, &cmd, Some(pose), base);
    assert_eq!(
        link.poses().iter().map(|p| p.usec).collect::<Vec<_>>(),
        [42]
    );
}

#[test]
fn record_writes_a_row_only_while_a_flight_is_logged_with_the_nearest_obstacle() {
    let dir = fresh_dir("record");
    let logs = crate::flightlog::LogWriter::spawn(64).unwrap();
    let mut vs: Vec<Vehicle> = ["drone1", "drone2"]
        .iter()
        .enumerate()
        .map(|(i, n)| vehicle(i, setup(n)).0)
        .collect();
    let w = world(vec![
        body("drone1", Role::Vehicle, [0.0, 0.0, -1.0], 1.0),
        body("drone2", Role::Vehicle, [4.0, 0.0, -1.0], 1.0),
        body("pillar", Role::Obstacle, [0.0, 1.5, -1.0], 1.0),
    ]);
    let mut ctx = context(&w, 1.0, Instant::now());
    ctx.logs = Some(&logs);
    let mut frame = Frame::default();
    frame.gather(&mut vs, &ctx);
    let me = w.body("drone1");
    // Not logging (landed): nothing queued, even with the log open.
    logs.open(0, &dir, "drone1", &vs[0].setup.log_meta);
    record(&mut vs[0], me, &ctx, &frame, &[], None, None);
    vs[0].logging = true;
    record(&mut vs[0], me, &ctx, &frame, &[], None, None);
    logs.close(0);
    assert!(logs.sync(Duration::from_secs(5)));
    logs.finish();
    let csv = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|f| f.path())
        .find(|p| p.extension().is_some_and(|e| e == "csv"))
        .expect("a csv log");
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 1, "{text}");
    let col = |name: &str| {
        let i = header.iter().position(|h| *h == name).unwrap();
        rows[0][i].parse::<f64>().unwrap()
    };
    // The pillar's surface, 1.5 m − 0.3 m, is nearer than drone2's (4 m − 0.2 m).
    assert!((col("nearest_obstacle_m") - 1.2).abs() < 1e-6, "{text}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn publish_reports_the_vehicle_as_the_vehicle_reports_itself() {
    let (mut v, link) = vehicle(0, setup(NAME));
    v.machine.mode = Mode::Hovering;
    report(&link, |s| {
        // Disarmed in POSCTL, whatever the machine last asked of it.
        s.telemetry.armed = false;
        s.telemetry.mode = Some(FlightMode::Other);
        s.telemetry.custom_mode = 3 << 16;
        s.telemetry.received = 300;
        s.telemetry.lost = 100;
        s.setpoints_sent = 17;
        s.for_other_stations = 3;
    });
    let me = body(NAME, Role::Vehicle, [1.0, 0.0, -1.0], 7.9);
    let (goal, setpoint) = (Vec3::new(1.0, 0.0, -1.2), Vec3::new(0.0, 0.0, -0.2));
    publish(&mut v, Some(&me), 8.0, Some((goal, setpoint)));
    let s = &v.status;
    assert_eq!(&*s.name, NAME);
    assert_eq!(s.mode, Mode::Hovering);
    assert!(s.connected && !s.armed);
    assert_eq!(s.vehicle_mode.as_deref(), Some("POSCTL"));
    assert!((s.loss_pct - 25.0).abs() < 1e-9);
    assert_eq!((s.setpoints_sent, s.for_other_stations), (17, 3));
    assert_eq!(s.position_ned, Some(me.pos));
    assert!((s.mocap_age_s.unwrap() - 0.1).abs() < 1e-9);
    assert_eq!((s.goal, s.setpoint), (Some(goal), Some(setpoint)));
    // An ArduPilot's custom mode 4 is GUIDED; no mocap body: no position, no age.
    report(&link, |s| s.telemetry.custom_mode = 4);
    v.setup.flavour = Flavour::Ardupilot;
    publish(&mut v, None, 8.0, None);
    assert_eq!(v.status.vehicle_mode.as_deref(), Some("GUIDED"));
    assert_eq!((v.status.position_ned, v.status.mocap_age_s), (None, None));
}

#[tokio::test(start_paused = true)]
async fn the_request_path_waits_on_the_vehicle_and_a_refused_take_off_disarms_it() {
    let mut s = setup(NAME);
    s.flavour = Flavour::Ardupilot;
    let (mut v, mut link) = vehicle(0, s);
    report(&link, |s| {
        s.telemetry.landed = Landed::OnGround;
        s.telemetry.mode = Some(FlightMode::Other);
    });
    let w = world(vec![body(NAME, Role::Vehicle, [0.0, 0.0, -0.05], 10.0)]);
    decide(&mut v, &context(&w, 10.0, Instant::now()));
    assert_eq!(v.machine.mode, Mode::Landed);
    let takeoff = || Operator::Takeoff { altitude_m: 1.0 };
    // Its pose has not been forwarded for a second: refused at once, nothing sent.
    let (tx, rx) = oneshot::channel();
    handle_request(&mut v, takeoff(), tx, &w, 10.0);
    assert!(matches!(
        rx.await,
        Ok(Err(RequestError::Refused(Refusal::Settling { .. })))
    ));
    assert_eq!(v.machine.mode, Mode::Landed);
    v.forwarding_since = Some(8.0);
    let (tx, mut rx) = oneshot::channel();
    handle_request(&mut v, takeoff(), tx, &w, 10.0);
    assert_eq!(v.machine.mode, Mode::TakingOff);
    // ArduCopter arms in GUIDED: the mode first, and the reply waits for the vehicle.
    let guided = VehicleCommand::SetMode {
        mode: FlightMode::Offboard,
    };
    assert_eq!(
        link.next_command(CommandOutcome::Accepted).await,
        Some(guided)
    );
    assert!(rx.try_recv().is_err(), "answered before the vehicle was");
    // The ACK is not enough: nothing more is sent until its heartbeat shows GUIDED (the test's
    // clock is paused: the 2 s this waits are not spent).
    assert_eq!(link.next_command(CommandOutcome::Accepted).await, None);
    report(&link, |s| s.telemetry.mode = Some(FlightMode::Offboard));
    assert_eq!(
        link.next_command(CommandOutcome::Accepted).await,
        Some(VehicleCommand::Arm)
    );
    let denied = CommandOutcome::Denied {
        code: "MAV_RESULT_DENIED".into(),
        reason: None,
    };
    assert_eq!(
        link.next_command(denied.clone()).await,
        Some(VehicleCommand::Takeoff { altitude_m: 1.0 })
    );
    // What it armed for a take-off that did not happen is disarmed.
    assert_eq!(
        link.next_command(CommandOutcome::Accepted).await,
        Some(VehicleCommand::Disarm { force: false })
    );
    let reply = rx.await.expect("a reply");
    assert!(
        matches!(&reply, Err(RequestError::Command { outcome, .. }) if *outcome == denied),
        "{reply:?}"
    );
}
