//! The link's own UDP transport (`udpin:` / `udpout:`), for two things the `mavlink` crate's UDP
//! connection cannot do:
//!
//! - **count what is not MAVLink.** The crate's reader resynchronises on the next magic byte and
//!   drops skipped bytes (and frames with a bad CRC or signature) silently; here each datagram
//!   is parsed on its own by the crate's [`mavlink::MavlinkReader`], and whatever is not part of
//!   a valid frame is counted ([`Received::garbage_bytes`]).
//! - **send from any thread, at once.** [`Udp::send`] is a plain non-blocking `sendto` on a
//!   shared socket, so the supervisor's tick thread writes its setpoint the moment it is
//!   computed, without waking the session's async task (which costs 0.1–0.5 ms at p99 on a
//!   loaded machine: a third of a 250 Hz period).
//!
//! - **know who the vehicle is.** The crate's `udpin` replies to whoever sent the latest datagram,
//!   so one foreign frame (a second drone, QGroundControl, anyone on the Wi-Fi) would receive the
//!   setpoints, vision poses and commands (PROTOCOLS.md D7b). Here the reply address is *pinned*:
//!   to the source of the first HEARTBEAT of a vehicle (not a ground station) from the configured
//!   system (any system when none is configured). From then on frames from other addresses are
//!   dropped and counted: [`Received::spoofed`] when they claim the pinned system id,
//!   [`Received::foreign`] otherwise. A vehicle that really moved (rebooted onto a new port, a new
//!   DHCP lease) is re-pinned only once its old address has been silent for the link-loss
//!   timeout, the session has declared the link lost, and a HEARTBEAT of the vehicle arrives
//!   from the new one. `udpout` takes frames from the configured peer only.
//!
//! Framing, CRC and signing stay the crate's: frames are encoded with
//! [`mavlink::write_versioned_msg_signed`] and decoded with its reader; nothing here touches
//! MAVLink bytes by hand. One lock orders sequence numbers with writes, as the crate does.

use mavlink::dialects::common::MavMessage;
use mavlink::{MavHeader, MavlinkVersion, Message as _, SigningData};
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::sync::{Arc, Mutex, Weak};
use std::time::{Duration, Instant};

/// The most messages [`Udp::send_all`] puts in one datagram.
pub const MAX_BUNDLE: usize = 2;

/// A UDP MAVLink endpoint shared by the session task (receive, send) and the tick thread (send).
pub struct Udp {
    /// The socket, shared with the other vehicles on the same `udpin` port.
    hub: Arc<Hub>,
    /// Where the shared socket's reader delivers this vehicle's frames ([`Udp::subscribe`]).
    inbox: Mutex<Option<tokio::sync::mpsc::Sender<Received>>>,
    /// Datagrams' worth of frames dropped because this vehicle's session was a whole inbox behind.
    pub inbox_overflows: std::sync::atomic::AtomicU64,
    /// `udpout`: the configured address. `udpin`: the pinned vehicle's address. Read by every
    /// send (the loop thread's setpoints) and every received frame (the socket's reader):
    /// priority-inheriting, as `seq`.
    dest: crate::sync::PiMutex<Option<SocketAddr>>,
    fixed_dest: bool,
    /// `udpin`: who the vehicle is, once its first heartbeat arrived.
    pin: Mutex<Pin>,
    /// Pin only this system (the link's `target_system`).
    want_system: Option<u8>,
    /// Announced to the hub as `want_system`'s link and not subscribed yet: the system's frames
    /// that arrive meanwhile are the vehicle's own, early, not foreign ([`Hub::pending`]).
    pending: std::sync::atomic::AtomicBool,
    /// Re-pin after the pinned address has been silent this long (the link-loss timeout).
    repin_after: Duration,
    /// The session declared the link lost: only then may the vehicle be re-pinned (so a spoofer
    /// cannot slip in at the instant the vehicle goes silent and hide the outage).
    lost: std::sync::atomic::AtomicBool,
    /// The vehicle's heartbeats arrive as MAVLink 1: answer in MAVLink 1 (as MAVROS and
    /// MAVProxy follow the vehicle's version; some radios and old firmware speak only v1).
    v1: std::sync::atomic::AtomicBool,
    /// The sequence counter, locked around encode + send so numbers follow write order. The
    /// loop thread (a setpoint a step) and the session (heartbeats, TIMESYNC answers) both
    /// send: priority-inheriting, so a session preempted inside its `sendto` does not keep a
    /// `SCHED_FIFO` loop waiting ([`crate::sync`]).
    seq: crate::sync::PiMutex<u8>,
    signing: Option<SigningData>,
    /// The session recording's channels for this link: datagrams from the vehicle (those
    /// that held a frame of it) and to it, raw.
    rec: Option<(crate::record::Chan, crate::record::Chan)>,
    /// A radio's rate behind this link (`radio_baud`): what is sent is paced to it.
    pub budget: Option<Budget>,
}

/// What a capped link (a telemetry radio behind the UDP bridge, `radio_baud`) sends first when
/// not everything fits, highest first. A message of a class goes out while the radio's budget
/// (a token bucket of [`BUCKET_S`]) holds its threshold; a held one is counted.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Priority {
    /// Heartbeats, commands (mode changes, message rates among them), parameter writes, the EKF
    /// origin: always, into debt if need be (they are a few bytes a second).
    Control = 0,
    /// The vision pose: the vehicle's EKF needs every one (30 Hz); into debt by half a bucket.
    Pose = 1,
    /// Velocity setpoints: as many as the rest carries (each step's newest; PX4 needs > 2 Hz,
    /// ArduPilot one every 3 s); only from a positive budget.
    Setpoint = 2,
    /// TIMESYNC answers, the rest: when a quarter bucket is left over.
    Other = 3,
}

impl Priority {
    // SET_GPS_GLOBAL_ORIGIN is deprecated, and ArduPilot still reads it (codec sends it).
    #[allow(deprecated)]
    pub fn of(msg: &MavMessage) -> Priority {
        match msg {
            MavMessage::HEARTBEAT(_)
            | MavMessage::COMMAND_LONG(_)
            | MavMessage::COMMAND_INT(_)
            | MavMessage::PARAM_SET(_)
            | MavMessage::SET_GPS_GLOBAL_ORIGIN(_) => Priority::Control,
            MavMessage::ODOMETRY(_) | MavMessage::VISION_POSITION_ESTIMATE(_) => Priority::Pose,
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(_) => Priority::Setpoint,
            _ => Priority::Other,
        }
    }
}

/// The budget's bucket, s of its rate: what may go out in a burst, and the radio's buffer a
/// burst fills (a datagram waits at most about twice this in it).
pub const BUCKET_S: f64 = 0.1;

/// A link's byte budget: `bytes_per_s` refilled continuously, [`BUCKET_S`] of it at most.
#[derive(Debug)]
pub struct Budget {
    pub bytes_per_s: f64,
    /// (bytes available, possibly negative; when last refilled). Only [`Udp::send_all`] takes
    /// it, inside the priority-inheriting `seq` lock: never contended, so a plain mutex cannot
    /// make the loop thread wait.
    bucket: std::sync::Mutex<(f64, Instant)>,
    /// Messages held back, by [`Priority`].
    pub held: [std::sync::atomic::AtomicU64; 4],
}

impl Budget {
    /// The budget of a radio at `baud` (8N1: baud / 10 bytes a second), 90 % of it: the rest is
    /// the radio's own framing and the other direction's share on a half-duplex air link.
    pub fn of_baud(baud: u32) -> Budget {
        let bytes_per_s = f64::from(baud) / 10.0 * 0.9;
        Budget {
            bytes_per_s,
            bucket: std::sync::Mutex::new((bytes_per_s * BUCKET_S, Instant::now())),
            held: Default::default(),
        }
    }

