//! `fieldpilot run`: configuration and wiring. Mocap ingest → world watch; one MAVLink session per
//! vehicle; the supervisor loop; the HTTP API. With `[mock] enabled` (the built-in default) an
//! in-process mock lab — mock vehicles, the NatNet rig streaming their poses, a target "wand" on a
//! rectangle and a static obstacle — stands in for the hardware.

pub use crate::api::{MockLab, Running};
pub use crate::config::daemon::{
    ApiConfig, DaemonConfig, MockConfig, VehicleEntry, WandPath, WaypointPlan,
};
use crate::geometry::{Quat, Vec3, Vec3Ext};
use crate::link::session::{self, LinkHandle};
use crate::mocap::ingest::SourceConfig;
use crate::mocap::world::{BodyConfig, Role, World, WorldSnapshot};
use crate::mock::rig::{Rig, RigBody, RigConfig};
use crate::mock::vehicle::{MockVehicle, VehicleConfig};
use crate::sim::scenario::TargetPath;
use crate::supervisor::machine::Timeouts;
use crate::supervisor::tick::{self, VehicleSetup};
use std::net::SocketAddr;
use std::time::Duration;
use tokio::sync::watch;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

/// Starts everything but the HTTP server. Tasks stop when `cancel` fires.
pub async fn start(
    mut cfg: DaemonConfig,
    cancel: CancellationToken,
) -> anyhow::Result<(Running, Vec<MockVehicle>, Option<Rig>)> {
    let base = Instant::now();
    for w in cfg.warnings() {
        tracing::warn!("{w}");
    }
    if cfg.vehicles.is_empty() {
        tracing::info!("no [[vehicles]]: the world, the page, the API and the metrics only");
    }
    let (mocks, rig, mock_lab) = if cfg.mock.enabled {
        let (mocks, rig, lab) = start_mock_lab(&mut cfg, base, &cancel).await?;
        (mocks, Some(rig), Some(lab))
    } else {
        (Vec::new(), None, None)
    };
    let recorder = start_recorder(&cfg, base);
    let raw_mocap = recorder
        .as_ref()
        .map(|r| (raw_mocap_channel(r, &cfg), mocap_session_channel(r, &cfg)));
    let (world_tx, world_rx) = watch::channel(WorldSnapshot::default());
    let read_waits = std::sync::Arc::new(crate::timing::Samples::default());
    let jitter = std::sync::Arc::new(crate::timing::Samples::default());
    let (loop_thread, loop_realtime_priority) = start_mocap(
        &cfg,
        (world_tx, read_waits.clone(), jitter.clone(), raw_mocap),
        base,
        &cancel,
    )
    .await?;
    let vehicles = start_links(&cfg, recorder.as_ref(), &cancel).await?;
    let supervisor = tick::spawn(
        vehicles,
        world_rx.clone(),
        base,
        tick::TickClock {
            rate_hz: cfg.rate_hz,
            spin_s: cfg.tick_spin_us * 1e-6,
            step_threads: cfg.step_threads(),
        },
        &loop_thread,
        cancel.clone(),
    );
    if let Some(r) = &recorder {
        spawn_scene_recording(r, &cfg, &world_rx, &supervisor, &cancel);
    }
    let token = cfg.api.resolve_token()?;
    let (notices, _) = tokio::sync::broadcast::channel(64);
    let ros2_stats = cfg
        .ros2
        .enabled
        .then(|| std::sync::Arc::new(crate::api::Ros2Stats::default()));
    let running = Running {
        loop_realtime_priority,
        mocap_read_waits: read_waits,
        mocap_arrival_jitter: jitter,
        fleet: std::sync::Arc::new(std::sync::Mutex::new(crate::api::FleetJson::new(
            supervisor.status.clone(),
        ))),
        world_json: std::sync::Arc::new(std::sync::Mutex::new(crate::api::WorldJson::new(
            world_rx.clone(),
            supervisor.virtual_obstacles.subscribe(),
        ))),
        supervisor,
        world: world_rx,
        base,
        lab: std::sync::Arc::new(lab_json(&cfg, token.is_some())),
        token,
        notices,
        mock: mock_lab.map(std::sync::Arc::new),
        rejections: Default::default(),
        stopping: cancel.clone(),
        guard: std::sync::Arc::new(crate::api::guard::Guard::new(
            &cfg.api.allowed_hosts,
            &cfg.api.allowed_origins,
        )),
        event_streams: Default::default(),
        max_event_streams: cfg.api.max_event_streams,
        requests_chan: recorder.as_ref().map(|r| {
            r.channel(crate::record::Topic::json(
                "/api/requests",
                "fieldpilot.ApiRequest",
                crate::record::REQUEST_SCHEMA,
            ))
        }),
        recorder,
        ros2: ros2_stats.clone(),
        identify: Default::default(),
        gains: Default::default(),
    };
    if let Some(stats) = ros2_stats {
        start_ros2(&cfg, &running, stats, &cancel)?;
    }
    Ok((running, mocks, rig))
}

