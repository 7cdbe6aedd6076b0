//! The socket tasks: datagrams in, decoded at the edge, fed to the [`World`], published as a
//! [`WorldSnapshot`] on a `watch` (latest value, never a queue). A bad datagram is counted and
//! dropped; nothing a sender does can stop the task.
//!
//! NatNet unicast follows the SDK clients: NAT_CONNECT from an ephemeral socket to the server's
//! command port, SERVERINFO gives the version, frames arrive on the same socket, NAT_KEEPALIVE
//! every second, MODELDEF re-requested when the frame parameters say models changed or an unknown
//! id appears. With no packet for `server_timeout_s` the client reconnects (a restarted Motive).
//! Motive sends its unicast frames *from its data socket* (source port = the DataPort it
//! advertises in SERVERINFO, 1511 by default) while its replies come from the command port, so the
//! command socket accepts both ports of the server's IP and nothing else (PROTOCOLS.md A1).
//! With `multicast`, frames are read from a socket bound to the data port that joined the group
//! (SO_REUSEADDR, so other clients on this machine can read the same group), again only from the
//! server's IP.

use super::natnet::{self, msg, Frame, ModelName, Version};
use super::world::{World, WorldSnapshot};
use super::{json, BodySample, MocapFrame};
use crate::geometry::{AxisMap, UpAxis, Vec3};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::net::{Ipv4Addr, SocketAddr};
use std::time::Duration;
use tokio::net::UdpSocket;
use tokio::sync::watch;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

/// Where the mocap data comes from (`[mocap]` in the daemon's config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SourceConfig {
    /// `natnet`, `json`, `qtm` or `vrpn`.
    pub kind: SourceKind,
    /// NatNet: the server's command address (Motive: port 1510). QTM: its little-endian RT
    /// port (22223). VRPN: the server's port (3883).
    pub server: SocketAddr,
    /// Local address to bind (NatNet: the command socket; json: where datagrams arrive; QTM:
    /// the UDP socket QTM streams 6D frames to).
    pub bind: SocketAddr,
    /// NatNet: ask the server for this bitstream version (`None`: the server's).
    pub version: Option<String>,
    /// NatNet multicast: join this group and read frames on `data_port`.
    pub multicast: Option<MulticastConfig>,
    /// The mocap's up axis (default: `y` for NatNet — Motive's default — and VRPN, `z` for
    /// QTM) and yaw offset (degrees).
    pub up_axis: Option<UpAxis>,
    pub yaw_offset_deg: f64,
    /// Reconnect after this long without a packet from the server, s (json: re-pin a silent
    /// first sender after this long).
    pub server_timeout_s: f64,
    /// json: the only senders taken, as `"IP"` or `"IP:PORT"`. Empty (default): the first sender
    /// of a valid datagram is pinned, and another is taken only after it has been silent for
    /// `server_timeout_s` (a restarted bridge). Datagrams from anyone else are counted
    /// (`mocap.foreign_datagrams`) and dropped.
    pub allow: Vec<String>,
    /// VRPN: the sensor of each tracker to read (0 for Motive's and Vicon Tracker's rigid
    /// bodies).
    pub sensor: i32,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SourceKind {
    Natnet,
    Json,
    /// Qualisys Track Manager's real-time protocol.
    Qtm,
    /// A VRPN tracker server (Vicon Tracker, Motive, NOKOV, `vrpn_server`).
    Vrpn,
}