    /// Whether a message of `class`, `len` bytes, may go out now (and if so, it is spent).
    pub fn admit(&self, class: Priority, len: usize, now: Instant) -> bool {
        let cap = self.bytes_per_s * BUCKET_S;
        let Ok(mut b) = self.bucket.lock() else {
            return true;
        };
        let dt = now.saturating_duration_since(b.1).as_secs_f64();
        b.0 = (b.0 + dt * self.bytes_per_s).min(cap);
        b.1 = now;
        let len = len as f64;
        let ok = match class {
            Priority::Control => true,
            Priority::Pose => b.0 > -cap / 2.0,
            Priority::Setpoint => b.0 >= len,
            Priority::Other => b.0 >= len + cap / 4.0,
        };
        if ok {
            b.0 -= len;
        } else {
            self.held[class as usize].fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
        ok
    }

    /// Messages held back so far: setpoints, poses, the rest (control is never held).
    pub fn held(&self) -> [u64; 4] {
        self.held
            .each_ref()
            .map(|h| h.load(std::sync::atomic::Ordering::Relaxed))
    }
}

#[derive(Debug, Default)]
struct Pin {
    system: Option<u8>,
    /// When the pinned address last sent a valid frame of the pinned system.
    last_heard: Option<Instant>,
}

/// What one datagram held.
#[derive(Debug, Default)]
pub struct Received {
    pub messages: Vec<(MavHeader, MavMessage)>,
    /// Bytes that were not part of a valid frame (noise, a bad CRC, a bad or missing signature).
    pub garbage_bytes: usize,
    /// Valid frames whose payload the dialect could not parse (unknown message id).
    pub undecodable: usize,
    /// Frames claiming the vehicle's system id from another address: dropped.
    pub spoofed: usize,
    /// Frames of other systems from another address than the vehicle's: dropped.
    pub foreign: usize,
    /// The vehicle was pinned (first heartbeat) or re-pinned (moved) by this datagram.
    pub pinned: Option<SocketAddr>,
}

impl Udp {
    /// `udpin:HOST:PORT` (wait for the vehicle) or `udpout:HOST:PORT` (send to it); `None` for
    /// any other address (the crate's transports handle those).
    pub fn open(address: &str, signing: Option<SigningData>) -> Option<std::io::Result<Udp>> {
        let (mode, rest) = address.split_once(':')?;
        let addr = || -> std::io::Result<SocketAddr> {
            rest.to_socket_addrs()?.next().ok_or_else(|| {
                std::io::Error::new(
                    std::io::ErrorKind::InvalidInput,
                    format!("{rest}: no such address"),
                )
            })
        };
        let open = |bind: SocketAddr, dest: Option<SocketAddr>| -> std::io::Result<Udp> {
            let hub = if dest.is_none() {
                Hub::join(bind)?
            } else {
                Hub::own(bind)?
            };
            Ok(Udp {
                hub,
                inbox: Mutex::new(None),
                inbox_overflows: std::sync::atomic::AtomicU64::new(0),
                fixed_dest: dest.is_some(),
                dest: crate::sync::PiMutex::new(dest),
                pin: Mutex::new(Pin::default()),
                want_system: None,
                pending: std::sync::atomic::AtomicBool::new(false),
                repin_after: Duration::from_secs(3),
                lost: std::sync::atomic::AtomicBool::new(false),
                v1: std::sync::atomic::AtomicBool::new(false),
                seq: crate::sync::PiMutex::new(0),
                signing,
                rec: None,
                budget: None,
            })
        };
        match mode {
            "udpin" => Some(addr().and_then(|a| open(a, None))),
            "udpout" => Some(addr().and_then(|a| {
                let any: SocketAddr = if a.is_ipv6() {
                    (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
                } else {
                    (std::net::Ipv4Addr::UNSPECIFIED, 0).into()
                };
                open(any, Some(a))
            })),
            _ => None,
        }
    }

    /// Records the link's datagrams, received (`rx`) and sent (`tx`), raw.
    pub fn with_recording(
        mut self,
        rec: Option<(crate::record::Chan, crate::record::Chan)>,
    ) -> Udp {
        self.rec = rec;
        self
    }

    /// Paces what is sent to a radio at `baud` behind this link (see [`Priority`]).
    pub fn with_radio(mut self, baud: Option<u32>) -> Udp {
        self.budget = baud.map(Budget::of_baud);
        self
    }

    /// Pins only `system` (when given), and re-pins a vehicle that moved after `repin_after` of
    /// silence from its old address.
    pub fn with_identity(mut self, system: Option<u8>, repin_after: Duration) -> Udp {
        self.unannounce();
        self.want_system = system;
        self.repin_after = repin_after;
        if let (Some(s), false) = (system, self.fixed_dest) {
            // On a shared port the other links may already be reading: tell the hub this system
            // has a link coming, so its frames before the link subscribes are not foreign.
            self.hub.announce(s);
            self.pending
                .store(true, std::sync::atomic::Ordering::Release);
        }
        self
    }

    /// Withdraws this link's announcement from the hub (subscribed, or gone before it did).
    fn unannounce(&self) {
        if self
            .pending
            .swap(false, std::sync::atomic::Ordering::AcqRel)
        {
            if let Some(s) = self.want_system {
                self.hub.withdraw(s);
            }
        }
    }

    /// Whether the session has declared the link lost (re-pinning is allowed only then).
    pub fn set_lost(&self, lost: bool) {
        self.lost.store(lost, std::sync::atomic::Ordering::Relaxed);
    }

    /// Whether the vehicle speaks MAVLink 1 (its heartbeats arrive as v1).
    pub fn speaks_v1(&self) -> bool {
        self.v1.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// The vehicle's pinned address (`udpin`) or the configured peer (`udpout`).
    pub fn peer(&self) -> Option<SocketAddr> {
        self.dest.lock().and_then(|d| *d)
    }

    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.hub.socket.local_addr()
    }

    /// How many vehicles' links share this socket (one `udpin` port behind a router, or drones
    /// that all report to one ground-station port).
    pub fn sharing(&self) -> usize {
        self.hub.live_members().len()
    }

    /// A second handle on the socket, for a receive loop that owns it alone (benchmarks).
    pub fn async_socket(&self) -> std::io::Result<tokio::net::UdpSocket> {
        tokio::net::UdpSocket::from_std(self.hub.socket.try_clone()?)
    }

    /// This vehicle's frames, read from the (possibly shared) socket by one reader task per
    /// socket and sorted by system id: each vehicle gets only its own system's frames, admitted
    /// by its own pin. Call from inside a tokio runtime; the reader ends when the last vehicle
    /// on the socket is gone.
    pub fn subscribe(self: &Arc<Self>) -> std::io::Result<tokio::sync::mpsc::Receiver<Received>> {
        let (tx, rx) = tokio::sync::mpsc::channel(1024);
        if let Ok(mut inbox) = self.inbox.lock() {
            *inbox = Some(tx);
        }
        let joined = self.hub.add_member(self);
        // In the route now (or never, on an error): no longer pending either way.
        self.unannounce();
        joined?;
        Ok(rx)
    }

    fn deliver(&self, got: Received) {
        let Ok(inbox) = self.inbox.lock() else {
            return;
        };
        let Some(tx) = inbox.as_ref() else {
            return;
        };
        if tx.try_send(got).is_err() {
            let n = self
                .inbox_overflows
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed)
                + 1;
            if n.is_power_of_two() {
                tracing::warn!(
                    dropped = n,
                    "a vehicle's link session is behind: datagrams dropped"
                );
            }
        }
    }

    /// Encodes (MAVLink 2, signed if configured) and sends one message; never blocks. `Ok(0)`
    /// when there is nobody to send to yet (`udpin` before the vehicle's first frame).
    pub fn send(&self, header: MavHeader, msg: &MavMessage) -> std::io::Result<usize> {
        self.send_all(header, &[msg])
    }

