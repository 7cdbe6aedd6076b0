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
//! Framing, CRC and signing stay the crate's: frames are encoded with
//! [`mavlink::write_versioned_msg_signed`] and decoded with its reader; nothing here touches
//! MAVLink bytes by hand. One lock orders sequence numbers with writes, as the crate does.

use mavlink::dialects::common::MavMessage;
use mavlink::{MavHeader, MavlinkVersion, Message as _, SigningData};
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::sync::Mutex;

/// A UDP MAVLink endpoint shared by the session task (receive, send) and the tick thread (send).
pub struct Udp {
    socket: UdpSocket,
    /// `udpout`: the configured address. `udpin`: whoever last sent us a valid frame.
    dest: Mutex<Option<SocketAddr>>,
    fixed_dest: bool,
    /// The sequence counter, locked around encode + send so numbers follow write order.
    seq: Mutex<u8>,
    signing: Option<SigningData>,
}

/// What one datagram held.
#[derive(Debug, Default)]
pub struct Received {
    pub messages: Vec<(MavHeader, MavMessage)>,
    /// Bytes that were not part of a valid frame (noise, a bad CRC, a bad or missing signature).
    pub garbage_bytes: usize,
    /// Valid frames whose payload the dialect could not parse (unknown message id).
    pub undecodable: usize,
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
        let n = mavlink::write_versioned_msg_signed(
            &mut &mut buf[..],
            MavlinkVersion::V2,
            header,
            msg,
            self.signing.as_ref(),
        )
        .map_err(|e| std::io::Error::other(format!("encoding: {e}")))?;
        *seq = seq.wrapping_add(1);
        self.socket.send_to(&buf[..n], dest)
    }

    /// Parses one datagram from `from`. In `udpin` mode a datagram with a valid frame makes
    /// `from` the reply address (as the crate does, but noise cannot redirect our replies).
    pub fn parse(&self, datagram: &[u8], from: SocketAddr) -> Received {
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
                Ok(m) => out.messages.push((header, m)),
                Err(_) => out.undecodable += 1,
            }
        }
        out.garbage_bytes = datagram.len().saturating_sub(framed);
        if !self.fixed_dest && framed > 0 {
            if let Ok(mut d) = self.dest.lock() {
                *d = Some(from);
            }
        }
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
            assert!(b.send(h, &codec::gcs_heartbeat()).unwrap() > 0);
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
        b.send(h, &codec::gcs_heartbeat()).unwrap();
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
        signed.send(h, &codec::gcs_heartbeat()).unwrap();
        let (d, from) = recv(&a);
        assert_eq!(a.parse(&d, from).messages.len(), 1);
        unsigned.send(h, &codec::gcs_heartbeat()).unwrap();
        let (d, from) = recv(&a);
        let r = a.parse(&d, from);
        assert_eq!((r.messages.len(), r.garbage_bytes), (0, d.len()));
    }

    #[test]
    fn only_udp_addresses_are_taken() {
        assert!(Udp::open("tcpout:127.0.0.1:5760", None).is_none());
        assert!(Udp::open("serial:/dev/ttyUSB0:57600", None).is_none());
        assert!(Udp::open("udpout:127.0.0.1", None).unwrap().is_err()); // no port
    }
}
