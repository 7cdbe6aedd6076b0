//! The ROS 2 node's thread. It never runs on, or waits for, the control loop's thread: it
//! copies what the world and the loop publish (their `watch` channels, released before anything
//! is sent) and hands commands to the runtime, which answers on a channel the thread polls.
//!
//! Published (REP 103: ENU world, FLU body, metres, radians; stamps are ROS time, the
//! Unix epoch):
//! - `PREFIX/bodies/<body>/pose` (`geometry_msgs/PoseStamped`) for every tracked body, stamped
//!   with its capture time, and `/tf` (`tf2_msgs/TFMessage`, world → `<body>`);
//! - `PREFIX/<vehicle>/odom` (`nav_msgs/Odometry`: the pose in the world, the velocity in the
//!   body), `PREFIX/<vehicle>/setpoint` (`geometry_msgs/TwistStamped`, the velocity sent, world
//!   axes), and `/diagnostics` (`diagnostic_msgs/DiagnosticArray`, once a second: the state,
//!   both modes, armed, failsafe, link).
//!
//! Taken: `PREFIX/<vehicle>/goal` (`geometry_msgs/PoseStamped`, world frame → track that
//! point) and the `std_srvs/Trigger` services `PREFIX/<vehicle>/{takeoff,land,hover}`.

use super::msg::{self, Header, Time};
use super::{token_of, Ros2Config, ServiceMapping};
use crate::api::{Ros2Stats, Running};
use crate::geometry::Vec3;
use crate::supervisor::tick::{Operator, Target, TrackSpec, VehicleStatus};
use ros2_client::rustdds::policy::{Durability, History, Reliability};
use ros2_client::rustdds::{self, QosPolicies, QosPolicyBuilder};
use ros2_client::{
    AService, Context, ContextOptions, MessageTypeName, Name, Node, NodeName, NodeOptions,
    Publisher, Server, ServiceTypeName, Subscription,
};
use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};
use tokio_util::sync::CancellationToken;

/// `/tf`'s history depth at least (tf2's convention).
const TF_DEPTH: u16 = 100;

/// The most samples taken from one reader in one pass of the node's loop.
const TAKE_BUDGET: usize = 10_000;

type Trigger = AService<msg::TriggerRequest, msg::TriggerResponse>;

/// A `std_srvs/Trigger` request as rmw_cyclonedds lays it out: its header (the client's id and
/// the call's sequence number, which the reply echoes; rmw_cyclonedds' `cdds_request_header_t`)
/// before the request's one placeholder byte.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
struct CycloneTriggerRequest {
    client: u64,
    seq: i64,
    structure_needs_at_least_one_member: u8,
}

/// The reply: the request's header echoed, then the response.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
struct CycloneTriggerReply {
    client: u64,
    seq: i64,
    success: bool,
    message: String,
}

/// A Trigger service's two topics. With `cyclone`, its own DDS reader and writer: ros2-client's
/// Cyclone mapping answers with part of the request writer's GUID where rmw_cyclonedds' client
/// matches the header's id it sent, so its replies would never reach a ROS 2 client
/// (ros2-client 0.10 `service/wrappers.rs`, "This seems to be completely wrong"). With
/// `enhanced`, ros2-client's server (the sample identity in the inline QoS, as Fast DDS).
/// The reader and writer are the node's (made through it), so `ros_discovery_info` lists them
/// with the node's topics, as rmw lists a service's.
enum TriggerServer {
    Cyclone {
        requests: Subscription<CycloneTriggerRequest>,
        replies: Publisher<CycloneTriggerReply>,
    },
    Enhanced(Server<Trigger>),
}

/// Who a reply goes to.
enum CallId {
    Cyclone { client: u64, seq: i64 },
    Enhanced(ros2_client::service::RmwRequestId),
}