impl SourceKind {
    /// The up axis a rig of this kind streams unless configured otherwise.
    pub fn default_up_axis(self) -> UpAxis {
        match self {
            SourceKind::Qtm => UpAxis::Z,
            _ => UpAxis::Y,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MulticastConfig {
    #[serde(default = "default_group")]
    pub group: Ipv4Addr,
    #[serde(default = "default_interface")]
    pub interface: Ipv4Addr,
    #[serde(default = "default_data_port")]
    pub data_port: u16,
}

fn default_group() -> Ipv4Addr {
    Ipv4Addr::new(239, 255, 42, 99)
}
fn default_interface() -> Ipv4Addr {
    Ipv4Addr::UNSPECIFIED
}
fn default_data_port() -> u16 {
    1511
}

impl Default for SourceConfig {
    fn default() -> Self {
        SourceConfig {
            kind: SourceKind::Natnet,
            server: SocketAddr::from(([127, 0, 0, 1], 1510)),
            bind: SocketAddr::from(([0, 0, 0, 0], 0)),
            version: None,
            multicast: None,
            up_axis: None,
            yaw_offset_deg: 0.0,
            server_timeout_s: 2.0,
            allow: Vec::new(),
            sensor: 0,
        }
    }
}

impl SourceConfig {
    pub fn axis_map(&self) -> AxisMap {
        AxisMap {
            up: self.up_axis.unwrap_or(self.kind.default_up_axis()),
            yaw_offset: self.yaw_offset_deg.to_radians(),
        }
    }

    pub fn requested_version(&self) -> Result<Option<Version>, String> {
        self.version.as_deref().map(str::parse).transpose()
    }

    /// The `allow` list, parsed.
    pub fn allowed_senders(&self) -> Result<Vec<Sender>, String> {
        self.allow.iter().map(|a| Sender::parse(a)).collect()
    }
}

/// An allowed `fieldpilot-json` sender: a host, or a host and port.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sender {
    Host(std::net::IpAddr),
    Exact(SocketAddr),
}

impl Sender {
    pub fn parse(s: &str) -> Result<Sender, String> {
        if let Ok(a) = s.parse::<SocketAddr>() {
            return Ok(Sender::Exact(a));
        }
        s.parse::<std::net::IpAddr>()
            .map(Sender::Host)
            .map_err(|_| {
                format!(
                    "{s:?}: an IP address or IP:PORT, e.g. \"192.168.1.20\" or \"127.0.0.1:5006\""
                )
            })
    }

    pub fn matches(&self, from: SocketAddr) -> bool {
        match self {
            Sender::Host(ip) => from.ip().to_canonical() == ip.to_canonical(),
            Sender::Exact(a) => same_host(from, *a) && from.port() == a.port(),
        }
    }
}

/// Which `fieldpilot-json` senders are believed (see [`SourceConfig::allow`]).
pub struct JsonSenders {
    allow: Vec<Sender>,
    pinned: Option<(SocketAddr, f64)>,
    repin_after_s: f64,
}

impl JsonSenders {
    pub fn new(allow: Vec<Sender>, repin_after_s: f64) -> JsonSenders {
        JsonSenders {
            allow,
            pinned: None,
            repin_after_s,
        }
    }

    /// Whether a datagram from `from` at `now_s` may be decoded.
    pub fn admits(&self, from: SocketAddr, now_s: f64) -> bool {
        if !self.allow.is_empty() {
            return self.allow.iter().any(|s| s.matches(from));
        }
        match self.pinned {
            None => true,
            Some((p, _)) if p == from => true,
            Some((_, last)) => now_s - last >= self.repin_after_s,
        }
    }

    /// A valid datagram from `from` was taken: pin it (or note it is alive). Returns the sender
    /// newly pinned, if any.
    pub fn taken(&mut self, from: SocketAddr, now_s: f64) -> Option<SocketAddr> {
        if !self.allow.is_empty() {
            return None;
        }
        let new = self.pinned.is_none_or(|(p, _)| p != from);
        self.pinned = Some((from, now_s));
        new.then_some(from)
    }
}

/// Seconds on the monotonic clock since `base`.
pub fn seconds_since(base: Instant) -> f64 {
    base.elapsed().as_secs_f64()
}

/// Converts a decoded NatNet frame to NED body samples (names from MODELDEF where known).
pub fn natnet_to_mocap(
    f: &Frame,
    names: &HashMap<i32, String>,
    map: &AxisMap,
    clock_hz: u64,
    out: &mut MocapFrame,
) {
    out.frame_number = Some(f.frame_number.into());
    out.timestamp_s = f.timestamp_s;
    out.latency_s = f.latency_s(clock_hz);
    out.sent_s = f.sent_s(clock_hz);
    // Update in place: names are cloned into the existing strings, so a steady stream allocates
    // nothing.
    out.bodies.truncate(f.bodies.len());
    for (i, b) in f.bodies.iter().enumerate() {
        let p = Vec3::new(b.pos[0].into(), b.pos[1].into(), b.pos[2].into());
        let q = [b.quat[0], b.quat[1], b.quat[2], b.quat[3]].map(f64::from);
        let name = names.get(&b.id);
        let sample = BodySample {
            id: Some(b.id),
            name: None,
            pos: map.position(p),
            att: map.orientation(q),
            tracked: b.tracked,
        };
        match out.bodies.get_mut(i) {
            Some(dst) => {
                match (name, &mut dst.name) {
                    (Some(n), Some(d)) => d.clone_from(n),
                    (Some(n), d) => *d = Some(n.clone()),
                    (None, d) => *d = None,
                }
                dst.id = sample.id;
                dst.pos = sample.pos;
                dst.att = sample.att;
                dst.tracked = sample.tracked;
            }
            None => out.bodies.push(BodySample {
                name: name.cloned(),
                ..sample
            }),
        }
    }
}

/// How a TCP rig client (QTM, VRPN) waits between sessions: the reason each time it changes
/// (and again at 1, 2, 4, … failures) in the log and in `mocap.problem`, backing off from 0.5 s
/// to 5 s.
pub struct Reconnect {
    backoff: Duration,
    failures: u64,
    last_error: String,
}

impl Default for Reconnect {
    fn default() -> Self {
        Reconnect {
            backoff: Duration::from_millis(500),
            failures: 0,
            last_error: String::new(),
        }
    }
}

impl Reconnect {
    /// Reports why a session ended and waits before the next; false when cancelled meanwhile.
    pub async fn after_failure(
        &mut self,
        why: String,
        server: SocketAddr,
        world: &mut World,
        tx: &watch::Sender<WorldSnapshot>,
        cancel: &CancellationToken,
    ) -> bool {
        self.failures += 1;
        world.set_problem(Some(&why));
        if why != self.last_error || self.failures.is_power_of_two() {
            tracing::warn!(%server, failures = self.failures, "{why}; retrying");
            self.last_error = why;
        }
        tx.send_modify(|s| world.publish_into(s));
        let wait = self.backoff;
        self.backoff = (self.backoff * 2).min(Duration::from_secs(5));
        tokio::select! {
            _ = cancel.cancelled() => false,
            _ = tokio::time::sleep(wait) => true,
        }
    }
}

/// Asks the kernel to stamp `sock`'s datagrams with their arrival ([`super::arrival`]); where
/// it cannot, frames are timed when read, as before (logged once).
pub fn stamp_arrivals(sock: &impl std::os::fd::AsFd, what: &str) {
    if let Err(e) = super::arrival::enable(sock) {
        tracing::warn!(source = what, error = %e, "no kernel receive timestamps on the mocap socket: frames are timed when read");
    }
}

/// Notes a read's wait in its socket ([`World::note_read_wait`]) and says, at the 1st, 2nd,
/// 4th, … read that waited over [`World::LONG_READ_WAIT_S`], that the loop's thread is late.
pub fn note_read_wait(world: &mut World, waited: Option<Duration>) {
    if let Some(n) = world.note_read_wait(waited).filter(|n| n.is_power_of_two()) {
        let ms = waited.unwrap_or_default().as_secs_f64() * 1e3;
        tracing::warn!(waited_ms = format!("{ms:.1}"), count = n, "a mocap frame waited in its socket before the loop's thread read it (the thread preempted by other work, or a step longer than the frame period): poses reach the vehicles that much later; on a busy machine set realtime_priority (docs/daemon.md)");
    }
}

/// The DataPort Motive advertises unless configured otherwise.
pub const NATNET_DEFAULT_DATA_PORT: u16 = 1511;

/// Whether a datagram on the command socket came from the NatNet server: the server's IP, sent
/// from its command port (replies) or from the data port it advertised (Motive's unicast frames).
pub fn is_from_server(from: SocketAddr, server: SocketAddr, data_port: u16) -> bool {
    same_host(from, server) && (from.port() == server.port() || from.port() == data_port)
}

/// Whether two addresses are the same host (an IPv4-mapped IPv6 address is its IPv4 address).
pub fn same_host(a: SocketAddr, b: SocketAddr) -> bool {
    a.ip().to_canonical() == b.ip().to_canonical()
}

/// Binds the multicast data socket: `0.0.0.0:port` with SO_REUSEADDR (other NatNet clients on this
/// machine, such as Motive's own tools or a ROS driver, bind the same port), joined to `group` on
/// `interface` (0.0.0.0 = the interface the routing table picks for the group).
fn bind_multicast(m: &MulticastConfig) -> std::io::Result<UdpSocket> {
    use socket2::{Domain, Protocol, Socket, Type};
    let s = Socket::new(Domain::IPV4, Type::DGRAM, Some(Protocol::UDP))?;
    s.set_reuse_address(true)?;
    s.set_nonblocking(true)?;
    s.bind(&SocketAddr::from((Ipv4Addr::UNSPECIFIED, m.data_port)).into())?;
    s.join_multicast_v4(&m.group, &m.interface)?;
    UdpSocket::from_std(s.into())
}

/// Says once per connection what is wrong when the server's SERVERINFO and our configuration do
/// not match (the most common reason a lab sees "connected" but no frames).
fn check_transport(cfg: &SourceConfig, i: &natnet::ServerInfo) {
    let group = Ipv4Addr::from(i.multicast_group);
    match (&cfg.multicast, i.multicast) {
        (None, true) => tracing::warn!(
            server = %cfg.server, %group, data_port = i.data_port,
            "the NatNet server streams multicast but fieldpilot is configured for unicast: no frames will arrive; set [mocap.source.multicast] group = \"{group}\", data_port = {}, or switch Motive's Transmission Type to Unicast",
            i.data_port
        ),
        (Some(m), false) => tracing::warn!(
            server = %cfg.server, group = %m.group,
            "the NatNet server streams unicast but fieldpilot is configured for multicast: frames will come to the command socket (accepted), the multicast socket stays idle; remove [mocap.source.multicast] to silence this"
        ),
        (Some(m), true) if m.group != group || m.data_port != i.data_port => tracing::warn!(
            server = %cfg.server, configured_group = %m.group, configured_port = m.data_port,
            server_group = %group, server_port = i.data_port,
            "the NatNet server multicasts to a different group or data port than configured: no frames will arrive"
        ),
        _ => {}
    }
}

/// Runs a NatNet client until `cancel` fires.
pub async fn run_natnet(
    cfg: SourceConfig,
    world: World,
    tx: watch::Sender<WorldSnapshot>,
    base: Instant,
    cancel: CancellationToken,
) -> std::io::Result<()> {
    let sockets = open_natnet(&cfg).await?;
    run_natnet_on(sockets, cfg, world, tx, base, cancel).await
}

/// The NatNet client's sockets: the command socket (unicast frames too) and, with multicast,
/// the data group's.
pub struct NatnetSockets {
    sock: UdpSocket,
    data: Option<UdpSocket>,
    /// The bitstream version asked for at connect (`version` of the config).
    requested: Option<Version>,
}

/// Opens the sockets of `cfg`; the error names the address that could not be bound or the
/// group that could not be joined.
pub async fn open_natnet(cfg: &SourceConfig) -> std::io::Result<NatnetSockets> {
    let requested = cfg
        .requested_version()
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))?;
    let sock = UdpSocket::bind(cfg.bind).await.map_err(|e| {
        std::io::Error::new(
            e.kind(),
            format!("binding the NatNet socket {}: {e}", cfg.bind),
        )
    })?;
    let data = match &cfg.multicast {
        Some(m) => Some(bind_multicast(m).map_err(|e| {
            std::io::Error::new(
                e.kind(),
                format!(
                    "joining NatNet multicast group {} on port {} (interface {}): {e}",
                    m.group, m.data_port, m.interface
                ),
            )
        })?),
        None => None,
    };
    Ok(NatnetSockets {
        sock,
        data,
        requested,
    })
}