/// Foxglove's scene channels, from the world and the loop's status, at `record.scene_hz`.
fn spawn_scene_recording(
    r: &crate::record::Recorder,
    cfg: &DaemonConfig,
    world: &watch::Receiver<WorldSnapshot>,
    supervisor: &tick::Supervisor,
    cancel: &CancellationToken,
) {
    tokio::spawn(record_scene(
        r.clone(),
        world.clone(),
        supervisor.status.clone(),
        scene_layout(cfg),
        cfg.record.scene_hz,
        cancel.clone(),
    ));
}

/// The ROS 2 node (`[ros2] enabled`), on the API's state: its commands take the API's path.
fn start_ros2(
    cfg: &DaemonConfig,
    running: &Running,
    stats: std::sync::Arc<crate::api::Ros2Stats>,
    cancel: &CancellationToken,
) -> anyhow::Result<()> {
    let vehicles: Vec<(String, String)> = cfg
        .vehicles
        .iter()
        .map(|v| {
            (
                v.name.clone(),
                v.body.clone().unwrap_or_else(|| v.name.clone()),
            )
        })
        .collect();
    crate::ros2::node::start(&cfg.ros2, &vehicles, running.clone(), stats, cancel.clone())?;
    Ok(())
}

/// The in-process mock lab: a mock vehicle per `[[vehicles]]` entry on a free port (the entry's
/// link pointed at it), the NatNet rig streaming their true poses, the wand and the obstacle,
/// and the world told what those bodies are.
async fn start_mock_lab(
    cfg: &mut DaemonConfig,
    base: Instant,
    cancel: &CancellationToken,
) -> anyhow::Result<(Vec<MockVehicle>, Rig, MockLab)> {
    let mut mocks = Vec::new();
    // Mock vehicles on free ports, flying on the mocap the daemon forwards to them, on one
    // physics clock.
    let fleet = crate::mock::vehicle::Fleet::new();
    for (i, v) in cfg.vehicles.iter_mut().enumerate() {
        let sock = std::net::UdpSocket::bind("127.0.0.1:0")?;
        let addr = sock.local_addr()?;
        let vc = VehicleConfig {
            system_id: i as u8 + 1,
            position_source: cfg.mock.position_source,
            start: Vec3::new(0.0, i as f64, 0.0),
            plant: cfg.mock.plant,
            ..VehicleConfig::new(cfg.mock.flavour)
        };
        mocks.push(MockVehicle::spawn_in(Some(&fleet), vc, sock).await?);
        v.link.address = format!("udpout:{addr}");
        v.link.target_system = Some(i as u8 + 1);
        v.flavour = cfg.mock.flavour;
    }
    let rig = Rig::spawn(RigConfig::default(), Vec::new()).await?;
    cfg.mocap.source.server = rig.addr;
    cfg.mocap.source.bind = SocketAddr::from(([127, 0, 0, 1], 0));
    let names: Vec<String> = cfg
        .vehicles
        .iter()
        .map(|v| v.body.clone().unwrap_or_else(|| v.name.clone()))
        .collect();
    let obstacle = cfg.mock.obstacle;
    let lab = MockLab {
        vehicles: cfg
            .vehicles
            .iter()
            .zip(&mocks)
            .map(|(v, m)| (v.name.clone(), m.faults()))
            .collect(),
        hidden: Default::default(),
        bodies: names
            .iter()
            .cloned()
            .chain(["wand".to_string()])
            .chain(obstacle.map(|_| "obstacle1".to_string()))
            .collect(),
    };
    let wand = match cfg.mock.wand_path {
        WandPath::Rectangle => TargetPath::Rectangle {
            half_x: 1.5,
            half_y: 1.0,
            speed: cfg.mock.wand_speed.max(1e-6),
            z: -1.0,
        },
        WandPath::Irregular => TargetPath::Irregular { z: -1.0 },
    };
    let scene = MockScene {
        states: mocks.iter().map(|m| m.state.clone()).collect(),
        names: names.clone(),
        wand,
        still: cfg.mock.wand_speed <= 0.0,
        obstacle,
        hidden: lab.hidden.clone(),
    };
    tokio::spawn(stream_mock_scene(
        scene,
        rig.bodies_sender(),
        base,
        cancel.clone(),
    ));
    add_mock_bodies(&mut cfg.mocap.world.bodies, &names, obstacle);
    Ok((mocks, rig, lab))
}