impl TriggerServer {
    fn cyclone(
        node: &mut Node,
        dp: &rustdds::DomainParticipant,
        topic: &str,
        qos: &QosPolicies,
    ) -> anyhow::Result<TriggerServer> {
        let e = |what: &str, err: rustdds::dds::CreateError| {
            anyhow::anyhow!("ros2: service {topic}: {what}: {err:?}")
        };
        let rq = dp
            .create_topic(
                format!("rq{topic}Request"),
                "std_srvs::srv::dds_::Trigger_Request_".into(),
                qos,
                rustdds::TopicKind::NoKey,
            )
            .map_err(|x| e("request topic", x))?;
        let rr = dp
            .create_topic(
                format!("rr{topic}Reply"),
                "std_srvs::srv::dds_::Trigger_Response_".into(),
                qos,
                rustdds::TopicKind::NoKey,
            )
            .map_err(|x| e("reply topic", x))?;
        Ok(TriggerServer::Cyclone {
            requests: node
                .create_subscription(&rq, Some(qos.clone()))
                .map_err(|x| e("reader", x))?,
            replies: node
                .create_publisher(&rr, Some(qos.clone()))
                .map_err(|x| e("writer", x))?,
        })
    }

    /// The next request, if one waits (`Err`: one that did not decode).
    fn next(&mut self) -> Result<Option<CallId>, String> {
        match self {
            TriggerServer::Cyclone { requests, .. } => match requests.take() {
                Ok(Some((r, _))) => Ok(Some(CallId::Cyclone {
                    client: r.client,
                    seq: r.seq,
                })),
                Ok(None) => Ok(None),
                Err(e) => Err(format!("{e:?}")),
            },
            TriggerServer::Enhanced(s) => match s.receive_request() {
                Ok(Some((id, _))) => Ok(Some(CallId::Enhanced(id))),
                Ok(None) => Ok(None),
                Err(e) => Err(format!("{e:?}")),
            },
        }
    }

    fn reply(&self, id: CallId, r: msg::TriggerResponse) -> Result<(), String> {
        match (self, id) {
            (TriggerServer::Cyclone { replies, .. }, CallId::Cyclone { client, seq }) => replies
                .publish(CycloneTriggerReply {
                    client,
                    seq,
                    success: r.success,
                    message: r.message,
                })
                .map_err(|e| format!("{e:?}")),
            (TriggerServer::Enhanced(s), CallId::Enhanced(id)) => {
                s.send_response(id, r).map_err(|e| format!("{e:?}"))
            }
            _ => Err("a reply for another mapping".into()),
        }
    }
}

/// One vehicle's entities.
struct VehicleIo {
    name: String,
    /// Its mocap body's key in the world.
    body: String,
    odom: Publisher<msg::Odometry>,
    setpoint: Publisher<msg::TwistStamped>,
    /// `None` without `[ros2] commands`.
    goal: Option<Subscription<msg::PoseStamped>>,
    goal_path: String,
    services: Vec<(Operator, String, TriggerServer)>,
    last_odom_t: f64,
    last_steps: u64,
    goal_in_flight: bool,
    goal_pending: Option<Vec3>,
}

/// What the runtime answers for a command the node handed it.
enum Done {
    Goal {
        vehicle: usize,
    },
    Service {
        vehicle: usize,
        service: usize,
        id: CallId,
        answer: Result<serde_json::Value, crate::api::Refused>,
    },
}