/// [`run_natnet`] on sockets already opened ([`open_natnet`]).
pub async fn run_natnet_on(
    sockets: NatnetSockets,
    cfg: SourceConfig,
    world: World,
    tx: watch::Sender<WorldSnapshot>,
    base: Instant,
    cancel: CancellationToken,
) -> std::io::Result<()> {
    let NatnetSockets {
        sock,
        data,
        requested,
    } = sockets;
    let mut c = NatnetClient::new(cfg, requested, world, tx, base);
    let mut ticker = tokio::time::interval(Duration::from_millis(250));
    let mut keepalive = tokio::time::interval(Duration::from_secs(1));
    let mut buf = vec![0u8; 65536];
    let mut dbuf = vec![0u8; 65536];
    stamp_arrivals(&sock, "NatNet");
    if let Some(d) = &data {
        stamp_arrivals(d, "NatNet multicast");
    }
    loop {
        c.connect_if_offline(&sock).await;
        let (got, on_data) = tokio::select! {
            _ = cancel.cancelled() => {
                let _ = sock.send_to(&natnet::encode_empty(msg::DISCONNECT), c.cfg.server).await;
                return Ok(());
            }
            _ = ticker.tick() => {
                c.warn_if_no_frames();
                continue;
            }
            _ = keepalive.tick() => {
                if c.info.is_some() {
                    let _ = sock.send_to(&c.keepalive_msg, c.cfg.server).await;
                }
                continue;
            }
            r = super::arrival::recv_from(&sock, &mut buf) => match r {
                Ok(got) => (got, false),
                Err(_) => continue,
            },
            r = async { match &data { Some(d) => super::arrival::recv_from(d, &mut dbuf).await, None => std::future::pending().await } } => match r {
                Ok(got) => (got, true),
                Err(_) => continue,
            },
        };
        note_read_wait(&mut c.world, got.waited);
        let datagram = if on_data {
            &dbuf[..got.len]
        } else {
            &buf[..got.len]
        };
        c.on_datagram(
            &sock,
            datagram,
            (got.from, Instant::from_std(got.at)),
            on_data,
        )
        .await;
    }
}