    /// The same for up to [`MAX_BUNDLE`] messages in one datagram, in order (one write instead
    /// of several: a vehicle's setpoint and vision pose of the same step). Autopilots parse
    /// every byte of a UDP datagram as the MAVLink stream, so a datagram may hold several
    /// frames (PX4 `MavlinkReceiver::run`: `mavlink_parse_char` over all `nread` bytes of the
    /// `recvfrom`; MAVSDK's `MavlinkReceiver::parse_message`: "one datagram can contain
    /// multiple mavlink messages"). A message MAVLink 1 cannot carry is left out.
    pub fn send_all(&self, header: MavHeader, msgs: &[&MavMessage]) -> std::io::Result<usize> {
        let Some(dest) = self.dest.lock().and_then(|d| *d) else {
            return Ok(0);
        };
        let mut buf = [0u8; MAX_BUNDLE * mavlink::consts::MAX_FRAME_SIZE];
        let mut seq = self
            .seq
            .lock()
            .ok_or_else(|| std::io::Error::other("the sequence lock failed"))?;
        let v1 = self.speaks_v1() && self.signing.is_none();
        let version = if v1 {
            MavlinkVersion::V1
        } else {
            MavlinkVersion::V2
        };
        let mut n = 0;
        for msg in msgs.iter().take(MAX_BUNDLE) {
            if v1 && msg.message_id() > 255 {
                // MAVLink 1 carries message ids up to 255 only.
                continue;
            }
            let header = MavHeader {
                sequence: *seq,
                ..header
            };
            let mut out = &mut buf[n..];
            let len = mavlink::write_versioned_msg_signed(
                &mut out,
                version,
                header,
                *msg,
                self.signing.as_ref(),
            )
            .map_err(|e| std::io::Error::other(format!("encoding: {e}")))?;
            // A held message leaves no gap in the sequence (the vehicle would count it lost).
            if let Some(b) = &self.budget {
                if !b.admit(Priority::of(msg), len, Instant::now()) {
                    continue;
                }
            }
            n += len;
            *seq = seq.wrapping_add(1);
        }
        if n == 0 {
            return Ok(0);
        }
        let sent = self.hub.socket.send_to(&buf[..n], dest);
        drop(seq);
        if let (Some((_, tx)), Ok(_)) = (&self.rec, &sent) {
            tx.bytes(Instant::now(), &buf[..n]);
        }
        sent
    }

    /// Parses one datagram from `from` and keeps only the frames the link should believe (see the
    /// module's "know who the vehicle is").
    pub fn parse(&self, datagram: &[u8], from: SocketAddr) -> Received {
        self.parse_at(datagram, from, Instant::now())
    }

    /// Whether a frame of `system` from `from` is the vehicle's; pins or re-pins on its heartbeat.
    fn admit(
        &self,
        system: u32,
        msg: &MavMessage,
        from: SocketAddr,
        now: Instant,
        out: &mut Received,
    ) -> bool {
        let Some(mut dest) = self.dest.lock() else {
            return false;
        };
        let Ok(mut pin) = self.pin.lock() else {
            return false;
        };
        let claims_vehicle = pin.system.map(u32::from) == Some(system)
            || (pin.system.is_none() && self.want_system.map(u32::from) == Some(system));
        if *dest == Some(from) {
            if pin.system.map(u32::from) == Some(system) {
                pin.last_heard = Some(now);
            } else if self.fixed_dest
                && pin.system.is_none()
                && super::codec::is_vehicle_heartbeat(msg)
                && system <= 255
            {
                let wanted = self.want_system.is_none_or(|w| u32::from(w) == system);
                if wanted {
                    pin.system = Some(system as u8);
                    pin.last_heard = Some(now);
                    self.hub.reroute();
                }
            }
            return true;
        }
        if self.fixed_dest {
            // `udpout`: only the configured peer speaks for the vehicle.
            if claims_vehicle {
                out.spoofed += 1;
            } else {
                out.foreign += 1;
            }
            return false;
        }
        let wanted = self.want_system.is_none_or(|w| u32::from(w) == system) && system <= 255;
        let silent = pin
            .last_heard
            .is_none_or(|t| now.duration_since(t) >= self.repin_after);
        let first = dest.is_none();
        let moved = !first
            && pin.system.map(u32::from) == Some(system)
            && silent
            && self.lost.load(std::sync::atomic::Ordering::Relaxed);
        if super::codec::is_vehicle_heartbeat(msg) && wanted && (first || moved) {
            if moved {
                tracing::warn!(from = ?*dest, to = %from, system, "the vehicle moved to a new address (its old one silent for the link-loss timeout): re-pinned");
            }
            *dest = Some(from);
            if pin.system != Some(system as u8) {
                self.hub.reroute();
            }
            pin.system = Some(system as u8);
            pin.last_heard = Some(now);
            out.pinned = Some(from);
            return true;
        }
        if first && claims_vehicle {
            // The vehicle's telemetry before its first heartbeat: nothing to spoof yet.
            return false;
        }
        if claims_vehicle {
            out.spoofed += 1;
        } else {
            out.foreign += 1;
        }
        false
    }

    /// [`Udp::parse`] at a given instant (tests).
    pub fn parse_at(&self, datagram: &[u8], from: SocketAddr, now: Instant) -> Received {
        let mut out = Received::default();
        let frames = split_frames(datagram, self.signing.as_ref());
        out.garbage_bytes = frames.garbage_bytes;
        out.undecodable = frames.undecodable;
        for (header, m, version) in frames.messages {
            self.take(header, m, version, from, now, &mut out);
        }
        out
    }

    /// Admits one frame into `out` (or counts it there as spoofed / foreign).
    fn take(
        &self,
        header: MavHeader,
        m: MavMessage,
        version: MavlinkVersion,
        from: SocketAddr,
        now: Instant,
        out: &mut Received,
    ) {
        if self.admit(header.system_id, &m, from, now, out) {
            if super::codec::is_vehicle_heartbeat(&m) {
                let v1 = matches!(version, MavlinkVersion::V1);
                self.v1.store(v1, std::sync::atomic::Ordering::Relaxed);
            }
            out.messages.push((header, m));
        }
    }

    /// The system this link is for: its pinned one, else the configured one.
    fn system(&self) -> Option<u8> {
        self.pin
            .lock()
            .ok()
            .and_then(|p| p.system)
            .or(self.want_system)
    }
}

impl Drop for Udp {
    fn drop(&mut self) {
        self.unannounce();
    }
}

/// The valid frames of one datagram, and what was not.
struct Frames {
    messages: Vec<(MavHeader, MavMessage, MavlinkVersion)>,
    garbage_bytes: usize,
    undecodable: usize,
}

/// Splits a datagram into frames with the crate's reader (framing, CRC, signing).
fn split_frames(datagram: &[u8], signing: Option<&SigningData>) -> Frames {
    let mut out = Frames {
        messages: Vec::new(),
        garbage_bytes: 0,
        undecodable: 0,
    };
    // One frame of read-ahead is all a reader needs (it refills from the datagram): its
    // default, 16 KiB allocated and zeroed for each datagram, was 2–3 % of the runtime's CPU
    // with 500 vehicles' telemetry (40 000 datagrams a second).
    let mut reader =
        mavlink::MavlinkReader::with_capacity(mavlink::consts::MAX_FRAME_SIZE, datagram);
    let mut framed = 0usize;
    // Until the end of the datagram (possibly inside a truncated frame).
    while let Ok(raw) = reader.read_any_raw_message_signed::<MavMessage>(signing) {
        framed += match &raw {
            mavlink::MAVLinkMessageRaw::V1(m) => m.raw_bytes().len(),
            mavlink::MAVLinkMessageRaw::V2(m) => m.raw_bytes().len(),
        };
        let header = MavHeader {
            system_id: raw.system_id(),
            component_id: raw.component_id(),
            sequence: raw.sequence(),
        };
        match MavMessage::parse(raw.version(), raw.message_id(), raw.payload()) {
            Ok(m) => out.messages.push((header, m, raw.version())),
            Err(_) => out.undecodable += 1,
        }
    }
    out.garbage_bytes = datagram.len().saturating_sub(framed);
    out
}

/// One UDP socket and the vehicles' links on it. A `udpin` port is shared by every link
/// configured on the same address (a router in front of a swarm, or drones that all report to
/// one ground-station port): one reader sorts the frames by system id, each link pins its own
/// vehicle's address and sends from the same socket.
struct Hub {
    socket: UdpSocket,
    members: Mutex<Vec<Weak<Udp>>>,
    reading: std::sync::atomic::AtomicBool,
    /// Which link flies which system id, so that a datagram finds its link without visiting
    /// every other on the port (a router's port may carry 255 vehicles). Rebuilt from `members`
    /// when `stale`: a link joined, a link's pin took a system id, or a link is gone.
    route: Mutex<Route>,
    stale: std::sync::atomic::AtomicBool,
    /// Systems with a link configured on this port that has not subscribed yet (the daemon
    /// starts its links one by one while the vehicles already send), with how many: their frames
    /// meanwhile are dropped quietly, as frames before the daemon started would be, not counted
    /// as foreign by another vehicle's link. A lock of its own, held only to change it or copy it
    /// (a datagram sorts on a copy: empty, and free, once every link reads), so a link dropped
    /// anywhere — even while a datagram is being sorted — never waits for a lock held around it.
    pending: Mutex<std::collections::HashMap<u8, usize>>,
}

/// The live links of a hub, and the first of them that flies each system id.
#[derive(Default)]
struct Route {
    links: Vec<Weak<Udp>>,
    by_system: std::collections::HashMap<u8, usize>,
}

/// The shared `udpin` sockets of this process, by bound address.
static HUBS: Mutex<Vec<(SocketAddr, Weak<Hub>)>> = Mutex::new(Vec::new());

impl Hub {
    fn own(bind: SocketAddr) -> std::io::Result<Arc<Hub>> {
        let socket = UdpSocket::bind(bind)?;
        socket.set_nonblocking(true)?;
        Ok(Arc::new(Hub {
            socket,
            members: Mutex::new(Vec::new()),
            reading: std::sync::atomic::AtomicBool::new(false),
            route: Mutex::new(Route::default()),
            stale: std::sync::atomic::AtomicBool::new(true),
            pending: Mutex::new(std::collections::HashMap::new()),
        }))
    }