/// Starts the node: its participant, publishers, subscriptions and services are made here, so
/// a DDS that cannot start is the daemon's start-up error.
///
/// They are made on the node's own thread, which first puts itself under `SCHED_BATCH` (no
/// privilege needed): the threads RustDDS starts for the participant inherit it, so none of
/// them preempts the control loop's thread when it wakes (on two cores a woken DDS thread
/// otherwise took the core from a step in progress: the step's wall-time p99 rose by a third
/// with its CPU time unchanged, docs/performance.md).
pub fn start(
    cfg: &Ros2Config,
    vehicles: &[(String, String)],
    st: Running,
    stats: Arc<Ros2Stats>,
    cancel: CancellationToken,
) -> anyhow::Result<std::thread::JoinHandle<()>> {
    let handle = tokio::runtime::Handle::current();
    let (made_tx, made_rx) = mpsc::sync_channel::<anyhow::Result<()>>(1);
    let (cfg2, vehicles) = (cfg.clone(), vehicles.to_vec());
    let thread = std::thread::Builder::new()
        .name("ros2".into())
        .spawn(move || {
            if let Err(e) = crate::timing::set_batch() {
                tracing::info!("ros2: the node's threads stay under normal scheduling: {e}");
            }
            match make(&cfg2, &vehicles, &st, stats) {
                Ok(mut state) => {
                    let _ = made_tx.send(Ok(()));
                    state.run(st, handle, cancel);
                }
                Err(e) => {
                    let _ = made_tx.send(Err(e));
                }
            }
        })?;
    made_rx
        .recv()
        .map_err(|_| anyhow::anyhow!("ros2: the node's thread ended while starting"))??;
    tracing::info!(
        node = format!("{}", cfg.prefix()),
        domain_id = cfg.domain_id,
        commands = cfg.commands,
        "ros2: the node is up (commands: goals and take-off/land/hover services, when true)"
    );
    Ok(thread)
}

/// The participant, the node and its entities, and the thread that spins its discovery.
fn make(
    cfg: &Ros2Config,
    vehicles: &[(String, String)],
    st: &Running,
    stats: Arc<Ros2Stats>,
) -> anyhow::Result<NodeState> {
    let context = Context::with_options(ContextOptions::new().domain_id(cfg.domain_id))
        .map_err(|e| anyhow::anyhow!("ros2: cannot start the DDS participant: {e:?}"))?;
    let mut node = context
        .new_node(
            NodeName::new(&cfg.namespace, &cfg.node_name)
                .map_err(|e| anyhow::anyhow!("ros2: node name: {e:?}"))?,
            NodeOptions::new().enable_rosout(false),
        )
        .map_err(|e| anyhow::anyhow!("ros2: cannot make the node: {e:?}"))?;
    let qos = qos(cfg.qos_depth);
    let prefix = cfg.prefix();
    // `/tf` is reliable, volatile, depth 100 by convention (tf2's own broadcaster).
    let tf = publisher(
        &mut node,
        "/",
        "tf",
        ("tf2_msgs", "TFMessage"),
        &self::qos(cfg.qos_depth.max(TF_DEPTH)),
    )?;
    let diagnostics = publisher(
        &mut node,
        "/",
        "diagnostics",
        ("diagnostic_msgs", "DiagnosticArray"),
        &qos,
    )?;
    let mut io = Vec::new();
    for (name, body) in vehicles {
        io.push(vehicle_io(
            &mut node,
            &context.domain_participant(),
            cfg,
            &prefix,
            name,
            body,
            &qos,
        )?);
    }
    let spinner = node
        .spinner()
        .map_err(|e| anyhow::anyhow!("ros2: spinner: {e:?}"))?;
    std::thread::Builder::new()
        .name("ros2-spin".into())
        .spawn(move || {
            if let Err(e) = futures::executor::block_on(spinner.spin()) {
                tracing::warn!("ros2: the node's discovery thread ended: {e:?}");
            }
        })?;
    Ok(NodeState {
        cfg: cfg.clone(),
        prefix,
        node,
        tf,
        diagnostics,
        bodies: HashMap::new(),
        vehicles: io,
        qos,
        stats,
        wall_at_base: unix_now() - st.base.elapsed().as_secs_f64(),
        errors: RateLimit::default(),
    })
}

/// Reliable (so best-effort and reliable readers both match), volatile, keep-last `depth`.
fn qos(depth: u16) -> QosPolicies {
    QosPolicyBuilder::new()
        .reliability(Reliability::Reliable {
            max_blocking_time: rustdds::Duration::from_millis(0),
        })
        .durability(Durability::Volatile)
        .history(History::KeepLast {
            depth: depth as i32,
        })
        .build()
}