/// The NatNet client's state between datagrams: the server as last heard (its SERVERINFO, the
/// version spoken, the body names of its MODELDEF), the connection's clocks and counters, and
/// the world the frames go into.
struct NatnetClient {
    cfg: SourceConfig,
    map: AxisMap,
    requested: Option<Version>,
    world: World,
    tx: watch::Sender<WorldSnapshot>,
    base: Instant,
    /// The data port unicast frames come from: the server's advertised one once known.
    data_port: u16,
    connected_at: Option<Instant>,
    frames_since_connect: u64,
    warned_no_frames: bool,
    timeout: Duration,
    info: Option<natnet::ServerInfo>,
    ever_connected: bool,
    version: Option<Version>,
    names: HashMap<i32, String>,
    last_rx: Option<Instant>,
    last_connect: Option<Instant>,
    last_modeldef_req: Option<Instant>,
    frame: Frame,
    mframe: MocapFrame,
    connect: Vec<u8>,
    modeldef_req: Vec<u8>,
    keepalive_msg: Vec<u8>,
}

impl NatnetClient {
    fn new(
        cfg: SourceConfig,
        requested: Option<Version>,
        world: World,
        tx: watch::Sender<WorldSnapshot>,
        base: Instant,
    ) -> NatnetClient {
        NatnetClient {
            map: cfg.axis_map(),
            data_port: cfg
                .multicast
                .as_ref()
                .map_or(NATNET_DEFAULT_DATA_PORT, |m| m.data_port),
            timeout: Duration::from_secs_f64(cfg.server_timeout_s.max(0.1)),
            connect: natnet::encode_connect("fieldpilot", requested),
            modeldef_req: natnet::encode_empty(msg::REQUEST_MODELDEF),
            keepalive_msg: natnet::encode_empty(msg::KEEPALIVE),
            cfg,
            requested,
            world,
            tx,
            base,
            connected_at: None,
            frames_since_connect: 0,
            warned_no_frames: false,
            info: None,
            ever_connected: false,
            version: None,
            names: HashMap::new(),
            last_rx: None,
            last_connect: None,
            last_modeldef_req: None,
            frame: Frame::default(),
            mframe: MocapFrame::default(),
        }
    }