    /// The hub bound to `bind`, opened if no link has it yet (port 0 always opens a new one).
    fn join(bind: SocketAddr) -> std::io::Result<Arc<Hub>> {
        if bind.port() == 0 {
            return Hub::own(bind);
        }
        let mut hubs = HUBS
            .lock()
            .map_err(|_| std::io::Error::other("socket registry lock poisoned"))?;
        hubs.retain(|(_, h)| h.strong_count() > 0);
        if let Some(h) = hubs
            .iter()
            .find(|(a, _)| *a == bind)
            .and_then(|(_, h)| h.upgrade())
        {
            return Ok(h);
        }
        let hub = Hub::own(bind)?;
        hubs.push((bind, Arc::downgrade(&hub)));
        Ok(hub)
    }

    fn live_members(&self) -> Vec<Arc<Udp>> {
        self.members
            .lock()
            .map(|m| m.iter().filter_map(Weak::upgrade).collect())
            .unwrap_or_default()
    }

    /// Adds a link and starts the socket's reader if it is not running.
    fn add_member(self: &Arc<Self>, udp: &Arc<Udp>) -> std::io::Result<()> {
        if let Ok(mut m) = self.members.lock() {
            m.retain(|w| w.strong_count() > 0);
            m.push(Arc::downgrade(udp));
        }
        self.reroute();
        if !self.reading.swap(true, std::sync::atomic::Ordering::AcqRel) {
            // Registered for reading only: the links send on the socket from other threads
            // (the control loop), and a registration that also waits for writability would be
            // woken by every datagram they send (each sent datagram's buffer freed is a new
            // "writable" edge), a worker thread woken per setpoint for nothing.
            let sock = self.socket.try_clone()?;
            // SAFETY: the `AsyncFd` owns the socket, so its descriptor stays open and the same
            // until the `AsyncFd` is dropped (tokio's condition for registering it).
            let sock = unsafe {
                tokio::io::unix::AsyncFd::register_with_interest(
                    sock,
                    tokio::io::Interest::READABLE,
                )
            }
            .map_err(std::io::Error::from)?;
            tokio::spawn(read_loop(Arc::downgrade(self), sock));
        }
        Ok(())
    }

    /// A link for `system` is coming (see [`Hub::pending`]).
    fn announce(&self, system: u8) {
        if let Ok(mut p) = self.pending.lock() {
            *p.entry(system).or_insert(0) += 1;
        }
    }

    /// A link announced for `system` subscribed or is gone.
    fn withdraw(&self, system: u8) {
        if let Ok(mut p) = self.pending.lock() {
            if let Some(n) = p.get_mut(&system) {
                *n = n.saturating_sub(1);
                if *n == 0 {
                    p.remove(&system);
                }
            }
        }
    }

    /// The links' systems changed (a link joined, or a pin took a system id): the next
    /// datagram rebuilds the route.
    fn reroute(&self) {
        self.stale.store(true, std::sync::atomic::Ordering::Release);
    }

    /// The route, rebuilt first if it is stale (held while a datagram is sorted; a pin taken
    /// meanwhile marks it stale again, it never waits for this lock).
    fn route(&self) -> Option<std::sync::MutexGuard<'_, Route>> {
        let mut route = self.route.lock().ok()?;
        if self.stale.swap(false, std::sync::atomic::Ordering::AcqRel) {
            let links: Vec<Arc<Udp>> = self.live_members();
            route.by_system.clear();
            for (i, l) in links.iter().enumerate() {
                if let Some(s) = l.system() {
                    // The first link of a system takes its frames (as a scan in order would).
                    route.by_system.entry(s).or_insert(i);
                }
            }
            route.links = links.iter().map(Arc::downgrade).collect();
        }
        Some(route)
    }

    /// Sorts one datagram's frames to the links on this socket. With one link it takes
    /// everything (as [`Udp::parse`] does); with several, each system's frames go to the link
    /// of that system, frames of systems nobody flies are foreign, and noise is counted by the
    /// link whose vehicle sent it (else the first). A datagram costs its frames, not the number
    /// of links on the port: the links are found by system id in the route.
    fn dispatch(
        &self,
        datagram: &[u8],
        from: SocketAddr,
        now: Instant,
    ) -> Vec<(Arc<Udp>, Received)> {
        let Some(route) = self.route() else {
            return Vec::new();
        };
        let link = |i: usize| route.links.get(i).and_then(Weak::upgrade);
        let pending = self.pending.lock().map(|p| p.clone()).unwrap_or_default();
        if route.links.len() <= 1 && pending.is_empty() {
            let Some(only) = link(0) else {
                if !route.links.is_empty() {
                    self.reroute(); // it is gone
                }
                return Vec::new();
            };
            drop(route);
            let got = only.parse_at(datagram, from, now);
            return vec![(only, got)];
        }
        let Some(first) = link(0) else {
            self.reroute();
            return Vec::new();
        };
        let frames = split_frames(datagram, first.signing.as_ref());
        // Each frame's link, resolved under the route's lock; the frames are taken after it is
        // released (taking a frame may pin, which reroutes).
        let targets: Vec<Dest> = frames
            .messages
            .iter()
            .map(|(h, _, _)| {
                let system = u8::try_from(h.system_id).ok();
                let Some(i) = system.and_then(|s| route.by_system.get(&s).copied()) else {
                    return match system.is_some_and(|s| pending.contains_key(&s)) {
                        true => Dest::Pending,
                        false => Dest::Nobody,
                    };
                };
                link(i).map_or_else(
                    || {
                        self.reroute();
                        Dest::Nobody
                    },
                    Dest::Link,
                )
            })
            .collect();
        // Who sent the datagram, for its noise and its foreign frames: only looked up when
        // there is any (it visits every link).
        let foreign = targets.iter().any(|t| matches!(t, Dest::Nobody));
        let sender = (frames.garbage_bytes > 0 || frames.undecodable > 0 || foreign).then(|| {
            route
                .links
                .iter()
                .filter_map(Weak::upgrade)
                .find(|m| m.peer() == Some(from))
                .unwrap_or_else(|| first.clone())
        });
        drop(route);
        let mut outs: Vec<(Arc<Udp>, Received)> = Vec::with_capacity(1);
        fn slot(outs: &mut Vec<(Arc<Udp>, Received)>, l: &Arc<Udp>) -> usize {
            match outs.iter().position(|(o, _)| Arc::ptr_eq(o, l)) {
                Some(i) => i,
                None => {
                    outs.push((l.clone(), Received::default()));
                    outs.len() - 1
                }
            }
        }
        if let Some(s) = &sender {
            let i = slot(&mut outs, s);
            outs[i].1.garbage_bytes = frames.garbage_bytes;
            outs[i].1.undecodable = frames.undecodable;
        }
        for ((header, m, version), target) in frames.messages.into_iter().zip(targets) {
            match (target, &sender) {
                (Dest::Link(l), _) => {
                    let i = slot(&mut outs, &l);
                    l.take(header, m, version, from, now, &mut outs[i].1);
                }
                (Dest::Nobody, Some(s)) => {
                    let i = slot(&mut outs, s);
                    outs[i].1.foreign += 1;
                }
                // Its link is starting: as if it came before the daemon did.
                (Dest::Pending, _) => {}
                (Dest::Nobody, None) => {} // not reached: a foreign frame looks the sender up
            }
        }
        outs.retain(|(_, r)| {
            !r.messages.is_empty()
                || r.garbage_bytes + r.undecodable + r.spoofed + r.foreign > 0
                || r.pinned.is_some()
        });
        outs
    }
}