fn publisher<M: serde::Serialize>(
    node: &mut Node,
    ns: &str,
    base: &str,
    ty: (&str, &str),
    qos: &QosPolicies,
) -> anyhow::Result<Publisher<M>> {
    let name =
        Name::new(ns, base).map_err(|e| anyhow::anyhow!("ros2: topic {ns}/{base}: {e:?}"))?;
    let topic = node
        .create_topic(&name, MessageTypeName::new(ty.0, ty.1), qos)
        .map_err(|e| anyhow::anyhow!("ros2: topic {name}: {e:?}"))?;
    node.create_publisher(&topic, None)
        .map_err(|e| anyhow::anyhow!("ros2: publisher {name}: {e:?}"))
}

fn vehicle_io(
    node: &mut Node,
    dp: &rustdds::DomainParticipant,
    cfg: &Ros2Config,
    prefix: &str,
    name: &str,
    body: &str,
    qos: &QosPolicies,
) -> anyhow::Result<VehicleIo> {
    let ns = format!("{prefix}/{name}");
    let (goal, services) = if cfg.commands {
        let (g, s) = vehicle_commands(node, dp, cfg, &ns, qos)?;
        (Some(g), s)
    } else {
        (None, Vec::new())
    };
    Ok(VehicleIo {
        name: name.to_string(),
        body: body.to_string(),
        odom: publisher(node, &ns, "odom", ("nav_msgs", "Odometry"), qos)?,
        setpoint: publisher(
            node,
            &ns,
            "setpoint",
            ("geometry_msgs", "TwistStamped"),
            qos,
        )?,
        goal,
        goal_path: format!("{ns}/goal"),
        services,
        last_odom_t: f64::NEG_INFINITY,
        last_steps: 0,
        goal_in_flight: false,
        goal_pending: None,
    })
}

type Commands = (
    Subscription<msg::PoseStamped>,
    Vec<(Operator, String, TriggerServer)>,
);

/// A vehicle's goal subscription and Trigger services (`[ros2] commands`).
fn vehicle_commands(
    node: &mut Node,
    dp: &rustdds::DomainParticipant,
    cfg: &Ros2Config,
    ns: &str,
    qos: &QosPolicies,
) -> anyhow::Result<Commands> {
    let goal_name =
        Name::new(ns, "goal").map_err(|e| anyhow::anyhow!("ros2: topic {ns}/goal: {e:?}"))?;
    let goal_topic = node
        .create_topic(
            &goal_name,
            MessageTypeName::new("geometry_msgs", "PoseStamped"),
            qos,
        )
        .map_err(|e| anyhow::anyhow!("ros2: topic {goal_name}: {e:?}"))?;
    let goal = node
        .create_subscription(&goal_topic, None)
        .map_err(|e| anyhow::anyhow!("ros2: subscription {goal_name}: {e:?}"))?;
    let mut services = Vec::new();
    for (op, what) in [
        (
            Operator::Takeoff {
                altitude_m: cfg.takeoff_altitude_m,
            },
            "takeoff",
        ),
        (Operator::Land, "land"),
        (Operator::Hover, "hover"),
    ] {
        let path = format!("{ns}/{what}");
        let server = match cfg.service_mapping {
            ServiceMapping::Cyclone => TriggerServer::cyclone(node, dp, &path, qos)?,
            ServiceMapping::Enhanced => {
                let sname = Name::new(ns, what)
                    .map_err(|e| anyhow::anyhow!("ros2: service {path}: {e:?}"))?;
                TriggerServer::Enhanced(
                    node.create_server::<Trigger>(
                        ros2_client::ServiceMapping::Enhanced,
                        &sname,
                        &ServiceTypeName::new("std_srvs", "Trigger"),
                        qos.clone(),
                        qos.clone(),
                    )
                    .map_err(|e| anyhow::anyhow!("ros2: service {path}: {e:?}"))?,
                )
            }
        };
        services.push((op, path, server));
    }
    Ok((goal, services))
}

fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// At most one log line a second per kind; the rest are counted.
#[derive(Default)]
struct RateLimit {
    last: HashMap<&'static str, Instant>,
}

