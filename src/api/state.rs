//! What the daemon hands the API: the supervisor, the world, the guard and the counters every
//! handler reads (built by `crate::daemon::start`).

use crate::mocap::world::WorldSnapshot;
use crate::supervisor::tick::Supervisor;
use tokio::sync::watch;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

/// The in-process mock lab's fault injection (`POST /api/v1/mock/faults`), for failsafe drills
/// without hardware.
#[derive(Clone, Default)]
pub struct MockLab {
    /// Mock vehicles by name.
    pub vehicles: Vec<(String, crate::mock::vehicle::FaultHandle)>,
    /// Bodies the rig reports untracked until a time (s since the daemon's base instant).
    pub hidden: std::sync::Arc<std::sync::Mutex<Vec<(String, f64)>>>,
    /// Every body the rig streams.
    pub bodies: Vec<String>,
}

/// What `run` hands the API. Axum clones it for every request and middleware layer, so
/// everything that grows with the vehicles is behind an `Arc` (deep copies of the lab JSON and
/// the name lists measured 13 % of the API's worker time at 250 vehicles).
#[derive(Clone)]
pub struct Running {
    pub supervisor: Supervisor,
    /// The vehicles' list as JSON, made once for each status the loop publishes.
    pub fleet: std::sync::Arc<std::sync::Mutex<super::FleetJson>>,
    pub world: watch::Receiver<WorldSnapshot>,
    /// `GET /world`'s JSON, shared by the requests and event streams of one moment.
    pub world_json: std::sync::Arc<std::sync::Mutex<super::WorldJson>>,
    pub base: Instant,
    pub token: Option<String>,
    /// What the web page draws that does not move: geofence, waypoints, the vehicles' radii and
    /// their controllers' influence distances.
    pub lab: std::sync::Arc<serde_json::Value>,
    /// Events that are not state (rejected commands), fanned out to every `/events` stream.
    pub notices: tokio::sync::broadcast::Sender<serde_json::Value>,
    /// The mock lab's fault injection (`None` against a real lab).
    pub mock: Option<std::sync::Arc<MockLab>>,
    /// Refused commands by error code.
    pub rejections: std::sync::Arc<std::sync::Mutex<std::collections::BTreeMap<String, u64>>>,
    /// Fires when the daemon stops (after landing): long-lived responses (SSE) end with it, so a
    /// connected web page cannot hold the shutdown up.
    pub stopping: CancellationToken,
    /// Host/Origin/content-type checks and their counters.
    pub guard: std::sync::Arc<super::guard::Guard>,
    /// Open `/events` streams, and the most allowed.
    pub event_streams: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    pub max_event_streams: usize,
    /// The loop thread's `SCHED_FIFO` priority, 0 when it runs at normal priority
    /// (`realtime_priority` unset, or refused by the OS).
    pub loop_realtime_priority: u8,
    /// How long mocap datagrams waited in their socket before the loop's thread read them.
    pub mocap_read_waits: std::sync::Arc<crate::timing::Samples>,
    /// How much later than the fastest frames mocap frames arrived, by the source's own clock.
    pub mocap_arrival_jitter: std::sync::Arc<crate::timing::Samples>,
    /// The session recording (`None`: `[record] enabled = false`, or its thread did not start).
    pub recorder: Option<crate::record::Recorder>,
    /// Each vehicle's in-flight identification: running, or its last answer
    /// (`POST/GET /vehicles/{name}/identify`).
    pub identify:
        std::sync::Arc<std::sync::Mutex<std::collections::BTreeMap<String, serde_json::Value>>>,
    /// Gains applied on request since the start, by vehicle (`POST/GET /vehicles/{name}/gains`).
    pub gains:
        std::sync::Arc<std::sync::Mutex<std::collections::BTreeMap<String, serde_json::Value>>>,
    /// The ROS 2 node's counters (`None`: `[ros2]` is off).
    pub ros2: Option<std::sync::Arc<Ros2Stats>>,
    /// Its `/api/requests` channel.
    pub requests_chan: Option<crate::record::Chan>,
}

/// What the ROS 2 node (`crate::ros2`) has done (`/metrics`: `fieldpilot_ros2_*`).
#[derive(Debug, Default)]
pub struct Ros2Stats {
    /// Samples written, all topics.
    pub published: std::sync::atomic::AtomicU64,
    /// Writes the DDS refused (counted, logged at most once a second).
    pub publish_errors: std::sync::atomic::AtomicU64,
    /// Goals taken and handed to the supervisor.
    pub goals: std::sync::atomic::AtomicU64,
    /// Goals refused before the supervisor (another frame, not finite, out of range).
    pub goals_refused: std::sync::atomic::AtomicU64,
    /// Goals a newer one replaced while the vehicle's previous goal was being applied.
    pub goals_superseded: std::sync::atomic::AtomicU64,
    /// Service calls answered, and those among them refused.
    pub service_calls: std::sync::atomic::AtomicU64,
    pub service_refused: std::sync::atomic::AtomicU64,
}