    fn publish(&mut self) {
        let world = &mut self.world;
        self.tx.send_modify(|s| world.publish_into(s));
    }

    /// Offline (nothing heard within the timeout, or no SERVERINFO yet): NAT_CONNECT again,
    /// every 0.5 s.
    async fn connect_if_offline(&mut self, sock: &UdpSocket) {
        let online =
            self.last_rx.is_some_and(|t| t.elapsed() < self.timeout) && self.info.is_some();
        if online
            || self
                .last_connect
                .is_some_and(|t| t.elapsed() < Duration::from_millis(500))
        {
            return;
        }
        // The server went away: reconnect and re-learn its version.
        self.info = None;
        let _ = sock.send_to(&self.connect, self.cfg.server).await;
        self.last_connect = Some(Instant::now());
    }

    /// Says once per connection when the server answers but no frames come.
    fn warn_if_no_frames(&mut self) {
        let Some(at) = self.connected_at.filter(|_| !self.warned_no_frames) else {
            return;
        };
        if self.frames_since_connect > 0 || at.elapsed() < Duration::from_secs(3) {
            return;
        }
        self.warned_no_frames = true;
        match &self.cfg.multicast {
            Some(m) => {
                tracing::warn!(server = %self.cfg.server, group = %m.group, interface = %m.interface,
                "NatNet server answers but no multicast frames arrived in 3 s: is interface the address of the network card facing Motive, and does Motive stream to this group and port?")
            }
            None => tracing::warn!(server = %self.cfg.server,
                "NatNet server answers but no frames arrived in 3 s: is Motive streaming (Broadcast Frame Data on, Transmission Type Unicast), with Local Interface the address this machine reaches it on?"),
        }
    }