/// What the mock rig shows: the mock vehicles' true poses, the wand on its path, the obstacle;
/// a body hidden by a fault reported untracked until its time.
struct MockScene {
    states: Vec<watch::Receiver<crate::mock::vehicle::VehicleState>>,
    names: Vec<String>,
    wand: TargetPath,
    still: bool,
    obstacle: Option<([f64; 3], f64)>,
    hidden: std::sync::Arc<std::sync::Mutex<Vec<(String, f64)>>>,
}

impl MockScene {
    fn bodies(&self, now: f64) -> Vec<RigBody> {
        let mut bodies: Vec<RigBody> = self
            .states
            .iter()
            .zip(&self.names)
            .enumerate()
            .map(|(i, (s, n))| {
                let s = s.borrow();
                RigBody {
                    id: 1 + i as i32,
                    name: n.clone(),
                    pos: s.pos,
                    att: s.att,
                    tracked: true,
                }
            })
            .collect();
        bodies.push(RigBody {
            id: 50,
            name: "wand".into(),
            pos: self.wand.at(if self.still { 0.0 } else { now }).0,
            att: Quat::identity(),
            tracked: true,
        });
        if let Some((c, _)) = self.obstacle {
            bodies.push(RigBody {
                id: 60,
                name: "obstacle1".into(),
                pos: Vec3::from(c),
                att: Quat::identity(),
                tracked: true,
            });
        }
        if let Ok(mut h) = self.hidden.lock() {
            h.retain(|(_, until)| *until > now);
            for b in bodies.iter_mut() {
                if h.iter().any(|(n, _)| *n == b.name) {
                    b.tracked = false;
                }
            }
        }
        bodies
    }
}

/// Every 5 ms, the scene to the rig.
async fn stream_mock_scene(
    scene: MockScene,
    tx: watch::Sender<Vec<RigBody>>,
    base: Instant,
    cancel: CancellationToken,
) {
    let mut t = tokio::time::interval(Duration::from_millis(5));
    loop {
        tokio::select! { _ = cancel.cancelled() => return, _ = t.tick() => {} }
        tx.send_replace(scene.bodies(base.elapsed().as_secs_f64()));
    }
}

/// The world knows the mock lab's bodies: the vehicles (unless configured), the wand, the
/// obstacle.
fn add_mock_bodies(
    bodies: &mut Vec<BodyConfig>,
    names: &[String],
    obstacle: Option<([f64; 3], f64)>,
) {
    let body = |name: &str, role: Role, radius_m: f64| BodyConfig {
        name: Some(name.to_string()),
        id: None,
        role,
        radius_m,
        tracker: None,
    };
    for n in names {
        if !bodies.iter().any(|b| b.name.as_deref() == Some(n)) {
            bodies.push(body(n, Role::Vehicle, 0.0));
        }
    }
    bodies.push(body("wand", Role::Target, 0.0));
    if let Some((_, r)) = obstacle {
        bodies.push(body("obstacle1", Role::Obstacle, r));
    }
}

