//! **Pure** VRPN (Virtual Reality Peripheral Network) framing and the `vrpn_Tracker Pos_Quat`
//! message, as VRPN 07.x writes them (`../shared/peers/vrpn`: `Format_Of_Protocol.txt`,
//! `vrpn_Connection.C` `marshall_message` / `write_vrpn_cookie`, `vrpn_Tracker.C` `encode_to`).
//!
//! - The **cookie** both sides write first: `"vrpn: ver. 07.38  0"` NUL-padded to 24 bytes (the
//!   digit is the remote-log mode). Only the major version has to match (up to the last '.').
//! - A **message**: five big-endian i32 — length (24 + the *unpadded* payload length), time
//!   seconds, microseconds, sender id, type id — and a sequence number, padded to 24 bytes; then
//!   the payload padded to a multiple of 8. Several messages share one TCP stream.
//! - Ids are each side's own: sender descriptions (type −1, header sender = the id described)
//!   and type descriptions (type −2) carry `u32 length (with NUL) · name · NUL`; a receiver maps
//!   the other side's ids by name. −3 is the UDP description, −4 log, −5 disconnect.
//! - `vrpn_Tracker Pos_Quat`: `i32 sensor · i32 padding · 3 × f64 position · 4 × f64 quaternion
//!   (x, y, z, w)`, all big-endian.

/// The cookie this side writes (VRPN 07.38's magic, remote logging off).
pub const COOKIE: &[u8; 24] = b"vrpn: ver. 07.38  0\0\0\0\0\0";
pub const COOKIE_LEN: usize = 24;
pub const HEADER: usize = 24;
/// Largest message taken.
pub const MAX_MESSAGE: usize = 1 << 20;

pub const SENDER_DESCRIPTION: i32 = -1;
pub const TYPE_DESCRIPTION: i32 = -2;
pub const UDP_DESCRIPTION: i32 = -3;
pub const POS_QUAT: &str = "vrpn_Tracker Pos_Quat";

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum VrpnError {
    #[error("not a VRPN server (its first bytes are not a VRPN cookie)")]
    NotVrpn,
    #[error("VRPN major version {0:?} (this client speaks 07)")]
    Version(String),
    #[error("message length {0} out of range")]
    BadLength(i64),
    #[error("truncated {0}")]
    Truncated(&'static str),
}

/// Checks the other side's cookie: "vrpn: ver. " and the same major version.
pub fn check_cookie(c: &[u8]) -> Result<(), VrpnError> {
    let text =
        std::str::from_utf8(&c[..c.len().min(COOKIE_LEN)]).map_err(|_| VrpnError::NotVrpn)?;
    let Some(ver) = text.strip_prefix("vrpn: ver. ") else {
        return Err(VrpnError::NotVrpn);
    };
    let major = ver.split('.').next().unwrap_or("");
    if major != "07" {
        return Err(VrpnError::Version(major.to_string()));
    }
    Ok(())
}

/// One message's header.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    pub sec: i32,
    pub usec: i32,
    pub sender: i32,
    pub kind: i32,
}

impl Header {
    pub fn time_s(&self) -> f64 {
        f64::from(self.sec) + f64::from(self.usec) * 1e-6
    }
}

fn i32_at(b: &[u8], at: usize) -> Option<i32> {
    b.get(at..at + 4)
        .map(|s| i32::from_be_bytes([s[0], s[1], s[2], s[3]]))
}

fn f64_at(b: &[u8], at: usize) -> Option<f64> {
    b.get(at..at + 8)
        .and_then(|s| s.try_into().ok())
        .map(f64::from_be_bytes)
}

fn padded(n: usize) -> usize {
    n.div_ceil(8) * 8
}

/// A message's header, its payload (unpadded) and the bytes it took in the stream.
pub type Message<'a> = (Header, &'a [u8], usize);

/// The first whole message of a byte stream: header, payload (unpadded) and the bytes it took;
/// `Ok(None)` while more are needed.
pub fn split_message(buf: &[u8]) -> Result<Option<Message<'_>>, VrpnError> {
    let Some(len) = i32_at(buf, 0) else {
        return Ok(None);
    };
    let len_u = usize::try_from(len).map_err(|_| VrpnError::BadLength(len.into()))?;
    if !(HEADER..=MAX_MESSAGE).contains(&len_u) {
        return Err(VrpnError::BadLength(len.into()));
    }
    let payload_len = len_u - HEADER;
    let total = HEADER + padded(payload_len);
    if buf.len() < total {
        return Ok(None);
    }
    let h = Header {
        sec: i32_at(buf, 4).unwrap_or(0),
        usec: i32_at(buf, 8).unwrap_or(0),
        sender: i32_at(buf, 12).unwrap_or(0),
        kind: i32_at(buf, 16).unwrap_or(0),
    };
    Ok(Some((h, &buf[HEADER..HEADER + payload_len], total)))
}

/// Appends one message.
pub fn encode_message(h: Header, seq: u32, payload: &[u8], out: &mut Vec<u8>) {
    out.extend_from_slice(&((HEADER + payload.len()) as i32).to_be_bytes());
    for v in [h.sec, h.usec, h.sender, h.kind] {
        out.extend_from_slice(&v.to_be_bytes());
    }
    out.extend_from_slice(&seq.to_be_bytes());
    out.extend_from_slice(payload);
    out.resize(out.len() + padded(payload.len()) - payload.len(), 0);
}

/// The name in a sender or type description.
pub fn description_name(payload: &[u8]) -> Option<&str> {
    let n = usize::try_from(i32_at(payload, 0)?).ok()?;
    let raw = payload.get(4..4 + n)?;
    let end = raw.iter().position(|&b| b == 0).unwrap_or(raw.len());
    std::str::from_utf8(&raw[..end]).ok()
}