    /// One datagram from either socket.
    async fn on_datagram(
        &mut self,
        sock: &UdpSocket,
        datagram: &[u8],
        (from, now): (SocketAddr, Instant),
        on_data: bool,
    ) {
        // Only the configured server speaks to us: its command port and its data port on the
        // command socket, its IP on the multicast socket.
        let expected = if on_data {
            same_host(from, self.cfg.server)
        } else {
            is_from_server(from, self.cfg.server, self.data_port)
        };
        if !expected {
            let n = self.world.foreign_datagram();
            if n.is_power_of_two() {
                tracing::warn!(%from, server = %self.cfg.server, data_port = self.data_port, count = n, "ignoring a datagram from a sender that is not the NatNet server");
            }
            self.publish();
            return;
        }
        self.world.record_raw(now.into_std(), datagram);
        let (id, payload) = match natnet::split_header(datagram) {
            Ok(x) => x,
            Err(e) => {
                self.world.decode_error();
                if self.world.stats().decode_errors.is_power_of_two() {
                    tracing::warn!(%from, error = %e, count = self.world.stats().decode_errors, "undecodable NatNet datagram");
                }
                return;
            }
        };
        self.last_rx = Some(now);
        match id {
            msg::SERVERINFO => self.on_server_info(sock, payload, now).await,
            msg::MODELDEF => {
                let Some(v) = self.version else { return };
                match natnet::decode_modeldef(payload, v) {
                    Ok((models, _)) => {
                        self.names = models
                            .into_iter()
                            .map(|ModelName { id, name }| (id, name))
                            .collect();
                    }
                    Err(_) => self.world.decode_error(),
                }
            }
            msg::FRAMEOFDATA => self.on_frame(sock, payload, now).await,
            _ => {}
        }
    }

    /// SERVERINFO: the server (re)connected; its version, its data port; the body names asked.
    async fn on_server_info(&mut self, sock: &UdpSocket, payload: &[u8], now: Instant) {
        let Ok(i) = natnet::decode_server_info(payload) else {
            self.world.decode_error();
            return;
        };
        let v = self.requested.unwrap_or_else(|| i.version());
        if !v.is_supported() {
            self.world.decode_error();
            return;
        }
        self.version = Some(v);
        if self.info.is_none() && self.ever_connected {
            tracing::warn!(server = %self.cfg.server, "NatNet server reconnected (restarted?)");
            self.world.source_restarted();
        } else if self.info.is_none() {
            tracing::info!(server = %self.cfg.server, app = %i.app_name, version = %v, "NatNet server connected");
        }
        self.ever_connected = true;
        if self.info.is_none() {
            check_transport(&self.cfg, &i);
            self.connected_at = Some(now);
            self.frames_since_connect = 0;
            self.warned_no_frames = false;
        }
        if i.data_port != 0 {
            self.data_port = i.data_port;
        }
        self.info = Some(i);
        let _ = sock.send_to(&self.modeldef_req, self.cfg.server).await;
        self.last_modeldef_req = Some(now);
    }