/// The mocap source of `[mocap.source]`, streaming into the world from a thread of its own
/// ("fieldpilot-loop", a single-threaded runtime), which also hosts the control loop: a frame's
/// step runs on the thread that read its datagram, with no wake-up of another thread in
/// between, and neither queues behind the link sessions and the API on the shared runtime (with
/// 500 vehicles those kept the NatNet reader from the socket long enough for the kernel to drop
/// a sixth of the frames and for whole frames to be a quarter second late: every vehicle's
/// mocap-lost failsafe at once). With `realtime_priority` the thread asks for `SCHED_FIFO` first
/// (a refusal is logged, and it runs at normal priority). Returns the thread's runtime, for the
/// loop, and the priority it got (0: normal). Fails when a `json`
/// source's socket cannot be opened (the other sources open theirs in the thread and log why
/// they stopped: the thread, and the loop's deadline clock with its failsafes, go on); the
/// thread ends when `cancel` fires.
async fn start_mocap(
    cfg: &DaemonConfig,
    (world_tx, read_waits, jitter, raw): (
        watch::Sender<WorldSnapshot>,
        std::sync::Arc<crate::timing::Samples>,
        std::sync::Arc<crate::timing::Samples>,
        Option<MocapChannels>,
    ),
    base: Instant,
    cancel: &CancellationToken,
) -> anyhow::Result<(tokio::runtime::Handle, u8)> {
    let cfg = cfg.clone();
    let cancel = cancel.clone();
    let (ready_tx, ready_rx) = tokio::sync::oneshot::channel::<anyhow::Result<()>>();
    let (handle_tx, handle_rx) = tokio::sync::oneshot::channel::<(tokio::runtime::Handle, u8)>();
    std::thread::Builder::new()
        .name("fieldpilot-loop".into())
        .spawn(move || {
            let runtime = match tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            {
                Ok(r) => r,
                Err(e) => {
                    let _ = ready_tx.send(Err(anyhow::anyhow!("the loop thread's runtime: {e}")));
                    return;
                }
            };
            let priority = match cfg.realtime_priority {
                None => 0,
                Some(p) => match crate::timing::set_realtime(p) {
                    Ok(()) => {
                        tracing::info!(priority = p, "the loop thread runs SCHED_FIFO");
                        p
                    }
                    Err(e) => {
                        tracing::warn!(priority = p, error = %e, "realtime_priority: the OS refused SCHED_FIFO for the loop thread (it needs CAP_SYS_NICE, or an RLIMIT_RTPRIO of at least the priority: systemd LimitRTPRIO=, docker --ulimit rtprio=): it runs at normal priority");
                        0
                    }
                },
            };
            let _ = handle_tx.send((runtime.handle().clone(), priority));
            runtime.block_on(async {
                let (raw, session) = raw.map_or((None, None), |(r, s)| (Some(r), s));
                let world = World::new(cfg.mocap.world.clone())
                    .with_recording(raw)
                    .with_session_recording(session)
                    .with_read_waits(read_waits)
                    .with_arrival_jitter(jitter);
                if run_mocap(cfg, (world, world_tx), base, cancel.clone(), ready_tx).await {
                    // A source that stopped leaves the loop running (its deadline clock flies
                    // the failsafes) until the daemon stops.
                    cancel.cancelled().await;
                }
            });
        })?;
    ready_rx
        .await
        .map_err(|_| anyhow::anyhow!("the mocap thread ended before it started"))??;
    handle_rx
        .await
        .map_err(|_| anyhow::anyhow!("the mocap thread ended before it started"))
}

/// Tells the daemon's start how opening the source's sockets went (a failure stops it, naming
/// the address, under `[mocap.source]`); the sockets if they opened.
fn opened<T, E: std::fmt::Display>(
    r: Result<T, E>,
    ready: tokio::sync::oneshot::Sender<anyhow::Result<()>>,
) -> Option<T> {
    match r {
        Ok(t) => {
            let _ = ready.send(Ok(()));
            Some(t)
        }
        Err(e) => {
            let _ = ready.send(Err(anyhow::anyhow!("[mocap.source] {e}")));
            None
        }
    }
}