impl RateLimit {
    fn allow(&mut self, kind: &'static str) -> bool {
        let now = Instant::now();
        match self.last.get(kind) {
            Some(t) if now.duration_since(*t) < Duration::from_secs(1) => false,
            _ => {
                self.last.insert(kind, now);
                true
            }
        }
    }
}

/// What a vehicle's setpoint topic needs of its status.
struct StepCopy {
    name: std::sync::Arc<str>,
    control_steps: u64,
    setpoint: Option<Vec3>,
}

/// A body as copied out of the world (the borrow is released before anything is sent).
struct BodyCopy {
    key: String,
    pos: Vec3,
    vel: Vec3,
    att: crate::geometry::Quat,
    t_s: f64,
    captured_s: f64,
    tracked: bool,
}

struct NodeState {
    cfg: Ros2Config,
    prefix: String,
    node: Node,
    tf: Publisher<msg::TfMessage>,
    diagnostics: Publisher<msg::DiagnosticArray>,
    /// Per body key: its pose publisher, and the mocap time last published.
    bodies: HashMap<String, (Publisher<msg::PoseStamped>, f64)>,
    vehicles: Vec<VehicleIo>,
    qos: QosPolicies,
    stats: Arc<Ros2Stats>,
    /// The Unix time of the daemon's base instant, s: capture times become ROS stamps with it.
    wall_at_base: f64,
    errors: RateLimit,
}

impl NodeState {
    fn run(&mut self, st: Running, handle: tokio::runtime::Handle, cancel: CancellationToken) {
        let mut world = st.world.clone();
        let mut status_rx = st.supervisor.status.clone();
        let (done_tx, done_rx) = mpsc::channel::<Done>();
        let mut next_diag = Instant::now();
        while !cancel.is_cancelled() {
            let ended = handle.block_on(async {
                tokio::select! {
                    r = world.changed() => r.is_err(),
                    r = status_rx.changed() => r.is_err(),
                    _ = tokio::time::sleep(Duration::from_millis(10)) => false,
                    _ = cancel.cancelled() => true,
                }
            });
            if ended {
                break;
            }
            let bodies = copy_bodies(&mut world);
            self.publish_bodies(&bodies);
            // The loop publishes its status every step and waits for readers to let go: only
            // what the setpoints need is copied here (a name is a reference count), the whole
            // status once a second for the diagnostics.
            let steps: Vec<StepCopy> = status_rx
                .borrow_and_update()
                .iter()
                .map(|s| StepCopy {
                    name: s.name.clone(),
                    control_steps: s.control_steps,
                    setpoint: s.setpoint,
                })
                .collect();
            self.publish_vehicles(&bodies, &steps);
            if Instant::now() >= next_diag {
                next_diag += Duration::from_secs(1);
                let status: Vec<VehicleStatus> = status_rx.borrow().clone();
                self.publish_diagnostics(&status);
            }
            while let Ok(d) = done_rx.try_recv() {
                self.finish(d, &st, &handle, &done_tx);
            }
            self.take_goals(&st, &handle, &done_tx);
            self.take_calls(&st, &handle, &done_tx);
        }
        self.node.stop_spinner();
        tracing::info!("ros2: the node stopped");
    }

    fn stamp(&self, caller_s: f64) -> Time {
        Time::from_unix_s(self.wall_at_base + caller_s)
    }

    fn header(&self, caller_s: f64) -> Header {
        Header {
            stamp: self.stamp(caller_s),
            frame_id: self.cfg.frame_id.clone(),
        }
    }