/// Where a frame on a shared port goes.
enum Dest {
    /// The link of its system.
    Link(Arc<Udp>),
    /// Its system's link is configured and not reading yet: dropped, not counted.
    Pending,
    /// A system nobody flies here: foreign.
    Nobody,
}

/// One datagram from a non-blocking socket registered for reading.
async fn recv_from(
    sock: &tokio::io::unix::AsyncFd<UdpSocket>,
    buf: &mut [u8],
) -> std::io::Result<(usize, SocketAddr)> {
    loop {
        let mut ready = sock.readable().await?;
        if let Ok(r) = ready.try_io(|s| s.get_ref().recv_from(buf)) {
            return r;
        }
    }
}

/// The one reader of a socket, until the last link on it is gone (checked every second: one
/// timer for the socket, not one per datagram).
async fn read_loop(hub: Weak<Hub>, sock: tokio::io::unix::AsyncFd<UdpSocket>) {
    let mut buf = vec![0u8; 65_536];
    let mut check = tokio::time::interval(Duration::from_secs(1));
    check.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    check.reset();
    loop {
        let r = tokio::select! {
            _ = check.tick() => None,
            r = recv_from(&sock, &mut buf) => Some(r),
        };
        let Some(hub) = hub.upgrade() else {
            return;
        };
        match r {
            None => {
                if hub.live_members().is_empty() {
                    hub.reading
                        .store(false, std::sync::atomic::Ordering::Release);
                    // A link that joined meanwhile saw the reader running: keep it.
                    if hub.live_members().is_empty()
                        || hub.reading.swap(true, std::sync::atomic::Ordering::AcqRel)
                    {
                        return;
                    }
                }
            }
            // ICMP "port unreachable" from a vehicle not up yet, and the like.
            Some(Err(_)) => tokio::time::sleep(Duration::from_millis(5)).await,
            Some(Ok((n, from))) => {
                let now = Instant::now();
                for (udp, got) in hub.dispatch(&buf[..n], from, now) {
                    if let (Some((rx, _)), false) = (&udp.rec, got.messages.is_empty()) {
                        rx.bytes(now, &buf[..n]);
                    }
                    udp.deliver(got);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::codec;

    /// A spent budget holds setpoints and the rest first, then poses; heartbeats and commands
    /// always go out; a second later it carries setpoints again.
    #[test]
    fn a_capped_budget_sends_control_first_then_poses_then_setpoints() {
        let b = Budget::of_baud(9600); // 864 B/s, a bucket of 86.4 B
        let t = Instant::now();
        assert!(b.admit(Priority::Setpoint, 60, t));
        // 26.4 B left: a setpoint (60) is held, a pose (60) goes into debt, a heartbeat too.
        assert!(!b.admit(Priority::Setpoint, 60, t));
        assert!(b.admit(Priority::Pose, 60, t));
        assert!(
            b.admit(Priority::Pose, 60, t),
            "within half a bucket of debt"
        );
        assert!(
            !b.admit(Priority::Pose, 60, t),
            "past half a bucket of debt"
        );
        assert!(b.admit(Priority::Control, 21, t));
        assert!(b.admit(Priority::Control, 21, t));
        assert!(!b.admit(Priority::Other, 20, t));
        assert_eq!(b.held(), [0, 1, 1, 1]);
        // A second later the bucket is full again (and no fuller).
        let later = t + Duration::from_secs(1);
        assert!(b.admit(Priority::Other, 20, later));
        assert!(b.admit(Priority::Setpoint, 60, later));
        assert!(!b.admit(Priority::Setpoint, 60, later));
    }

    #[test]
    fn what_a_capped_link_sends_first() {
        use mavlink::dialects::common::*;
        assert_eq!(
            Priority::of(&MavMessage::HEARTBEAT(HEARTBEAT_DATA::default())),
            Priority::Control
        );
        assert_eq!(
            Priority::of(&MavMessage::COMMAND_LONG(COMMAND_LONG_DATA::default())),
            Priority::Control
        );
        assert_eq!(
            Priority::of(&MavMessage::ODOMETRY(ODOMETRY_DATA::default())),
            Priority::Pose
        );
        assert_eq!(
            Priority::of(&MavMessage::SET_POSITION_TARGET_LOCAL_NED(
                SET_POSITION_TARGET_LOCAL_NED_DATA::default()
            )),
            Priority::Setpoint
        );
        assert_eq!(
            Priority::of(&MavMessage::TIMESYNC(TIMESYNC_DATA::default())),
            Priority::Other
        );
    }

    fn pair() -> (Udp, Udp) {
        let a = Udp::open("udpin:127.0.0.1:0", None).unwrap().unwrap();
        let b = Udp::open(&format!("udpout:{}", a.local_addr().unwrap()), None)
            .unwrap()
            .unwrap();
        (a, b)
    }

    fn recv(u: &Udp) -> (Vec<u8>, SocketAddr) {
        u.hub.socket.set_nonblocking(false).unwrap();
        u.hub
            .socket
            .set_read_timeout(Some(std::time::Duration::from_secs(5)))
            .unwrap();
        let mut buf = [0u8; 2048];
        let (n, from) = u.hub.socket.recv_from(&mut buf).unwrap();
        (buf[..n].to_vec(), from)
    }

    #[test]
    fn frames_round_trip_with_consecutive_sequence_numbers() {
        let (a, b) = pair();
        let h = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 77, // ignored: the transport numbers its frames
        };
        assert_eq!(a.send(h, &codec::gcs_heartbeat()).unwrap(), 0, "nobody yet");
        for _ in 0..3 {
            assert!(b.send(h, &vehicle_heartbeat()).unwrap() > 0);
        }
        let mut seqs = Vec::new();
        for _ in 0..3 {
            let (d, from) = recv(&a);
            let r = a.parse(&d, from);
            assert_eq!(
                (r.messages.len(), r.garbage_bytes, r.undecodable),
                (1, 0, 0)
            );
            assert_eq!(r.messages[0].0.system_id, 255);
            seqs.push(r.messages[0].0.sequence);
        }
        assert_eq!(seqs, [0, 1, 2]);
        // `a` learned where to reply.
        assert!(a.send(h, &codec::gcs_heartbeat()).unwrap() > 0);
    }

    #[test]
    fn garbage_is_counted_byte_for_byte_and_frames_around_it_survive() {
        let (a, b) = pair();
        let h = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 0,
        };
        b.send(h, &vehicle_heartbeat()).unwrap();
        let (frame, from) = recv(&a);
        // Noise, a frame, a frame with a bad CRC, noise with a fake magic byte, a frame.
        let mut corrupt = frame.clone();
        let n = corrupt.len();
        corrupt[n - 1] ^= 0xff;
        let mut d = b"hello".to_vec();
        d.extend_from_slice(&frame);
        d.extend_from_slice(&corrupt);
        d.extend_from_slice(b"\xfd\x09\x00\x00junk");
        d.extend_from_slice(&frame);
        let r = a.parse(&d, from);
        assert_eq!(r.messages.len(), 2);
        assert_eq!(r.garbage_bytes, 5 + corrupt.len() + 8);
        // A datagram of pure noise: all of it counted, no frame, reply address unchanged.
        let r = a.parse(b"not mavlink at all", "127.0.0.1:9".parse().unwrap());
        assert_eq!((r.messages.len(), r.garbage_bytes), (0, 18));
        assert_eq!(*a.dest.lock().unwrap(), Some(from));
    }

    /// A datagram many frames long (far past the reader's one frame of read-ahead), with noise
    /// between some of them: every frame comes out, in order, every other byte is counted.
    #[test]
    fn a_datagram_longer_than_the_readers_buffer_gives_every_frame() {
        let (a, b) = pair();
        let h = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 0,
        };
        b.send(h, &vehicle_heartbeat()).unwrap();
        let (frame, from) = recv(&a);
        let (mut d, mut noise) = (Vec::new(), 0);
        for k in 0..100 {
            d.extend_from_slice(&frame);
            if k % 7 == 3 {
                d.extend_from_slice(b"noise");
                noise += 5;
            }
        }
        assert!(d.len() > 4 * mavlink::consts::MAX_FRAME_SIZE);
        let r = a.parse(&d, from);
        assert_eq!(r.messages.len(), 100);
        assert_eq!(r.garbage_bytes, noise);
        assert_eq!(r.undecodable, 0);
    }

    #[test]
    fn with_a_key_unsigned_frames_count_as_garbage() {
        let key = [7u8; 32];
        let signing = || {
            Some(SigningData::from_config(mavlink::SigningConfig::new(
                key, 0, true, false,
            )))
        };
        let a = Udp::open("udpin:127.0.0.1:0", signing()).unwrap().unwrap();
        let dest = format!("udpout:{}", a.local_addr().unwrap());
        let signed = Udp::open(&dest, signing()).unwrap().unwrap();
        let unsigned = Udp::open(&dest, None).unwrap().unwrap();
        let h = MavHeader::default();
        signed.send(h, &vehicle_heartbeat()).unwrap();
        let (d, from) = recv(&a);
        assert_eq!(a.parse(&d, from).messages.len(), 1);
        unsigned.send(h, &vehicle_heartbeat()).unwrap();
        let (d, from) = recv(&a);
        let r = a.parse(&d, from);
        assert_eq!((r.messages.len(), r.garbage_bytes), (0, d.len()));
    }

    fn vehicle_heartbeat() -> MavMessage {
        use mavlink::dialects::common::{MavAutopilot, MavType, HEARTBEAT_DATA};
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            ..HEARTBEAT_DATA::default()
        })
    }

    fn from_system(system: u32) -> MavHeader {
        MavHeader {
            system_id: system,
            component_id: 1,
            sequence: 0,
        }
    }

    #[test]
    fn udpin_pins_the_vehicle_at_its_first_heartbeat_and_drops_everyone_else() {
        let a = Udp::open("udpin:127.0.0.1:0", None)
            .unwrap()
            .unwrap()
            .with_identity(None, Duration::from_secs(3));
        let to_a = format!("udpout:{}", a.local_addr().unwrap());
        let vehicle = Udp::open(&to_a, None).unwrap().unwrap();
        let attacker = Udp::open(&to_a, None).unwrap().unwrap();
        let t0 = Instant::now();
        // A ground station's heartbeat pins nothing.
        attacker
            .send(from_system(1), &codec::gcs_heartbeat())
            .unwrap();
        let (d, from) = recv(&a);
        let r = a.parse_at(&d, from, t0);
        assert_eq!((r.messages.len(), r.foreign, r.pinned), (0, 1, None));
        assert_eq!(a.peer(), None);
        // The vehicle's heartbeat pins its address.
        vehicle.send(from_system(1), &vehicle_heartbeat()).unwrap();
        let (d, vehicle_addr) = recv(&a);
        let r = a.parse_at(&d, vehicle_addr, t0);
        assert_eq!((r.messages.len(), r.pinned), (1, Some(vehicle_addr)));
        // Spoofed (the vehicle's id from elsewhere) and foreign (another system) frames are
        // dropped and counted; the reply address stays the vehicle's.
        attacker.send(from_system(1), &vehicle_heartbeat()).unwrap();
        let (d, attacker_addr) = recv(&a);
        let r = a.parse_at(&d, attacker_addr, t0 + Duration::from_millis(500));
        assert_eq!((r.messages.len(), r.spoofed, r.foreign), (0, 1, 0));
        attacker.send(from_system(7), &vehicle_heartbeat()).unwrap();
        let (d, from) = recv(&a);
        let r = a.parse_at(&d, from, t0 + Duration::from_millis(600));
        assert_eq!((r.messages.len(), r.spoofed, r.foreign), (0, 0, 1));
        assert_eq!(a.peer(), Some(vehicle_addr));
        a.send(from_system(255), &codec::gcs_heartbeat()).unwrap();
        let (_, from) = recv(&vehicle);
        assert_eq!(
            from,
            a.local_addr().unwrap(),
            "the vehicle gets our replies"
        );
        // Its other frames (other components, other systems behind it) still come through.
        vehicle
            .send(from_system(1), &codec::gcs_heartbeat())
            .unwrap();
        let (d, from) = recv(&a);
        assert_eq!(
            a.parse_at(&d, from, t0 + Duration::from_secs(1))
                .messages
                .len(),
            1
        );
        // The vehicle moved: once its old address is silent for the timeout, its heartbeat
        // from the new address re-pins — and not before.
        attacker.send(from_system(1), &vehicle_heartbeat()).unwrap();
        let (d, new_addr) = recv(&a);
        let r = a.parse_at(&d, new_addr, t0 + Duration::from_millis(3500));
        assert_eq!(
            (r.spoofed, r.pinned),
            (1, None),
            "heard 2.5 s ago: not silent yet"
        );
        attacker.send(from_system(1), &vehicle_heartbeat()).unwrap();
        let (d, new_addr) = recv(&a);
        let r = a.parse_at(&d, new_addr, t0 + Duration::from_millis(4100));
        assert_eq!(
            (r.spoofed, r.pinned),
            (1, None),
            "silent, but the link is not lost yet"
        );
        a.set_lost(true);
        attacker.send(from_system(1), &vehicle_heartbeat()).unwrap();
        let (d, new_addr) = recv(&a);
        let r = a.parse_at(&d, new_addr, t0 + Duration::from_millis(4200));
        assert_eq!((r.messages.len(), r.pinned), (1, Some(new_addr)));
        assert_eq!(a.peer(), Some(new_addr));
    }

    #[test]
    fn a_configured_system_is_the_only_one_pinned() {
        let a = Udp::open("udpin:127.0.0.1:0", None)
            .unwrap()
            .unwrap()
            .with_identity(Some(2), Duration::from_secs(3));
        let other = Udp::open(&format!("udpout:{}", a.local_addr().unwrap()), None)
            .unwrap()
            .unwrap();
        other.send(from_system(1), &vehicle_heartbeat()).unwrap();
        let (d, from) = recv(&a);
        let r = a.parse(&d, from);
        assert_eq!((r.messages.len(), r.foreign, r.pinned), (0, 1, None));
        other.send(from_system(2), &vehicle_heartbeat()).unwrap();
        let (d, from) = recv(&a);
        assert_eq!(a.parse(&d, from).pinned, Some(from));
    }

    #[test]
    fn udpout_takes_frames_from_its_peer_only() {
        let vehicle = Udp::open("udpin:127.0.0.1:0", None).unwrap().unwrap();
        let b = Udp::open(&format!("udpout:{}", vehicle.local_addr().unwrap()), None)
            .unwrap()
            .unwrap();
        b.send(from_system(255), &codec::gcs_heartbeat()).unwrap();
        let (_, b_addr) = recv(&vehicle);
        let peer = vehicle.local_addr().unwrap();
        let frame = |system: u32| {
            let mut buf = [0u8; mavlink::consts::MAX_FRAME_SIZE];
            let n = mavlink::write_versioned_msg_signed(
                &mut &mut buf[..],
                MavlinkVersion::V2,
                from_system(system),
                &vehicle_heartbeat(),
                None,
            )
            .unwrap();
            buf[..n].to_vec()
        };
        let r = b.parse(&frame(1), peer);
        assert_eq!(r.messages.len(), 1, "from the configured peer");
        let stranger: SocketAddr = "127.0.0.1:9".parse().unwrap();
        let r = b.parse(&frame(1), stranger);
        assert_eq!((r.messages.len(), r.spoofed), (0, 1));
        let r = b.parse(&frame(9), stranger);
        assert_eq!((r.messages.len(), r.foreign), (0, 1));
        assert_eq!(b.peer(), Some(peer));
        let _ = b_addr;
    }

    #[test]
    fn a_vehicle_that_speaks_mavlink_1_is_answered_in_mavlink_1() {
        let a = Udp::open("udpin:127.0.0.1:0", None).unwrap().unwrap();
        let vehicle = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut buf = [0u8; mavlink::consts::MAX_FRAME_SIZE];
        let n = mavlink::write_versioned_msg_signed(
            &mut &mut buf[..],
            MavlinkVersion::V1,
            from_system(1),
            &vehicle_heartbeat(),
            None,
        )
        .unwrap();
        assert_eq!(buf[0], 0xFE, "a v1 frame");
        let r = a.parse(&buf[..n], vehicle.local_addr().unwrap());
        assert_eq!(r.messages.len(), 1);
        assert!(a.speaks_v1());
        assert!(a.send(from_system(255), &codec::gcs_heartbeat()).unwrap() > 0);
        vehicle
            .set_read_timeout(Some(std::time::Duration::from_secs(5)))
            .unwrap();
        let mut got = [0u8; 512];
        let (k, _) = vehicle.recv_from(&mut got).unwrap();
        assert_eq!(got[0], 0xFE, "answered in v1: {:02x?}", &got[..k]);
        // ODOMETRY (id 331) does not exist in v1: not sent.
        let odo = codec::external_pose(
            crate::link::flavour::Flavour::Ardupilot,
            0,
            crate::geometry::Vec3::zeros(),
            crate::geometry::Quat::identity(),
            crate::geometry::Vec3::zeros(),
        );
        assert_eq!(a.send(from_system(255), &odo).unwrap(), 0);
    }

    /// A setpoint and a vision pose of the same step leave in one datagram, the setpoint first,
    /// each its own frame with the next sequence number, read back by the mavlink crate's own
    /// stream reader (as the mock vehicle and the autopilots read a datagram: every byte).
    #[test]
    fn a_bundle_is_one_datagram_of_whole_frames_in_order() {
        let vehicle = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let b = Udp::open(&format!("udpout:{}", vehicle.local_addr().unwrap()), None)
            .unwrap()
            .unwrap();
        let pose = codec::external_pose(
            crate::link::flavour::Flavour::Px4,
            7,
            crate::geometry::Vec3::new(1.0, 2.0, -1.0),
            crate::geometry::Quat::identity(),
            crate::geometry::Vec3::zeros(),
        );
        let hb = codec::gcs_heartbeat();
        let n = b.send_all(from_system(255), &[&hb, &pose]).unwrap();
        vehicle
            .set_read_timeout(Some(std::time::Duration::from_secs(5)))
            .unwrap();
        let mut got = [0u8; 2048];
        let (k, _) = vehicle.recv_from(&mut got).unwrap();
        assert_eq!(k, n, "one datagram holds both");
        let mut reader = mavlink::MavlinkReader::new(&got[..k]);
        let (h1, m1) = reader.read_any_message::<MavMessage>().unwrap();
        let (h2, m2) = reader.read_any_message::<MavMessage>().unwrap();
        assert!(matches!(m1, MavMessage::HEARTBEAT(_)), "{m1:?}");
        let MavMessage::VISION_POSITION_ESTIMATE(v) = m2 else {
            panic!("the pose second: {m2:?}")
        };
        assert_eq!((v.usec, v.x, v.y, v.z), (7, 1.0, 2.0, -1.0));
        assert_eq!(h2.sequence, h1.sequence.wrapping_add(1));
        // The next datagram carries on the sequence.
        b.send(from_system(255), &hb).unwrap();
        let (k, _) = vehicle.recv_from(&mut got).unwrap();
        let mut reader = mavlink::MavlinkReader::new(&got[..k]);
        let (h3, _) = reader.read_any_message::<MavMessage>().unwrap();
        assert_eq!(h3.sequence, h2.sequence.wrapping_add(1));
    }

    fn frames(msgs: &[(u32, MavMessage)]) -> Vec<u8> {
        let mut d = Vec::new();
        for (sys, m) in msgs {
            mavlink::write_versioned_msg(&mut d, MavlinkVersion::V2, from_system(*sys), m).unwrap();
        }
        d
    }

    fn free_port() -> u16 {
        UdpSocket::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port()
    }

    /// A router in front of a swarm: every vehicle's frames come from one address. Each link on
    /// the shared port gets its own system's frames only, pins the router for it, and a frame
    /// that claims one of the systems from elsewhere is that link's spoof.
    #[test]
    fn links_sharing_a_udpin_port_are_sorted_by_system_id() {
        let addr = format!("udpin:127.0.0.1:{}", free_port());
        let one = Udp::open(&addr, None)
            .unwrap()
            .unwrap()
            .with_identity(Some(1), Duration::from_secs(3));
        let two = Udp::open(&addr, None)
            .unwrap()
            .unwrap()
            .with_identity(Some(2), Duration::from_secs(3));
        let (one, two) = (Arc::new(one), Arc::new(two));
        one.hub.members.lock().unwrap().push(Arc::downgrade(&one));
        two.hub.members.lock().unwrap().push(Arc::downgrade(&two));
        assert_eq!(one.local_addr().unwrap(), two.local_addr().unwrap());
        assert_eq!((one.sharing(), two.sharing()), (2, 2));
        let router: SocketAddr = "127.0.0.1:40001".parse().unwrap();
        let t0 = Instant::now();
        let d = frames(&[
            (2, vehicle_heartbeat()),
            (1, vehicle_heartbeat()),
            (7, vehicle_heartbeat()),
        ]);
        let got = one.hub.dispatch(&d, router, t0);
        let of = |u: &Arc<Udp>| {
            got.iter()
                .find(|(m, _)| Arc::ptr_eq(m, u))
                .map(|(_, r)| r)
                .unwrap()
        };
        let (r1, r2) = (of(&one), of(&two));
        assert_eq!(r1.messages.len(), 1);
        assert_eq!(r1.messages[0].0.system_id, 1);
        assert_eq!(r2.messages.len(), 1);
        assert_eq!(r2.messages[0].0.system_id, 2);
        assert_eq!((r1.pinned, r2.pinned), (Some(router), Some(router)));
        assert_eq!(r1.foreign + r2.foreign, 1, "system 7 is nobody's");
        assert_eq!((one.peer(), two.peer()), (Some(router), Some(router)));
        // System 2 from another address: two's spoof, one never sees it.
        let elsewhere: SocketAddr = "127.0.0.1:40002".parse().unwrap();
        let got = one
            .hub
            .dispatch(&frames(&[(2, vehicle_heartbeat())]), elsewhere, t0);
        assert_eq!(got.len(), 1);
        assert!(Arc::ptr_eq(&got[0].0, &two));
        assert_eq!((got[0].1.spoofed, got[0].1.messages.len()), (1, 0));
        assert_eq!(two.peer(), Some(router), "never moved");
    }

    /// A port with a router's worth of links: each frame still reaches its own system's link
    /// (found by system id, not by visiting the others), noise is the sender's, and the frames
    /// of a link that is gone are foreign from then on.
    #[test]
    fn a_busy_shared_port_routes_by_system_id_and_forgets_a_link_that_is_gone() {
        let addr = format!("udpin:127.0.0.1:{}", free_port());
        let mut links: Vec<Arc<Udp>> = (1..=200u8)
            .map(|sys| {
                Arc::new(
                    Udp::open(&addr, None)
                        .unwrap()
                        .unwrap()
                        .with_identity(Some(sys), Duration::from_secs(3)),
                )
            })
            .collect();
        let hub = links[0].hub.clone();
        for l in &links {
            hub.members.lock().unwrap().push(Arc::downgrade(l));
        }
        hub.reroute();
        let router: SocketAddr = "127.0.0.1:40003".parse().unwrap();
        let t0 = Instant::now();
        let only = |got: &[(Arc<Udp>, Received)]| {
            assert_eq!(got.len(), 1, "one link's datagram");
            got[0].0.system()
        };
        for sys in [137u32, 20, 200] {
            let got = hub.dispatch(&frames(&[(sys, vehicle_heartbeat())]), router, t0);
            assert_eq!(only(&got), Some(sys as u8));
            assert_eq!(
                (got[0].1.messages.len(), got[0].1.pinned),
                (1, Some(router))
            );
        }
        // Noise in front of a frame: counted once, by a link pinned to the sender (behind a
        // router, the first of them); the frame still reaches its own.
        let mut d = vec![0x55u8; 7];
        d.extend(frames(&[(137, vehicle_heartbeat())]));
        let got = hub.dispatch(&d, router, t0);
        assert_eq!(got.iter().map(|(_, r)| r.garbage_bytes).sum::<usize>(), 7);
        assert!(got
            .iter()
            .all(|(l, r)| r.garbage_bytes == 0 || l.peer() == Some(router)));
        let to_137: Vec<_> = got.iter().filter(|(_, r)| !r.messages.is_empty()).collect();
        assert_eq!(to_137.len(), 1);
        assert_eq!(to_137[0].0.system(), Some(137));
        drop(to_137);
        // Vehicle 20's link is gone: its system's frames are nobody's now (foreign, counted by
        // a link pinned to the sender), and the others still route.
        drop(got);
        links.remove(19);
        let got = hub.dispatch(&frames(&[(20, vehicle_heartbeat())]), router, t0);
        assert!(got
            .iter()
            .all(|(l, r)| l.system() != Some(20) && r.messages.is_empty()));
        assert_eq!(got.iter().map(|(_, r)| r.foreign).sum::<usize>(), 1);
        let got = hub.dispatch(&frames(&[(200, vehicle_heartbeat())]), router, t0);
        assert_eq!(only(&got), Some(200));
    }

    /// Two vehicles that both report to the ground station's one port, from their own
    /// addresses, over real sockets: each session's inbox holds its vehicle's frames, and each
    /// link's sends reach its own vehicle only.
    /// Runs `test` in a runtime (the hub's reader is a task) with a maker of links configured
    /// for a system id, all on one fresh `udpin` port.
    fn shared_port<F, Fut>(test: F)
    where
        F: FnOnce(Box<dyn Fn(u8) -> Arc<Udp>>) -> Fut,
        Fut: std::future::Future<Output = ()>,
    {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let addr = format!("udpin:127.0.0.1:{}", free_port());
        let link = move |sys: u8| {
            Arc::new(
                Udp::open(&addr, None)
                    .unwrap()
                    .unwrap()
                    .with_identity(Some(sys), Duration::from_secs(3)),
            )
        };
        rt.block_on(test(Box::new(link)));
    }

    #[test]
    fn two_vehicles_on_one_port_each_get_their_own_traffic() {
        shared_port(|link| async move {
            let (one, two) = (link(1), link(2));
            let (mut in1, mut in2) = (one.subscribe().unwrap(), two.subscribe().unwrap());
            let to = one.local_addr().unwrap();
            let v1 = UdpSocket::bind("127.0.0.1:0").unwrap();
            let v2 = UdpSocket::bind("127.0.0.1:0").unwrap();
            v2.send_to(&frames(&[(2, vehicle_heartbeat())]), to)
                .unwrap();
            v1.send_to(&frames(&[(1, vehicle_heartbeat())]), to)
                .unwrap();
            let five = Duration::from_secs(5);
            let r1 = tokio::time::timeout(five, in1.recv())
                .await
                .unwrap()
                .unwrap();
            let r2 = tokio::time::timeout(five, in2.recv())
                .await
                .unwrap()
                .unwrap();
            assert_eq!(r1.messages[0].0.system_id, 1);
            assert_eq!(r1.pinned, Some(v1.local_addr().unwrap()));
            assert_eq!(r2.messages[0].0.system_id, 2);
            assert_eq!(r2.pinned, Some(v2.local_addr().unwrap()));
            let gcs = MavHeader {
                system_id: 255,
                component_id: 190,
                sequence: 0,
            };
            assert!(one.send(gcs, &codec::gcs_heartbeat()).unwrap() > 0);
            v1.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
            let mut buf = [0u8; 512];
            assert!(
                v1.recv_from(&mut buf).is_ok(),
                "vehicle 1 got its link's frame"
            );
            v2.set_nonblocking(true).unwrap();
            assert!(v2.recv_from(&mut buf).is_err(), "vehicle 2 did not");
        });
    }

    /// The daemon starts the links of a shared port one by one while the vehicles already send:
    /// a configured vehicle's frames before its link reads are dropped quietly, not foreign to
    /// the link that is reading; a system nobody configured stays foreign, and so does one whose
    /// link was dropped before it read.
    #[test]
    fn a_vehicle_whose_link_is_starting_is_not_foreign_to_the_others() {
        shared_port(|link| async move {
            let (one, two, three) = (link(1), link(2), link(3));
            let mut in1 = one.subscribe().unwrap();
            let to = one.local_addr().unwrap();
            let v = UdpSocket::bind("127.0.0.1:0").unwrap();
            let five = Duration::from_secs(5);
            // Vehicle 2 (its link not reading yet), then a stranger (system 9): one datagram.
            v.send_to(
                &frames(&[(2, vehicle_heartbeat()), (9, vehicle_heartbeat())]),
                to,
            )
            .unwrap();
            let r = tokio::time::timeout(five, in1.recv())
                .await
                .unwrap()
                .unwrap();
            assert_eq!(r.foreign, 1, "the stranger only: {r:?}");
            assert!(r.messages.is_empty(), "{r:?}");
            // Its link reads now: vehicle 2's next heartbeat pins it there.
            let mut in2 = two.subscribe().unwrap();
            v.send_to(&frames(&[(2, vehicle_heartbeat())]), to).unwrap();
            let r = tokio::time::timeout(five, in2.recv())
                .await
                .unwrap()
                .unwrap();
            assert_eq!(r.messages.len(), 1, "{r:?}");
            assert_eq!(r.pinned, Some(v.local_addr().unwrap()));
            // Link 3 is gone before it read: system 3 is nobody's now.
            drop(three);
            v.send_to(&frames(&[(3, vehicle_heartbeat())]), to).unwrap();
            let r = tokio::time::timeout(five, in2.recv())
                .await
                .unwrap()
                .unwrap();
            assert_eq!((r.foreign, r.messages.len()), (1, 0), "{r:?}");
            assert!(in1.try_recv().is_err(), "link 1 got nothing more");
        });
    }

    #[test]
    fn only_udp_addresses_are_taken() {
        assert!(Udp::open("tcpout:127.0.0.1:5760", None).is_none());
        assert!(Udp::open("serial:/dev/ttyUSB0:57600", None).is_none());
        assert!(Udp::open("udpout:127.0.0.1", None).unwrap().is_err()); // no port
    }
}