/// The body of the mocap thread: opens the source (said on `ready`), then streams until the
/// source ends or `cancel` fires; false if the source could not be opened (the daemon stops).
async fn run_mocap(
    cfg: DaemonConfig,
    (world, world_tx): (World, watch::Sender<WorldSnapshot>),
    base: Instant,
    cancel: CancellationToken,
    ready: tokio::sync::oneshot::Sender<anyhow::Result<()>>,
) -> bool {
    use crate::mocap::ingest::SourceKind;
    let source: SourceConfig = cfg.mocap.source.clone();
    let kind = source.kind;
    let ended = match kind {
        SourceKind::Natnet => {
            let open = crate::mocap::ingest::open_natnet(&source).await;
            let Some(sockets) = opened(open, ready) else {
                return false;
            };
            crate::mocap::ingest::run_natnet_on(sockets, source, world, world_tx, base, cancel)
                .await
        }
        SourceKind::Json => {
            let open = async {
                let sock = tokio::net::UdpSocket::bind(source.bind)
                    .await
                    .map_err(|e| format!("bind {}: {e}", source.bind))?;
                let senders = crate::mocap::ingest::JsonSenders::new(
                    source
                        .allowed_senders()
                        .map_err(|e| format!("allow: {e}"))?,
                    source.server_timeout_s,
                );
                Ok::<_, String>((sock, senders))
            }
            .await;
            let Some((sock, senders)) = opened(open, ready) else {
                return false;
            };
            let axes = source.axis_map();
            crate::mocap::ingest::run_json(sock, axes, senders, world, world_tx, base, cancel)
                .await;
            Ok(())
        }
        SourceKind::Qtm => {
            let open = crate::mocap::qtm_source::open_qtm(&source).await;
            let Some(udp) = opened(open, ready) else {
                return false;
            };
            crate::mocap::qtm_source::run_qtm(udp, source, world, world_tx, base, cancel).await
        }
        SourceKind::Vrpn => {
            let aliases = vrpn_aliases(&cfg);
            let _ = ready.send(Ok(()));
            crate::mocap::vrpn_source::run_vrpn(source, aliases, world, world_tx, base, cancel)
                .await
        }
    };
    if let Err(e) = ended {
        tracing::error!(source = ?kind, "the mocap source stopped: {e}");
    }
    true
}

/// A MAVLink session per vehicle, and what the supervisor needs to fly it.
async fn start_links(
    cfg: &DaemonConfig,
    recorder: Option<&crate::record::Recorder>,
    cancel: &CancellationToken,
) -> anyhow::Result<Vec<(VehicleSetup, LinkHandle)>> {
    let mut vehicles = Vec::new();
    // One copy of what every vehicle's flight log records about the whole daemon.
    let shared_meta = std::sync::Arc::new(serde_json::json!({
        "rate_hz": cfg.rate_hz,
        "mocap": cfg.mocap,
    }));
    for v in &cfg.vehicles {
        let raw = recorder.map(|r| {
            let topic = |dir: &str| {
                crate::record::Topic::raw(format!("/mavlink/{}/{dir}", v.name), "mavlink")
                    .with("address", v.link.address.clone())
                    .with(
                        "direction",
                        if dir == "rx" {
                            "from the vehicle"
                        } else {
                            "to the vehicle"
                        },
                    )
            };
            (r.channel(topic("rx")), r.channel(topic("tx")))
        });
        let rec = recorder.map(|r| tick::VehicleRec {
            step: r.channel(crate::record::Topic::json(
                format!("/vehicles/{}/step", v.name),
                "fieldpilot.Step",
                crate::record::STEP_SCHEMA,
            )),
            mode: r.channel(crate::record::Topic::json(
                format!("/vehicles/{}/mode", v.name),
                "fieldpilot.ModeChange",
                crate::record::MODE_SCHEMA,
            )),
            gains: r.channel(crate::record::Topic::json(
                format!("/vehicles/{}/gains", v.name),
                "fieldpilot.GainsApplied",
                crate::record::GAINS_SCHEMA,
            )),
            machine: r.channel(crate::record::Topic::json(
                format!("/vehicles/{}/machine", v.name),
                "fieldpilot.MachineRequest",
                crate::record::MACHINE_SCHEMA,
            )),
        });
        let link = session::spawn_recorded(v.link.clone(), cancel.clone(), raw).await?;
        vehicles.push((vehicle_setup(cfg, v, shared_meta.clone(), rec), link));
    }
    Ok(vehicles)
}

/// What the loop needs to fly vehicle `v` of `cfg` (the daemon's, and `fieldpilot replay`'s).
pub fn vehicle_setup(
    cfg: &DaemonConfig,
    v: &VehicleEntry,
    shared_meta: std::sync::Arc<serde_json::Value>,
    rec: Option<tick::VehicleRec>,
) -> VehicleSetup {
    VehicleSetup {
        name: v.name.clone(),
        body: v.body.clone().unwrap_or_else(|| v.name.clone()),
        flavour: v.flavour,
        controller: v.controller,
        gains: v.gains,
        safe: v.safe,
        limits: v.limits,
        timeouts: Timeouts::default(),
        vehicle_radius_m: v.radius_m,
        fence: cfg.geofence,
        log_dir: cfg.log_dir.clone(),
        log_meta: crate::flightlog::LogMeta {
            own: serde_json::json!({ "vehicle": v }),
            shared: shared_meta,
        },
        rec,
    }
}