/// Appends a sender (`kind` = [`SENDER_DESCRIPTION`]) or type description of `id`.
pub fn encode_description(kind: i32, id: i32, name: &str, sec: i32, usec: i32, out: &mut Vec<u8>) {
    let mut p = Vec::with_capacity(name.len() + 5);
    p.extend_from_slice(&((name.len() + 1) as i32).to_be_bytes());
    p.extend_from_slice(name.as_bytes());
    p.push(0);
    encode_message(
        Header {
            sec,
            usec,
            sender: id,
            kind,
        },
        0,
        &p,
        out,
    );
}

/// One tracker report.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PosQuat {
    pub sensor: i32,
    pub pos: [f64; 3],
    /// x, y, z, w.
    pub quat: [f64; 4],
}

/// Decodes a `vrpn_Tracker Pos_Quat` payload.
pub fn decode_pos_quat(p: &[u8]) -> Result<PosQuat, VrpnError> {
    if p.len() < 64 {
        return Err(VrpnError::Truncated("Pos_Quat"));
    }
    let f = |k: usize| f64_at(p, 8 + 8 * k).unwrap_or(f64::NAN);
    Ok(PosQuat {
        sensor: i32_at(p, 0).unwrap_or(0),
        pos: [f(0), f(1), f(2)],
        quat: [f(3), f(4), f(5), f(6)],
    })
}

/// Encodes a `vrpn_Tracker Pos_Quat` payload.
pub fn encode_pos_quat(r: &PosQuat) -> [u8; 64] {
    let mut b = [0u8; 64];
    b[0..4].copy_from_slice(&r.sensor.to_be_bytes());
    b[4..8].copy_from_slice(&r.sensor.to_be_bytes());
    for (k, v) in r.pos.iter().chain(&r.quat).enumerate() {
        b[8 + 8 * k..16 + 8 * k].copy_from_slice(&v.to_be_bytes());
    }
    b
}

/// What the other side's ids mean, learnt from its descriptions.
#[derive(Clone, Debug, Default)]
pub struct Names {
    senders: Vec<(i32, String)>,
    types: Vec<(i32, String)>,
}

impl Names {
    /// Takes a description message; true if it was one.
    pub fn learn(&mut self, h: &Header, payload: &[u8]) -> bool {
        let table = match h.kind {
            SENDER_DESCRIPTION => &mut self.senders,
            TYPE_DESCRIPTION => &mut self.types,
            _ => return false,
        };
        if let Some(name) = description_name(payload) {
            table.retain(|(id, _)| *id != h.sender);
            table.push((h.sender, name.to_string()));
        }
        true
    }

    pub fn sender(&self, id: i32) -> Option<&str> {
        self.senders
            .iter()
            .find(|(i, _)| *i == id)
            .map(|(_, n)| n.as_str())
    }

    pub fn kind(&self, id: i32) -> Option<&str> {
        self.types
            .iter()
            .find(|(i, _)| *i == id)
            .map(|(_, n)| n.as_str())
    }

    pub fn senders(&self) -> impl Iterator<Item = &str> {
        self.senders.iter().map(|(_, n)| n.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cookies_are_checked_by_major_version() {
        assert_eq!(check_cookie(COOKIE), Ok(()));
        assert_eq!(check_cookie(b"vrpn: ver. 07.35  0\0\0\0\0\0"), Ok(()));
        assert!(matches!(
            check_cookie(b"vrpn: ver. 06.00  0\0\0\0\0\0"),
            Err(VrpnError::Version(_))
        ));
        assert_eq!(
            check_cookie(b"HTTP/1.1 400 Bad Request"),
            Err(VrpnError::NotVrpn)
        );
    }

    #[test]
    fn messages_round_trip_padded_to_eight() {
        let mut wire = Vec::new();
        encode_description(SENDER_DESCRIPTION, 0, "Tracker0", 1, 2, &mut wire);
        // 4 + 9 = 13 bytes of payload, padded to 16; length field 24 + 13.
        assert_eq!(wire.len(), 24 + 16);
        assert_eq!(i32::from_be_bytes(wire[0..4].try_into().unwrap()), 37);
        let r = PosQuat {
            sensor: 0,
            pos: [1.0, -2.0, 0.5],
            quat: [0.0, 0.0, 0.5f64.sqrt(), 0.5f64.sqrt()],
        };
        encode_message(
            Header {
                sec: 10,
                usec: 500_000,
                sender: 0,
                kind: 3,
            },
            7,
            &encode_pos_quat(&r),
            &mut wire,
        );
        let (h, p, n) = split_message(&wire).unwrap().unwrap();
        assert_eq!((h.kind, h.sender, n), (SENDER_DESCRIPTION, 0, 40));
        let mut names = Names::default();
        assert!(names.learn(&h, p));
        assert_eq!(names.sender(0), Some("Tracker0"));
        let (h, p, n) = split_message(&wire[40..]).unwrap().unwrap();
        assert_eq!((h.kind, h.time_s(), n), (3, 10.5, 24 + 64));
        assert_eq!(decode_pos_quat(p).unwrap(), r);
        assert_eq!(split_message(&wire[40..60]), Ok(None));
    }

    #[test]
    fn bad_lengths_are_errors() {
        let mut b = vec![0u8; 24];
        b[0..4].copy_from_slice(&3i32.to_be_bytes());
        assert!(split_message(&b).is_err());
        b[0..4].copy_from_slice(&(-5i32).to_be_bytes());
        assert!(split_message(&b).is_err());
        assert!(decode_pos_quat(&[0; 10]).is_err());
    }
}