    /// FRAMEOFDATA: into the world (the names asked again, at most once a second, when a body
    /// is unknown or the server says its models changed).
    async fn on_frame(&mut self, sock: &UdpSocket, payload: &[u8], now: Instant) {
        let Some(v) = self.version else { return };
        if let Err(e) = natnet::decode_frame(payload, v, &mut self.frame) {
            self.world.decode_error();
            if self.world.stats().decode_errors.is_power_of_two() {
                tracing::warn!(error = %e, count = self.world.stats().decode_errors, "undecodable NatNet frame");
            }
            self.publish();
            return;
        }
        self.frames_since_connect += 1;
        let unknown = self
            .frame
            .bodies
            .iter()
            .any(|b| !self.names.contains_key(&b.id));
        let changed = self.frame.params & natnet::params::MODELS_CHANGED != 0;
        if (unknown || changed)
            && self
                .last_modeldef_req
                .is_none_or(|t| t.elapsed() >= Duration::from_secs(1))
        {
            let _ = sock.send_to(&self.modeldef_req, self.cfg.server).await;
            self.last_modeldef_req = Some(now);
        }
        let clock = self.info.as_ref().map_or(0, |i| i.clock_hz);
        natnet_to_mocap(&self.frame, &self.names, &self.map, clock, &mut self.mframe);
        self.world
            .ingest(&self.mframe, now.duration_since(self.base).as_secs_f64());
        self.publish();
        let_the_loop_step().await;
    }
}

/// Lets the control loop step on the frame just published before the reader reads its socket
/// again. The loop is a task of the reader's own runtime (one thread), woken by the publish:
/// without this, the reader first tries the socket once more (a `recvmsg` that finds it
/// empty, and the runtime's bookkeeping) and only then gives the thread to the loop; with it,
/// the step and its setpoint come first (the publish → step hand-off 5.2–5.8 µs → 2.8–3.1 µs,
/// p50 of 300 frames, 2026-12-24; docs/performance-history.md).
pub(crate) async fn let_the_loop_step() {
    tokio::task::yield_now().await;
}

/// Runs a `fieldpilot-json` receiver on `socket` until `cancel` fires, taking datagrams from
/// `senders` only.
pub async fn run_json(
    socket: UdpSocket,
    map: AxisMap,
    mut senders: JsonSenders,
    mut world: World,
    tx: watch::Sender<WorldSnapshot>,
    base: Instant,
    cancel: CancellationToken,
) {
    let mut buf = vec![0u8; 65536];
    stamp_arrivals(&socket, "fieldpilot-json");
    loop {
        let (n, from, now, at) = tokio::select! {
            _ = cancel.cancelled() => return,
            r = super::arrival::recv_from(&socket, &mut buf) => match r {
                Ok(got) => {
                    note_read_wait(&mut world, got.waited);
                    (got.len, got.from, got.at_s(base), got.at)
                }
                Err(_) => continue,
            },
        };
        if !senders.admits(from, now) {
            let k = world.foreign_datagram();
            if k.is_power_of_two() {
                tracing::warn!(%from, count = k, "ignoring fieldpilot-json from a sender that is not the configured (or first) one");
            }
            tx.send_modify(|s| world.publish_into(s));
            continue;
        }
        world.record_raw(at, &buf[..n]);
        match json::decode(&buf[..n], &map) {
            Ok(f) => {
                if let Some(p) = senders.taken(from, now) {
                    tracing::info!(sender = %p, "fieldpilot-json: taking poses from this sender only");
                }
                world.ingest(&f, now);
            }
            Err(e) => {
                world.decode_error();
                if world.stats().decode_errors.is_power_of_two() {
                    tracing::warn!(error = %e, count = world.stats().decode_errors, "rejected fieldpilot-json datagram");
                }
            }
        }
        tx.send_modify(|s| world.publish_into(s));
        let_the_loop_step().await;
    }
}