/// The VRPN trackers the configuration names otherwise: (tracker, body name).
pub fn vrpn_aliases(cfg: &DaemonConfig) -> Vec<(String, String)> {
    cfg.mocap
        .world
        .bodies
        .iter()
        .filter_map(|b| Some((b.tracker.clone()?, b.name.clone()?)))
        .collect()
}

/// The recording's channels of the mocap source: its raw bytes, and its session events (for
/// the sources that have them).
type MocapChannels = (crate::record::Chan, Option<crate::record::Chan>);

/// The recording's channel of the mocap source's raw bytes (`/mocap/KIND/raw`).
fn raw_mocap_channel(r: &crate::record::Recorder, cfg: &DaemonConfig) -> crate::record::Chan {
    let kind = match cfg.mocap.source.kind {
        crate::mocap::ingest::SourceKind::Natnet => "natnet",
        crate::mocap::ingest::SourceKind::Json => "fieldpilot-json",
        crate::mocap::ingest::SourceKind::Qtm => "qtm-rt",
        crate::mocap::ingest::SourceKind::Vrpn => "vrpn",
    };
    r.channel(
        crate::record::Topic::raw(format!("/mocap/{kind}/raw"), kind)
            .with("server", cfg.mocap.source.server.to_string()),
    )
}

/// The recording's channel of a connected source's session events (`/mocap/KIND/session`: QTM
/// and VRPN, whose raw bytes alone do not say where a connection began or, for QTM, what the
/// bodies are called); none for the datagram sources.
fn mocap_session_channel(
    r: &crate::record::Recorder,
    cfg: &DaemonConfig,
) -> Option<crate::record::Chan> {
    let kind = match cfg.mocap.source.kind {
        crate::mocap::ingest::SourceKind::Qtm => "qtm-rt",
        crate::mocap::ingest::SourceKind::Vrpn => "vrpn",
        _ => return None,
    };
    Some(r.channel(crate::record::Topic::json(
        format!("/mocap/{kind}/session"),
        "fieldpilot.MocapSession",
        crate::mocap::session::SESSION_SCHEMA,
    )))
}

/// The session recording, when `[record] enabled`: its `fieldpilot` metadata holds the whole
/// configuration (the API token left out), the version, and the clocks.
fn start_recorder(cfg: &DaemonConfig, base: Instant) -> Option<crate::record::Recorder> {
    if !cfg.record.enabled {
        tracing::info!("recording off ([record] enabled = false)");
        return None;
    }
    let mut shown = cfg.clone();
    if shown.api.token.is_some() {
        shown.api.token = Some("(set, not recorded)".into());
    }
    let mut meta = std::collections::BTreeMap::new();
    meta.insert("version".into(), env!("CARGO_PKG_VERSION").to_string());
    meta.insert(
        "format_version".into(),
        crate::record::FORMAT_VERSION.to_string(),
    );
    meta.insert(
        "config".into(),
        serde_json::to_string(&shown).unwrap_or_default(),
    );
    meta.insert(
        "clock".into(),
        "log time = wall_base_ns + (the loop's monotonic clock − its start)".into(),
    );
    meta.insert(
        "monotonic_base_ns".into(),
        monotonic_ns_at(base.into_std()).to_string(),
    );
    match crate::record::Recorder::start(&cfg.record, base.into_std(), meta) {
        Ok(r) => {
            let mut clocks = std::collections::BTreeMap::new();
            clocks.insert("wall_base_ns".into(), r.wall_base_ns().to_string());
            r.metadata("clocks", clocks);
            Some(r)
        }
        Err(e) => {
            tracing::error!(error = %e, "cannot start the recording thread: this session is not recorded");
            None
        }
    }
}

/// `CLOCK_MONOTONIC` at `at`, ns (the clock `Instant` reads on Linux).
fn monotonic_ns_at(at: std::time::Instant) -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; clock_gettime only writes it.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    if rc != 0 {
        return 0;
    }
    let now = ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64;
    let ago = std::time::Instant::now().saturating_duration_since(at);
    now.saturating_sub(ago.as_nanos() as u64)
}