    fn wrote<E: std::fmt::Debug>(&mut self, topic: &str, r: Result<(), E>) {
        match r {
            Ok(()) => {
                self.stats.published.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => {
                self.stats.publish_errors.fetch_add(1, Ordering::Relaxed);
                if self.errors.allow("publish") {
                    tracing::warn!(topic, "ros2: a write failed (counted): {e:?}");
                }
            }
        }
    }

    /// Every tracked body with a sample newer than the last published: its pose, and one `/tf`
    /// message holding them all. An untracked body publishes nothing.
    fn publish_bodies(&mut self, bodies: &[BodyCopy]) {
        let mut tf = msg::TfMessage::default();
        for b in bodies {
            if !b.tracked || !b.pos.iter().all(|c| c.is_finite()) {
                continue;
            }
            if !self.bodies.contains_key(&b.key) {
                let ns = format!("{}/bodies/{}", self.prefix, token_of(&b.key));
                match publisher(
                    &mut self.node,
                    &ns,
                    "pose",
                    ("geometry_msgs", "PoseStamped"),
                    &self.qos,
                ) {
                    Ok(p) => {
                        self.bodies.insert(b.key.clone(), (p, f64::NEG_INFINITY));
                    }
                    Err(e) => {
                        if self.errors.allow("body") {
                            tracing::warn!("ros2: no topic for body {:?}: {e}", b.key);
                        }
                        continue;
                    }
                }
            }
            let header = self.header(b.captured_s);
            let pose = msg::pose(b.pos, &b.att);
            let Some((p, last)) = self.bodies.get_mut(&b.key) else {
                continue;
            };
            if b.t_s <= *last {
                continue;
            }
            *last = b.t_s;
            let r = p
                .publish(msg::PoseStamped {
                    header: header.clone(),
                    pose,
                })
                .map_err(|e| format!("{e:?}"));
            tf.transforms.push(msg::TransformStamped {
                header,
                child_frame_id: token_of(&b.key),
                transform: msg::Transform {
                    translation: pose.position,
                    rotation: pose.orientation,
                },
            });
            self.wrote("pose", r);
        }
        if !tf.transforms.is_empty() {
            let r = self.tf.publish(tf).map_err(|e| format!("{e:?}"));
            self.wrote("/tf", r);
        }
    }

    fn publish_vehicles(&mut self, bodies: &[BodyCopy], status: &[StepCopy]) {
        let now_s = unix_now() - self.wall_at_base;
        let mut results = Vec::new();
        for v in &mut self.vehicles {
            if let Some(b) = bodies.iter().find(|b| b.key == v.body) {
                if b.tracked && b.t_s > v.last_odom_t {
                    v.last_odom_t = b.t_s;
                    let odom = msg::Odometry {
                        header: Header {
                            stamp: Time::from_unix_s(self.wall_at_base + b.captured_s),
                            frame_id: self.cfg.frame_id.clone(),
                        },
                        child_frame_id: token_of(&v.body),
                        pose: msg::PoseWithCovariance {
                            pose: msg::pose(b.pos, &b.att),
                            covariance: msg::Covariance::default(),
                        },
                        twist: msg::TwistWithCovariance {
                            twist: msg::Twist {
                                linear: msg::flu_of(&b.att, b.vel),
                                angular: msg::Xyz::default(),
                            },
                            covariance: msg::Covariance::default(),
                        },
                    };
                    results.push(("odom", v.odom.publish(odom).map_err(|e| format!("{e:?}"))));
                }
            }
            let Some(s) = status.iter().find(|s| *s.name == *v.name) else {
                continue;
            };
            if s.control_steps == v.last_steps {
                continue;
            }
            v.last_steps = s.control_steps;
            if let Some(sp) = s.setpoint {
                let m = msg::TwistStamped {
                    header: Header {
                        stamp: Time::from_unix_s(self.wall_at_base + now_s),
                        frame_id: self.cfg.frame_id.clone(),
                    },
                    twist: msg::Twist {
                        linear: msg::enu(sp),
                        angular: msg::Xyz::default(),
                    },
                };
                results.push((
                    "setpoint",
                    v.setpoint.publish(m).map_err(|e| format!("{e:?}")),
                ));
            }
        }
        for (t, r) in results {
            self.wrote(t, r);
        }
    }

    fn publish_diagnostics(&mut self, status: &[VehicleStatus]) {
        let now_s = unix_now() - self.wall_at_base;
        let m = msg::DiagnosticArray {
            header: self.header(now_s),
            status: status.iter().map(diagnostic).collect(),
        };
        let r = self.diagnostics.publish(m).map_err(|e| format!("{e:?}"));
        self.wrote("/diagnostics", r);
    }

    /// Every goal waiting on each vehicle's topic: refused ones counted and logged, and the
    /// newest good one applied (one at a time per vehicle: a flood is coalesced, never queued).
    fn take_goals(
        &mut self,
        st: &Running,
        handle: &tokio::runtime::Handle,
        done: &mpsc::Sender<Done>,
    ) {
        for i in 0..self.vehicles.len() {
            // At most this many a pass (a reader that kept failing would never run dry).
            let mut budget = TAKE_BUDGET;
            while let Some(goal) = self.vehicles[i].goal.as_ref().filter(|_| budget > 0) {
                budget -= 1;
                let m = match goal.take() {
                    Ok(Some((m, _))) => m,
                    Ok(None) => break,
                    Err(e) => {
                        self.refuse_goal(i, &format!("undecodable: {e:?}"));
                        continue;
                    }
                };
                match self.goal_point(&m) {
                    Ok(p) => {
                        if self.vehicles[i].goal_pending.replace(p).is_some() {
                            self.stats.goals_superseded.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    Err(why) => self.refuse_goal(i, &why),
                }
            }
            let v = &mut self.vehicles[i];
            if v.goal_in_flight {
                continue;
            }
            let Some(p) = v.goal_pending.take() else {
                continue;
            };
            v.goal_in_flight = true;
            self.stats.goals.fetch_add(1, Ordering::Relaxed);
            let (st, tx, name, path) = (
                st.clone(),
                done.clone(),
                v.name.clone(),
                v.goal_path.clone(),
            );
            handle.spawn(async move {
                let op = Operator::Track(TrackSpec {
                    target: Target::Point([p.x, p.y, p.z]),
                    standoff_m: 0.0,
                    face_target: false,
                });
                let _ = crate::api::external(&st, "ros2", &path, &name, op).await;
                let _ = tx.send(Done::Goal { vehicle: i });
            });
        }
    }

    /// A goal's point in NED, or why it is refused.
    fn goal_point(&self, m: &msg::PoseStamped) -> Result<Vec3, String> {
        if m.header.frame_id != self.cfg.frame_id {
            return Err(format!(
                "frame_id {:?} is not the world frame {:?}",
                m.header.frame_id, self.cfg.frame_id
            ));
        }
        let p = m.pose.position;
        if ![p.x, p.y, p.z].iter().all(|c| c.is_finite()) {
            return Err("the position is not finite".into());
        }
        if [p.x, p.y, p.z]
            .iter()
            .any(|c| c.abs() > crate::api::POINT_LIMIT_M)
        {
            return Err(format!(
                "the position is more than {} m out",
                crate::api::POINT_LIMIT_M
            ));
        }
        Ok(msg::ned(&p))
    }

    fn refuse_goal(&mut self, i: usize, why: &str) {
        self.stats.goals_refused.fetch_add(1, Ordering::Relaxed);
        if self.errors.allow("goal") {
            tracing::warn!(
                vehicle = self.vehicles[i].name,
                topic = self.vehicles[i].goal_path,
                "ros2: goal refused (counted; at most one line a second): {why}"
            );
        }
    }

    fn take_calls(
        &mut self,
        st: &Running,
        handle: &tokio::runtime::Handle,
        done: &mpsc::Sender<Done>,
    ) {
        let mut bad = 0u64;
        for (i, v) in self.vehicles.iter_mut().enumerate() {
            for (k, (op, path, server)) in v.services.iter_mut().enumerate() {
                for _ in 0..TAKE_BUDGET {
                    let id = match server.next() {
                        Ok(Some(id)) => id,
                        Ok(None) => break,
                        Err(e) => {
                            bad += 1;
                            if self.errors.allow("request") {
                                tracing::warn!(
                                    service = *path,
                                    "ros2: a request did not decode (counted): {e}"
                                );
                            }
                            continue;
                        }
                    };
                    let (st, tx, name, path) =
                        (st.clone(), done.clone(), v.name.clone(), path.clone());
                    let op = match op {
                        Operator::Takeoff { altitude_m } => Operator::Takeoff {
                            altitude_m: *altitude_m,
                        },
                        Operator::Land => Operator::Land,
                        _ => Operator::Hover,
                    };
                    handle.spawn(async move {
                        let answer = crate::api::external(&st, "ros2", &path, &name, op).await;
                        let _ = tx.send(Done::Service {
                            vehicle: i,
                            service: k,
                            id,
                            answer,
                        });
                    });
                }
            }
        }
        self.stats.service_refused.fetch_add(bad, Ordering::Relaxed);
    }

    fn finish(
        &mut self,
        d: Done,
        st: &Running,
        handle: &tokio::runtime::Handle,
        done: &mpsc::Sender<Done>,
    ) {
        match d {
            Done::Goal { vehicle } => {
                self.vehicles[vehicle].goal_in_flight = false;
                // A goal that came in meanwhile goes now.
                self.take_goals(st, handle, done);
            }
            Done::Service {
                vehicle,
                service,
                id,
                answer,
            } => {
                self.stats.service_calls.fetch_add(1, Ordering::Relaxed);
                let resp = match answer {
                    Ok(v) => msg::TriggerResponse {
                        success: true,
                        message: format!(
                            "accepted; the vehicle is {}",
                            v["mode"].as_str().unwrap_or("?")
                        ),
                    },
                    Err(r) => {
                        self.stats.service_refused.fetch_add(1, Ordering::Relaxed);
                        msg::TriggerResponse {
                            success: false,
                            message: format!("{}: {}", r.code, r.message),
                        }
                    }
                };
                let server = &self.vehicles[vehicle].services[service].2;
                if let Err(e) = server.reply(id, resp) {
                    if self.errors.allow("reply") {
                        tracing::warn!("ros2: a service reply failed: {e:?}");
                    }
                }
            }
        }
    }
}

fn copy_bodies(
    world: &mut tokio::sync::watch::Receiver<crate::mocap::world::WorldSnapshot>,
) -> Vec<BodyCopy> {
    let w = world.borrow_and_update();
    w.bodies
        .iter()
        .map(|b| BodyCopy {
            key: b.key.clone(),
            pos: b.pos,
            vel: b.vel,
            att: b.att,
            t_s: b.t_s,
            captured_s: b.captured_s,
            tracked: b.tracked,
        })
        .collect()
}

/// A vehicle's `diagnostic_msgs/DiagnosticStatus`: OK while connected and free of failsafes,
/// WARN after a failsafe, ERROR with no link.
fn diagnostic(s: &VehicleStatus) -> msg::DiagnosticStatus {
    let mode = serde_json::to_value(s.mode)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default();
    let failsafe = s
        .failsafe
        .as_ref()
        .and_then(|f| serde_json::to_value(f).ok())
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default();
    let (level, message) = if !s.connected {
        (msg::DIAG_ERROR, "no link".to_string())
    } else if !failsafe.is_empty() {
        (msg::DIAG_WARN, format!("{mode} (failsafe: {failsafe})"))
    } else {
        (msg::DIAG_OK, mode.clone())
    };
    let kv = |k: &str, v: String| msg::KeyValue {
        key: k.into(),
        value: v,
    };
    let opt = |v: Option<f64>| v.map(|x| format!("{x:.3}")).unwrap_or_default();
    msg::DiagnosticStatus {
        level,
        name: format!("fieldpilot: {}", s.name),
        message,
        hardware_id: s.name.to_string(),
        values: vec![
            kv("mode", mode),
            kv(
                "vehicle_mode",
                s.vehicle_mode.as_deref().unwrap_or("").to_string(),
            ),
            kv("armed", s.armed.to_string()),
            kv("failsafe", failsafe),
            kv("connected", s.connected.to_string()),
            kv("loss_pct", format!("{:.1}", s.loss_pct)),
            kv("mocap_age_s", opt(s.mocap_age_s)),
            kv("heartbeat_age_s", opt(s.heartbeat_age_s)),
            kv("battery_v", opt(s.battery_v)),
        ],
    }
}
