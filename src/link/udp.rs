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
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// A UDP MAVLink endpoint shared by the session task (receive, send) and the tick thread (send).
pub struct Udp {
    socket: UdpSocket,
    /// `udpout`: the configured address. `udpin`: the pinned vehicle's address.
    dest: Mutex<Option<SocketAddr>>,
    fixed_dest: bool,
    /// `udpin`: who the vehicle is, once its first heartbeat arrived.
    pin: Mutex<Pin>,
    /// Pin only this system (the link's `target_system`).
    want_system: Option<u8>,
    /// Re-pin after the pinned address has been silent this long (the link-loss timeout).
    repin_after: Duration,
    /// The session declared the link lost: only then may the vehicle be re-pinned (so a spoofer
    /// cannot slip in at the instant the vehicle goes silent and hide the outage).
    lost: std::sync::atomic::AtomicBool,
    /// The vehicle's heartbeats arrive as MAVLink 1: answer in MAVLink 1 (as MAVROS and
    /// MAVProxy follow the vehicle's version; some radios and old firmware speak only v1).
    v1: std::sync::atomic::AtomicBool,
    /// The sequence counter, locked around encode + send so numbers follow write order.
    seq: Mutex<u8>,
    signing: Option<SigningData>,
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

/// A vehicle's own heartbeat (not a ground station's, not a companion's without an autopilot).
fn is_vehicle_heartbeat(m: &MavMessage) -> bool {
    use mavlink::dialects::common::{MavAutopilot, MavType};
    matches!(m, MavMessage::HEARTBEAT(hb)
        if hb.mavtype != MavType::MAV_TYPE_GCS && hb.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID)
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
            let socket = UdpSocket::bind(bind)?;
            socket.set_nonblocking(true)?;
            Ok(Udp {
                socket,
                fixed_dest: dest.is_some(),
                dest: Mutex::new(dest),
                pin: Mutex::new(Pin::default()),
                want_system: None,
                repin_after: Duration::from_secs(3),
                lost: std::sync::atomic::AtomicBool::new(false),
                v1: std::sync::atomic::AtomicBool::new(false),
                seq: Mutex::new(0),
                signing,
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

    /// Pins only `system` (when given), and re-pins a vehicle that moved after `repin_after` of
    /// silence from its old address.
    pub fn with_identity(mut self, system: Option<u8>, repin_after: Duration) -> Udp {
        self.want_system = system;
        self.repin_after = repin_after;
        self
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
        self.dest.lock().ok().and_then(|d| *d)
    }

    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.socket.local_addr()
    }

    /// A second handle on the socket for the async receive loop.
    pub fn async_socket(&self) -> std::io::Result<tokio::net::UdpSocket> {
        tokio::net::UdpSocket::from_std(self.socket.try_clone()?)
    }

    /// Encodes (MAVLink 2, signed if configured) and sends one message; never blocks. `Ok(0)`
    /// when there is nobody to send to yet (`udpin` before the vehicle's first frame).
    pub fn send(&self, header: MavHeader, msg: &MavMessage) -> std::io::Result<usize> {
        let Some(dest) = self.dest.lock().ok().and_then(|d| *d) else {
            return Ok(0);
        };
        let mut buf = [0u8; mavlink::consts::MAX_FRAME_SIZE];
        let mut seq = self
            .seq
            .lock()
            .map_err(|_| std::io::Error::other("sequence lock poisoned"))?;
        let header = MavHeader {
            sequence: *seq,
            ..header
        };
        let v1 = self.speaks_v1() && self.signing.is_none();
        if v1 && msg.message_id() > 255 {
            // MAVLink 1 carries message ids up to 255 only.
            return Ok(0);
        }
        let version = if v1 {
            MavlinkVersion::V1
        } else {
            MavlinkVersion::V2
        };
        let n = mavlink::write_versioned_msg_signed(
            &mut &mut buf[..],
            version,
            header,
            msg,
            self.signing.as_ref(),
        )
        .map_err(|e| std::io::Error::other(format!("encoding: {e}")))?;
        *seq = seq.wrapping_add(1);
        self.socket.send_to(&buf[..n], dest)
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
        let Ok(mut dest) = self.dest.lock() else {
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
                && is_vehicle_heartbeat(msg)
                && system <= 255
            {
                let wanted = self.want_system.is_none_or(|w| u32::from(w) == system);
                if wanted {
                    pin.system = Some(system as u8);
                    pin.last_heard = Some(now);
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
        if is_vehicle_heartbeat(msg) && wanted && (first || moved) {
            if moved {
                tracing::warn!(from = ?*dest, to = %from, system, "the vehicle moved to a new address (its old one silent for the link-loss timeout): re-pinned");
            }
            *dest = Some(from);
            pin.system = Some(system as u8);
            pin.last_heard = Some(now);
            out.pinned = Some(from);
            return true;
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
        let mut reader = mavlink::MavlinkReader::new(datagram);
        let mut framed = 0usize;
        // Until the end of the datagram (possibly inside a truncated frame).
        while let Ok(raw) = reader.read_any_raw_message_signed::<MavMessage>(self.signing.as_ref())
        {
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
                Ok(m) => {
                    if self.admit(header.system_id, &m, from, now, &mut out) {
                        if is_vehicle_heartbeat(&m) {
                            let v1 = matches!(raw.version(), MavlinkVersion::V1);
                            self.v1.store(v1, std::sync::atomic::Ordering::Relaxed);
                        }
                        out.messages.push((header, m));
                    }
                }
                Err(_) => out.undecodable += 1,
            }
        }
        out.garbage_bytes = datagram.len().saturating_sub(framed);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::codec;

    fn pair() -> (Udp, Udp) {
        let a = Udp::open("udpin:127.0.0.1:0", None).unwrap().unwrap();
        let b = Udp::open(&format!("udpout:{}", a.local_addr().unwrap()), None)
            .unwrap()
            .unwrap();
        (a, b)
    }

    fn recv(u: &Udp) -> (Vec<u8>, SocketAddr) {
        u.socket.set_nonblocking(false).unwrap();
        u.socket
            .set_read_timeout(Some(std::time::Duration::from_secs(5)))
            .unwrap();
        let mut buf = [0u8; 2048];
        let (n, from) = u.socket.recv_from(&mut buf).unwrap();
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
            crate::geometry::Vec3::ZERO,
            crate::geometry::Quat::IDENTITY,
            crate::geometry::Vec3::ZERO,
        );
        assert_eq!(a.send(from_system(255), &odo).unwrap(), 0);
    }

    #[test]
    fn only_udp_addresses_are_taken() {
        assert!(Udp::open("tcpout:127.0.0.1:5760", None).is_none());
        assert!(Udp::open("serial:/dev/ttyUSB0:57600", None).is_none());
        assert!(Udp::open("udpout:127.0.0.1", None).unwrap().is_err()); // no port
    }
}