/// What the scene channels draw that does not move: the geofence, each vehicle's P*.
fn scene_layout(cfg: &DaemonConfig) -> crate::record::foxglove::SceneInput {
    crate::record::foxglove::SceneInput {
        log_ns: 0,
        with_scene: true,
        bodies: Vec::new(),
        vehicles: cfg
            .vehicles
            .iter()
            .map(|v| crate::record::foxglove::SceneVehicle {
                name: v.body.clone().unwrap_or_else(|| v.name.clone()),
                goal: None,
                influence_m: v.gains.p_star,
            })
            .collect(),
        fence: cfg.geofence.map(|f| (f.min, f.max)),
    }
}

/// The scene (`/scene`) goes with every this many transform updates: its bodies move with `/tf`.
const SCENE_EVERY: u64 = 3;

/// Foxglove's scene channels, at most `hz` times a second while the world changes: every
/// body's transform and pose, and the scene (vehicles with their goals, obstacles, geofence).
/// The snapshot is copied here, on the main runtime; the writer thread formats it.
async fn record_scene(
    rec: crate::record::Recorder,
    mut world: watch::Receiver<WorldSnapshot>,
    status: watch::Receiver<Vec<tick::VehicleStatus>>,
    layout: crate::record::foxglove::SceneInput,
    hz: f64,
    cancel: CancellationToken,
) {
    use crate::record::foxglove::{SceneBody, SceneInput};
    let chan = rec.channel(crate::record::Topic::json(
        "/scene",
        "foxglove.SceneUpdate",
        crate::record::foxglove::SCENE_UPDATE_SCHEMA,
    ));
    let mut every = tokio::time::interval(Duration::from_secs_f64(1.0 / hz.max(1.0)));
    every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut last_seq = u64::MAX;
    let mut n = 0u64;
    loop {
        tokio::select! {
            _ = cancel.cancelled() => return,
            _ = every.tick() => {}
        }
        let mut input = SceneInput {
            log_ns: 0,
            with_scene: n.is_multiple_of(SCENE_EVERY),
            bodies: Vec::new(),
            vehicles: layout.vehicles.clone(),
            fence: layout.fence,
        };
        {
            let w = world.borrow_and_update();
            if w.seq == last_seq {
                continue;
            }
            last_seq = w.seq;
            input.bodies = w
                .bodies
                .iter()
                .map(|b| SceneBody {
                    name: b.key.clone(),
                    role: match b.role {
                        Some(Role::Vehicle) => "vehicle",
                        Some(Role::Target) => "target",
                        Some(Role::Obstacle) => "obstacle",
                        None => "unused",
                    },
                    pos: b.pos,
                    att: b.att,
                    radius_m: b.radius_m,
                    tracked: b.tracked,
                })
                .collect();
        }
        {
            let st = status.borrow();
            for (v, s) in input.vehicles.iter_mut().zip(st.iter()) {
                v.goal = s.goal;
            }
        }
        n += 1;
        let now = std::time::Instant::now();
        input.log_ns = rec.log_ns(now);
        chan.log(now, crate::record::Payload::Scene(Box::new(input)));
    }
}

/// What the web page draws that does not move (`GET /lab`).
fn lab_json(cfg: &DaemonConfig, token_required: bool) -> serde_json::Value {
    serde_json::json!({
        "geofence": cfg.geofence.map(|f| serde_json::json!({"min": f.min.to_array(), "max": f.max.to_array()})),
        "waypoints": cfg.waypoints,
        "rate_hz": cfg.rate_hz,
        "token_required": token_required,
        "mock": cfg.mock.enabled,
        "vehicles": cfg.vehicles.iter().map(|v| serde_json::json!({
            "name": v.name,
            "flavour": v.flavour,
            "controller": v.controller,
            "radius_m": v.radius_m,
            "influence_m": v.gains.p_star,
            "safe_distance_m": v.safe.r_safe,
            "gains": (v.controller == crate::control::epfc::ControllerKind::EpfcSafe).then(|| serde_json::json!({
                "lambda1": v.gains.lambda1,
                "damping_ratio": v.safe.damping_ratio,
                "lag_s": v.safe.lag_s,
                "plant_gain": v.safe.plant_gain,
                "eta3": v.gains.eta3,
            })),
        })).collect::<Vec<_>>(),
    })
}
