//! OptiTrack NatNet: a **pure** decoder (and the encoder the mock rig uses), following the layout
//! of the NatNet SDK's C++ PacketClient (PROTOCOLS.md A). Little-endian throughout.
//!
//! Supported bitstreams: 3.0, 3.1, 4.0 and 4.1 (and later 4.x/5.x, which keep 4.1's layout: every
//! frame section's count is followed by its byte size, which is used to skip what is not needed).
//! NatNet 2.x is rejected with [`DecodeError::UnsupportedVersion`]: its rigid-body records carry
//! marker lists that 3.0 moved to MODELDEF, and no lab we target streams it any more.
//!
//! Every read is bounds-checked: a truncated, oversized or random datagram yields a
//! [`DecodeError`], never a panic, and decoding a frame into a reused [`Frame`] allocates nothing
//! once its body vector has grown to the frame's size.

use std::fmt;

/// Message ids (the `u16` at the start of every packet).
pub mod msg {
    pub const CONNECT: u16 = 0;
    pub const SERVERINFO: u16 = 1;
    pub const REQUEST: u16 = 2;
    pub const RESPONSE: u16 = 3;
    pub const REQUEST_MODELDEF: u16 = 4;
    pub const MODELDEF: u16 = 5;
    pub const REQUEST_FRAMEOFDATA: u16 = 6;
    pub const FRAMEOFDATA: u16 = 7;
    pub const MESSAGESTRING: u16 = 8;
    pub const DISCONNECT: u16 = 9;
    pub const KEEPALIVE: u16 = 10;
    pub const UNRECOGNIZED_REQUEST: u16 = 100;
}

/// Frame parameter bits (suffix `i16 params`).
pub mod params {
    pub const RECORDING: i16 = 0x01;
    pub const MODELS_CHANGED: i16 = 0x02;
    pub const BITSTREAM_CHANGED: i16 = 0x04;
}

/// Rigid-body `params` bit: the body is tracked this frame.
pub const RB_TRACKING_VALID: i16 = 0x01;

/// A NatNet bitstream version.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Version {
    pub major: u8,
    pub minor: u8,
}

impl Version {
    pub const V3_0: Version = Version { major: 3, minor: 0 };
    pub const V3_1: Version = Version { major: 3, minor: 1 };
    pub const V4_0: Version = Version { major: 4, minor: 0 };
    pub const V4_1: Version = Version { major: 4, minor: 1 };

    pub const fn new(major: u8, minor: u8) -> Version {
        Version { major, minor }
    }

    /// 4.1 and later prefix every frame section (and MODELDEF description) with its byte size.
    pub fn has_sizes(self) -> bool {
        (self.major == 4 && self.minor >= 1) || self.major > 4
    }

    pub fn is_supported(self) -> bool {
        self.major >= 3
    }
}

impl fmt::Display for Version {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}.{}", self.major, self.minor)
    }
}

impl std::str::FromStr for Version {
    type Err = String;
    fn from_str(s: &str) -> Result<Version, String> {
        let (a, b) = s.split_once('.').unwrap_or((s, "0"));
        let major = a
            .trim()
            .parse()
            .map_err(|_| format!("bad NatNet version {s:?}"))?;
        let minor = b
            .trim()
            .parse()
            .map_err(|_| format!("bad NatNet version {s:?}"))?;
        let v = Version { major, minor };
        if v.is_supported() {
            Ok(v)
        } else {
            Err(format!("NatNet {v} is not supported (3.0 or later)"))
        }
    }
}

/// Why a datagram could not be decoded.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("truncated: {what} needs {need} bytes at offset {at}, {len} in the packet")]
    Truncated {
        what: &'static str,
        at: usize,
        need: usize,
        len: usize,
    },
    #[error("header declares {declared} payload bytes but the datagram has {actual}")]
    BadLength { declared: usize, actual: usize },
    #[error("NatNet {0} is not supported (3.0 or later)")]
    UnsupportedVersion(Version),
    #[error("implausible {what}: {value}")]
    Implausible { what: &'static str, value: i64 },
    #[error("message {got} where {expected} was expected")]
    WrongMessage { expected: u16, got: u16 },
}

/// Counts above this are treated as corruption, not data.
const MAX_COUNT: i32 = 100_000;

/// A bounds-checked little-endian cursor.
struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn new(buf: &'a [u8]) -> Self {
        Reader { buf, pos: 0 }
    }

    fn take(&mut self, n: usize, what: &'static str) -> Result<&'a [u8], DecodeError> {
        let end = self.pos.checked_add(n).filter(|e| *e <= self.buf.len());
        match end {
            Some(end) => {
                let s = &self.buf[self.pos..end];
                self.pos = end;
                Ok(s)
            }
            None => Err(DecodeError::Truncated {
                what,
                at: self.pos,
                need: n,
                len: self.buf.len(),
            }),
        }
    }

    fn array<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], DecodeError> {
        let s = self.take(N, what)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    fn i16(&mut self, what: &'static str) -> Result<i16, DecodeError> {
        Ok(i16::from_le_bytes(self.array(what)?))
    }
    fn u16(&mut self, what: &'static str) -> Result<u16, DecodeError> {
        Ok(u16::from_le_bytes(self.array(what)?))
    }
    fn i32(&mut self, what: &'static str) -> Result<i32, DecodeError> {
        Ok(i32::from_le_bytes(self.array(what)?))
    }
    fn u32(&mut self, what: &'static str) -> Result<u32, DecodeError> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }
    fn u64(&mut self, what: &'static str) -> Result<u64, DecodeError> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }
    fn f32(&mut self, what: &'static str) -> Result<f32, DecodeError> {
        Ok(f32::from_le_bytes(self.array(what)?))
    }
    fn f64(&mut self, what: &'static str) -> Result<f64, DecodeError> {
        Ok(f64::from_le_bytes(self.array(what)?))
    }

    fn count(&mut self, what: &'static str) -> Result<usize, DecodeError> {
        let n = self.i32(what)?;
        if !(0..=MAX_COUNT).contains(&n) {
            return Err(DecodeError::Implausible {
                what,
                value: n.into(),
            });
        }
        Ok(n as usize)
    }

    /// Skips `n` items of `size` bytes.
    fn skip(&mut self, n: usize, size: usize, what: &'static str) -> Result<(), DecodeError> {
        let total = n.checked_mul(size).ok_or(DecodeError::Implausible {
            what,
            value: n as i64,
        })?;
        self.take(total, what).map(|_| ())
    }

    /// A NUL-terminated string (the NUL is consumed).
    fn cstr(&mut self, what: &'static str) -> Result<&'a str, DecodeError> {
        let rest = &self.buf[self.pos.min(self.buf.len())..];
        let Some(n) = rest.iter().position(|b| *b == 0) else {
            return Err(DecodeError::Truncated {
                what,
                at: self.pos,
                need: rest.len() + 1,
                len: self.buf.len(),
            });
        };
        let s = std::str::from_utf8(&rest[..n]).unwrap_or("");
        self.pos += n + 1;
        Ok(s)
    }

    /// A fixed-size, NUL-padded string field.
    fn fixed_str(&mut self, n: usize, what: &'static str) -> Result<String, DecodeError> {
        let s = self.take(n, what)?;
        let end = s.iter().position(|b| *b == 0).unwrap_or(s.len());
        Ok(String::from_utf8_lossy(&s[..end]).into_owned())
    }

    /// With 4.1 sizes: reads the section size and skips the section.
    fn skip_sized(&mut self, what: &'static str) -> Result<(), DecodeError> {
        let size = self.count(what)?;
        self.take(size, what).map(|_| ())
    }
}

/// Splits a datagram into message id and payload, checking the declared length.
pub fn split_header(datagram: &[u8]) -> Result<(u16, &[u8]), DecodeError> {
    let mut r = Reader::new(datagram);
    let id = r.u16("message id")?;
    let n = r.u16("payload length")? as usize;
    let actual = datagram.len() - 4;
    if n > actual {
        return Err(DecodeError::BadLength {
            declared: n,
            actual,
        });
    }
    Ok((id, &datagram[4..4 + n]))
}

/// One rigid body of a frame, in the mocap's own axes (metres; quaternion x, y, z, w).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RigidBody {
    /// Streaming id.
    pub id: i32,
    pub pos: [f32; 3],
    pub quat: [f32; 4],
    /// Mean marker error, m.
    pub error: f32,
    pub tracked: bool,
}

/// The parts of a frame of data fieldpilot uses.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Frame {
    pub frame_number: i32,
    pub bodies: Vec<RigidBody>,
    pub timecode: u32,
    pub timecode_sub: u32,
    /// Software timestamp, s since Motive started.
    pub timestamp_s: f64,
    /// Camera mid-exposure, data received and transmit times, in ticks of the server's
    /// high-resolution clock (SERVERINFO's clock frequency).
    pub mid_exposure_ticks: u64,
    pub data_received_ticks: u64,
    pub transmit_ticks: u64,
    /// PTP time (4.1+; 0 when absent).
    pub precision_s: u32,
    pub precision_frac: u32,
    pub params: i16,
}

impl Frame {
    /// Seconds from camera mid-exposure to transmit, given the server's clock frequency.
    pub fn latency_s(&self, clock_hz: u64) -> Option<f64> {
        (clock_hz > 0
            && self.transmit_ticks >= self.mid_exposure_ticks
            && self.mid_exposure_ticks > 0)
            .then(|| (self.transmit_ticks - self.mid_exposure_ticks) as f64 / clock_hz as f64)
    }

    /// The transmit time on the server's clock, s, given its clock frequency.
    pub fn sent_s(&self, clock_hz: u64) -> Option<f64> {
        (clock_hz > 0 && self.transmit_ticks > 0)
            .then(|| self.transmit_ticks as f64 / clock_hz as f64)
    }
}

fn read_rigid_body(r: &mut Reader<'_>) -> Result<RigidBody, DecodeError> {
    let id = r.i32("rigid body id")?;
    let pos = [r.f32("rb x")?, r.f32("rb y")?, r.f32("rb z")?];
    let quat = [
        r.f32("rb qx")?,
        r.f32("rb qy")?,
        r.f32("rb qz")?,
        r.f32("rb qw")?,
    ];
    let error = r.f32("rb error")?;
    let params = r.i16("rb params")?;
    Ok(RigidBody {
        id,
        pos,
        quat,
        error,
        tracked: params & RB_TRACKING_VALID != 0,
    })
}

/// Size of a NatNet ≥ 3.0 rigid-body record.
pub const RB_RECORD: usize = 38;
/// Size of a NatNet ≥ 3.0 labeled-marker record.
const LABELED_MARKER_RECORD: usize = 26;

/// Decodes a FRAMEOFDATA payload into `out` (its body vector is reused).
pub fn decode_frame(payload: &[u8], v: Version, out: &mut Frame) -> Result<(), DecodeError> {
    if !v.is_supported() {
        return Err(DecodeError::UnsupportedVersion(v));
    }
    let sized = v.has_sizes();
    let mut r = Reader::new(payload);
    out.bodies.clear();
    out.frame_number = r.i32("frame number")?;
    // Marker sets.
    let n = r.count("marker set count")?;
    if sized {
        r.skip_sized("marker sets")?;
    } else {
        for _ in 0..n {
            r.cstr("marker set name")?;
            let m = r.count("marker count")?;
            r.skip(m, 12, "markers")?;
        }
    }
    // Legacy unlabeled markers.
    let n = r.count("other marker count")?;
    if sized {
        r.skip_sized("other markers")?;
    } else {
        r.skip(n, 12, "other markers")?;
    }
    // Rigid bodies.
    let n = r.count("rigid body count")?;
    if sized {
        let size = r.count("rigid body section size")?;
        if size != n * RB_RECORD {
            return Err(DecodeError::Implausible {
                what: "rigid body section size",
                value: size as i64,
            });
        }
    }
    out.bodies.reserve(n);
    for _ in 0..n {
        out.bodies.push(read_rigid_body(&mut r)?);
    }
    // Skeletons.
    let n = r.count("skeleton count")?;
    if sized {
        r.skip_sized("skeletons")?;
    } else {
        for _ in 0..n {
            r.i32("skeleton id")?;
            let m = r.count("skeleton bone count")?;
            r.skip(m, RB_RECORD, "skeleton bones")?;
        }
    }
    // Assets (4.1+ only, always sized).
    if sized {
        r.count("asset count")?;
        r.skip_sized("assets")?;
    }
    // Labeled markers.
    let n = r.count("labeled marker count")?;
    if sized {
        r.skip_sized("labeled markers")?;
    } else {
        r.skip(n, LABELED_MARKER_RECORD, "labeled markers")?;
    }
    // Force plates, then devices: the same layout.
    for what in ["force plates", "devices"] {
        let n = r.count(what)?;
        if sized {
            r.skip_sized(what)?;
        } else {
            for _ in 0..n {
                r.i32("device id")?;
                let channels = r.count("channel count")?;
                for _ in 0..channels {
                    let frames = r.count("channel frame count")?;
                    r.skip(frames, 4, "channel data")?;
                }
            }
        }
    }
    // Suffix.
    out.timecode = r.u32("timecode")?;
    out.timecode_sub = r.u32("timecode sub-frame")?;
    out.timestamp_s = r.f64("timestamp")?;
    out.mid_exposure_ticks = r.u64("mid-exposure timestamp")?;
    out.data_received_ticks = r.u64("data-received timestamp")?;
    out.transmit_ticks = r.u64("transmit timestamp")?;
    if sized {
        out.precision_s = r.u32("precision timestamp")?;
        out.precision_frac = r.u32("precision fraction")?;
    } else {
        out.precision_s = 0;
        out.precision_frac = 0;
    }
    out.params = r.i16("frame params")?;
    r.i32("end of data")?;
    Ok(())
}

/// SERVERINFO.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ServerInfo {
    pub app_name: String,
    pub app_version: [u8; 4],
    pub natnet_version: [u8; 4],
    /// High-resolution clock ticks per second (NatNet ≥ 3).
    pub clock_hz: u64,
    pub data_port: u16,
    pub multicast: bool,
    pub multicast_group: [u8; 4],
}

impl ServerInfo {
    pub fn version(&self) -> Version {
        Version::new(self.natnet_version[0], self.natnet_version[1])
    }
}

pub fn decode_server_info(payload: &[u8]) -> Result<ServerInfo, DecodeError> {
    let mut r = Reader::new(payload);
    let app_name = r.fixed_str(256, "app name")?;
    let app_version = r.array::<4>("app version")?;
    let natnet_version = r.array::<4>("natnet version")?;
    let mut info = ServerInfo {
        app_name,
        app_version,
        natnet_version,
        clock_hz: 0,
        data_port: 0,
        multicast: false,
        multicast_group: [0; 4],
    };
    if natnet_version[0] >= 3 && r.pos + 15 <= payload.len() {
        info.clock_hz = r.u64("clock frequency")?;
        info.data_port = r.u16("data port")?;
        info.multicast = r.array::<1>("multicast flag")?[0] != 0;
        info.multicast_group = r.array::<4>("multicast group")?;
    }
    Ok(info)
}

/// A rigid body's name and streaming id, from MODELDEF.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ModelName {
    pub id: i32,
    pub name: String,
}

/// The rigid-body names of a MODELDEF payload. Other descriptions are skipped (with 4.1 sizes)
/// or parsed past; a description type this decoder cannot walk without sizes ends the list
/// early (the names found so far are returned with `complete = false`).
pub fn decode_modeldef(payload: &[u8], v: Version) -> Result<(Vec<ModelName>, bool), DecodeError> {
    if !v.is_supported() {
        return Err(DecodeError::UnsupportedVersion(v));
    }
    let sized = v.has_sizes();
    let mut r = Reader::new(payload);
    let n = r.count("dataset count")?;
    let mut out = Vec::new();
    for _ in 0..n {
        let kind = r.i32("dataset type")?;
        let end = if sized {
            let size = r.count("dataset size")?;
            Some(r.pos + size)
        } else {
            None
        };
        match kind {
            1 => {
                let name = r.cstr("rigid body name")?.to_string();
                let id = r.i32("rigid body id")?;
                if end.is_none() {
                    r.i32("parent id")?;
                    r.skip(3, 4, "offset")?;
                    let m = r.count("rigid body marker count")?;
                    r.skip(m, 16, "marker offsets and labels")?;
                    if v.major >= 4 {
                        for _ in 0..m {
                            r.cstr("marker name")?;
                        }
                    }
                }
                out.push(ModelName { id, name });
            }
            0 if end.is_none() => {
                r.cstr("marker set name")?;
                let m = r.count("marker name count")?;
                for _ in 0..m {
                    r.cstr("marker name")?;
                }
            }
            _ if end.is_some() => {}
            _ => return Ok((out, false)),
        }
        if let Some(end) = end {
            if end > payload.len() {
                return Err(DecodeError::Truncated {
                    what: "dataset",
                    at: r.pos,
                    need: end - r.pos,
                    len: payload.len(),
                });
            }
            r.pos = end;
        }
    }
    Ok((out, true))
}

// ---------------------------------------------------------------------------------------------
// Encoding: what the mock rig sends, and what the client sends to a server.

fn put_header(out: &mut Vec<u8>, id: u16) -> usize {
    out.extend_from_slice(&id.to_le_bytes());
    out.extend_from_slice(&[0, 0]);
    out.len()
}

fn finish_header(out: &mut [u8], start: usize) {
    let n = (out.len() - start).min(u16::MAX as usize) as u16;
    out[start - 2..start].copy_from_slice(&n.to_le_bytes());
}

/// A message with no payload (KEEPALIVE, REQUEST_MODELDEF, DISCONNECT).
pub fn encode_empty(id: u16) -> Vec<u8> {
    let mut out = Vec::with_capacity(4);
    let start = put_header(&mut out, id);
    finish_header(&mut out, start);
    out
}

/// NAT_CONNECT as the SDK 4.x client sends it: sender (name, app and NatNet version), then
/// `subscribedDataOnly` and the requested bitstream version (zeros = the server's newest).
pub fn encode_connect(app: &str, request: Option<Version>) -> Vec<u8> {
    let mut out = Vec::with_capacity(4 + 273);
    let start = put_header(&mut out, msg::CONNECT);
    let mut name = [0u8; 256];
    let b = app.as_bytes();
    let n = b.len().min(255);
    name[..n].copy_from_slice(&b[..n]);
    out.extend_from_slice(&name);
    out.extend_from_slice(&[0, 1, 0, 0]); // our app version
    out.extend_from_slice(&[4, 1, 0, 0]); // NatNet version we speak
    out.push(0); // subscribedDataOnly
    let v = request.map_or([0; 4], |v| [v.major, v.minor, 0, 0]);
    out.extend_from_slice(&v);
    out.extend_from_slice(&[0; 4]);
    finish_header(&mut out, start);
    out
}

/// The bitstream version a NAT_CONNECT payload asks for, if any.
pub fn connect_requested_version(payload: &[u8]) -> Option<Version> {
    let v = payload.get(265..267)?;
    (v[0] != 0).then(|| Version::new(v[0], v[1]))
}

pub fn encode_server_info(info: &ServerInfo) -> Vec<u8> {
    let mut out = Vec::with_capacity(4 + 279);
    let start = put_header(&mut out, msg::SERVERINFO);
    let mut name = [0u8; 256];
    let b = info.app_name.as_bytes();
    let n = b.len().min(255);
    name[..n].copy_from_slice(&b[..n]);
    out.extend_from_slice(&name);
    out.extend_from_slice(&info.app_version);
    out.extend_from_slice(&info.natnet_version);
    out.extend_from_slice(&info.clock_hz.to_le_bytes());
    out.extend_from_slice(&info.data_port.to_le_bytes());
    out.push(u8::from(info.multicast));
    out.extend_from_slice(&info.multicast_group);
    finish_header(&mut out, start);
    out
}

/// MODELDEF with one rigid-body description per entry (no markers).
pub fn encode_modeldef(models: &[ModelName], v: Version) -> Vec<u8> {
    let mut out = Vec::new();
    let start = put_header(&mut out, msg::MODELDEF);
    out.extend_from_slice(&(models.len() as i32).to_le_bytes());
    for m in models {
        out.extend_from_slice(&1i32.to_le_bytes());
        let size_at = out.len();
        if v.has_sizes() {
            out.extend_from_slice(&0i32.to_le_bytes());
        }
        let body_start = out.len();
        out.extend_from_slice(m.name.as_bytes());
        out.push(0);
        out.extend_from_slice(&m.id.to_le_bytes());
        out.extend_from_slice(&(-1i32).to_le_bytes()); // parent
        out.extend_from_slice(&[0u8; 12]); // offset
        out.extend_from_slice(&0i32.to_le_bytes()); // markers
        if v.has_sizes() {
            let size = (out.len() - body_start) as i32;
            out[size_at..size_at + 4].copy_from_slice(&size.to_le_bytes());
        }
    }
    finish_header(&mut out, start);
    out
}

/// FRAMEOFDATA with the frame's rigid bodies and every other section empty, into `out`
/// (cleared first; reuse it to avoid allocating per frame).
pub fn encode_frame(frame: &Frame, v: Version, out: &mut Vec<u8>) {
    out.clear();
    let start = put_header(out, msg::FRAMEOFDATA);
    let sized = v.has_sizes();
    let empty_section = |out: &mut Vec<u8>| {
        out.extend_from_slice(&0i32.to_le_bytes());
        if sized {
            out.extend_from_slice(&0i32.to_le_bytes());
        }
    };
    out.extend_from_slice(&frame.frame_number.to_le_bytes());
    empty_section(out); // marker sets
    empty_section(out); // other markers
    out.extend_from_slice(&(frame.bodies.len() as i32).to_le_bytes());
    if sized {
        out.extend_from_slice(&((frame.bodies.len() * RB_RECORD) as i32).to_le_bytes());
    }
    for b in &frame.bodies {
        out.extend_from_slice(&b.id.to_le_bytes());
        for c in b.pos.iter().chain(b.quat.iter()) {
            out.extend_from_slice(&c.to_le_bytes());
        }
        out.extend_from_slice(&b.error.to_le_bytes());
        let p: i16 = if b.tracked { RB_TRACKING_VALID } else { 0 };
        out.extend_from_slice(&p.to_le_bytes());
    }
    empty_section(out); // skeletons
    if sized {
        empty_section(out); // assets
    }
    empty_section(out); // labeled markers
    empty_section(out); // force plates
    empty_section(out); // devices
    out.extend_from_slice(&frame.timecode.to_le_bytes());
    out.extend_from_slice(&frame.timecode_sub.to_le_bytes());
    out.extend_from_slice(&frame.timestamp_s.to_le_bytes());
    out.extend_from_slice(&frame.mid_exposure_ticks.to_le_bytes());
    out.extend_from_slice(&frame.data_received_ticks.to_le_bytes());
    out.extend_from_slice(&frame.transmit_ticks.to_le_bytes());
    if sized {
        out.extend_from_slice(&frame.precision_s.to_le_bytes());
        out.extend_from_slice(&frame.precision_frac.to_le_bytes());
    }
    out.extend_from_slice(&frame.params.to_le_bytes());
    out.extend_from_slice(&0i32.to_le_bytes()); // end of data
    finish_header(out, start);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Byte-by-byte builder for fixtures, written from PROTOCOLS.md A3/A4 independently of the
    /// encoder above.
    #[derive(Default)]
    struct B(Vec<u8>);
    impl B {
        fn i32(mut self, v: i32) -> Self {
            self.0.extend_from_slice(&v.to_le_bytes());
            self
        }
        fn i16(mut self, v: i16) -> Self {
            self.0.extend_from_slice(&v.to_le_bytes());
            self
        }
        fn u32(mut self, v: u32) -> Self {
            self.0.extend_from_slice(&v.to_le_bytes());
            self
        }
        fn u64(mut self, v: u64) -> Self {
            self.0.extend_from_slice(&v.to_le_bytes());
            self
        }
        fn f32(mut self, v: f32) -> Self {
            self.0.extend_from_slice(&v.to_le_bytes());
            self
        }
        fn f64(mut self, v: f64) -> Self {
            self.0.extend_from_slice(&v.to_le_bytes());
            self
        }
        fn s(mut self, v: &str) -> Self {
            self.0.extend_from_slice(v.as_bytes());
            self.0.push(0);
            self
        }
        fn rb(self, id: i32, p: [f32; 3], q: [f32; 4], params: i16) -> Self {
            self.i32(id)
                .f32(p[0])
                .f32(p[1])
                .f32(p[2])
                .f32(q[0])
                .f32(q[1])
                .f32(q[2])
                .f32(q[3])
                .f32(0.0005)
                .i16(params)
        }
    }

    /// A frame with one marker set (2 markers), one unlabeled marker, two rigid bodies (the second
    /// untracked), one skeleton with one bone, one labeled marker, one force plate with one
    /// channel of two samples, no devices — so every section is walked.
    fn fixture(v: Version) -> Vec<u8> {
        let sized = v.has_sizes();
        let mut b = B::default().i32(4711);
        // Marker sets: 1 set "ms" with 2 markers = name 3 + 4 + 24 = 31 bytes.
        b = b.i32(1);
        if sized {
            b = b.i32(31);
        }
        b = b
            .s("ms")
            .i32(2)
            .f32(1.0)
            .f32(2.0)
            .f32(3.0)
            .f32(4.0)
            .f32(5.0)
            .f32(6.0);
        // One unlabeled marker.
        b = b.i32(1);
        if sized {
            b = b.i32(12);
        }
        b = b.f32(9.0).f32(9.0).f32(9.0);
        // Two rigid bodies.
        b = b.i32(2);
        if sized {
            b = b.i32(76);
        }
        b = b.rb(7, [0.5, 1.25, -2.0], [0.0, 0.0, 0.0, 1.0], 1).rb(
            9,
            [1.0, 2.0, 3.0],
            [0.0, 0.70710677, 0.0, 0.70710677],
            0,
        );
        // One skeleton, id 3, one bone = 4 + 4 + 38 = 46 bytes.
        b = b.i32(1);
        if sized {
            b = b.i32(46);
        }
        b = b
            .i32(3)
            .i32(1)
            .rb(0x0003_0001, [0.0; 3], [0.0, 0.0, 0.0, 1.0], 1);
        if sized {
            // Assets: none.
            b = b.i32(0).i32(0);
        }
        // One labeled marker: id, pos, size, params, residual = 26 bytes.
        b = b.i32(1);
        if sized {
            b = b.i32(26);
        }
        b = b
            .i32(0x0001_0002)
            .f32(0.1)
            .f32(0.2)
            .f32(0.3)
            .f32(0.01)
            .i16(0)
            .f32(0.0001);
        // One force plate, one channel, two frames = 4 + 4 + 4 + 8 = 20 bytes.
        b = b.i32(1);
        if sized {
            b = b.i32(20);
        }
        b = b.i32(1).i32(1).i32(2).f32(10.0).f32(11.0);
        // No devices.
        b = b.i32(0);
        if sized {
            b = b.i32(0);
        }
        // Suffix.
        b = b
            .u32(0x1234)
            .u32(5)
            .f64(12.5)
            .u64(1_000_000)
            .u64(1_002_000)
            .u64(1_004_000);
        if sized {
            b = b.u32(1_700_000_000).u32(42);
        }
        b = b.i16(params::MODELS_CHANGED).i32(0);
        let payload = b.0;
        let mut d = (msg::FRAMEOFDATA).to_le_bytes().to_vec();
        d.extend_from_slice(&(payload.len() as u16).to_le_bytes());
        d.extend_from_slice(&payload);
        d
    }

    #[test]
    fn fixtures_of_every_supported_version_decode() {
        for v in [
            Version::V3_0,
            Version::V3_1,
            Version::V4_0,
            Version::V4_1,
            Version::new(4, 2),
        ] {
            let d = fixture(v);
            let (id, payload) = split_header(&d).unwrap();
            assert_eq!(id, msg::FRAMEOFDATA);
            let mut f = Frame::default();
            decode_frame(payload, v, &mut f).unwrap_or_else(|e| panic!("{v}: {e}"));
            assert_eq!(f.frame_number, 4711);
            assert_eq!(f.bodies.len(), 2, "skeleton bones are not rigid bodies");
            assert_eq!(f.bodies[0].id, 7);
            assert_eq!(f.bodies[0].pos, [0.5, 1.25, -2.0]);
            assert!(f.bodies[0].tracked && !f.bodies[1].tracked);
            assert_eq!(f.bodies[1].quat[1], 0.70710677);
            assert_eq!(f.timestamp_s, 12.5);
            assert_eq!(f.timecode, 0x1234);
            assert_eq!(f.params, params::MODELS_CHANGED);
            assert_eq!(f.latency_s(1_000_000), Some(0.004));
            assert_eq!(f.precision_s, if v.has_sizes() { 1_700_000_000 } else { 0 });
        }
    }

    #[test]
    fn a_frame_read_with_the_wrong_version_fails_cleanly() {
        let d = fixture(Version::V4_1);
        let (_, payload) = split_header(&d).unwrap();
        let mut f = Frame::default();
        assert!(decode_frame(payload, Version::V3_0, &mut f).is_err());
        assert_eq!(
            decode_frame(payload, Version::new(2, 10), &mut f),
            Err(DecodeError::UnsupportedVersion(Version::new(2, 10)))
        );
    }

    #[test]
    fn truncation_anywhere_is_an_error() {
        for v in [Version::V3_0, Version::V4_1] {
            let d = fixture(v);
            let (_, payload) = split_header(&d).unwrap();
            let mut f = Frame::default();
            for cut in 0..payload.len() {
                assert!(
                    decode_frame(&payload[..cut], v, &mut f).is_err(),
                    "{v} cut {cut}"
                );
            }
        }
        // A header that claims more than the datagram holds.
        assert!(matches!(
            split_header(&[7, 0, 100, 0, 1, 2]),
            Err(DecodeError::BadLength {
                declared: 100,
                actual: 2
            })
        ));
        assert!(split_header(&[7]).is_err());
    }

    #[test]
    fn encoder_round_trips_for_every_version() {
        let frame = Frame {
            frame_number: 99,
            bodies: vec![
                RigidBody {
                    id: 1,
                    pos: [1.0, 2.0, 3.0],
                    quat: [0.0, 0.0, 0.38268343, 0.9238795],
                    error: 0.001,
                    tracked: true,
                },
                RigidBody {
                    id: 2,
                    tracked: false,
                    ..RigidBody::default()
                },
            ],
            timestamp_s: 3.25,
            mid_exposure_ticks: 10,
            data_received_ticks: 20,
            transmit_ticks: 30,
            params: 0,
            ..Frame::default()
        };
        let mut buf = Vec::new();
        for v in [Version::V3_0, Version::V3_1, Version::V4_0, Version::V4_1] {
            encode_frame(&frame, v, &mut buf);
            let (id, payload) = split_header(&buf).unwrap();
            assert_eq!(id, msg::FRAMEOFDATA);
            let mut back = Frame::default();
            decode_frame(payload, v, &mut back).unwrap();
            assert_eq!(back, frame, "{v}");
        }
    }

    #[test]
    fn server_info_and_modeldef() {
        let info = ServerInfo {
            app_name: "Motive".into(),
            app_version: [3, 1, 0, 0],
            natnet_version: [4, 1, 0, 0],
            clock_hz: 10_000_000,
            data_port: 1511,
            multicast: false,
            multicast_group: [239, 255, 42, 99],
        };
        let d = encode_server_info(&info);
        let (id, payload) = split_header(&d).unwrap();
        assert_eq!(id, msg::SERVERINFO);
        assert_eq!(payload.len(), 279);
        assert_eq!(decode_server_info(payload).unwrap(), info);
        // An old server's 264-byte SERVERINFO still decodes.
        let old = decode_server_info(&payload[..264]).unwrap();
        assert_eq!(old.app_name, "Motive");
        assert_eq!(old.clock_hz, 0);

        let models = vec![
            ModelName {
                id: 1,
                name: "drone1".into(),
            },
            ModelName {
                id: 5,
                name: "wand".into(),
            },
        ];
        for v in [Version::V3_0, Version::V4_0, Version::V4_1] {
            let d = encode_modeldef(&models, v);
            let (_, payload) = split_header(&d).unwrap();
            assert_eq!(
                decode_modeldef(payload, v).unwrap(),
                (models.clone(), true),
                "{v}"
            );
        }
        // A 4.1 MODELDEF with an unknown description type: skipped by its size.
        let b = B::default()
            .i32(2)
            .i32(5)
            .i32(4)
            .i32(0) // camera-ish, 4 bytes
            .i32(1)
            .i32(26)
            .s("cf")
            .i32(3)
            .i32(-1)
            .f32(0.0)
            .f32(0.0)
            .f32(0.0)
            .i32(0);
        let (names, complete) = decode_modeldef(&b.0, Version::V4_1).unwrap();
        assert!(complete);
        assert_eq!(
            names,
            vec![ModelName {
                id: 3,
                name: "cf".into()
            }]
        );
    }

    #[test]
    fn connect_carries_the_requested_version() {
        let d = encode_connect("fieldpilot", Some(Version::V3_1));
        let (id, payload) = split_header(&d).unwrap();
        assert_eq!(id, msg::CONNECT);
        assert_eq!(connect_requested_version(payload), Some(Version::V3_1));
        let d = encode_connect("fieldpilot", None);
        let (_, payload) = split_header(&d).unwrap();
        assert_eq!(connect_requested_version(payload), None);
        assert_eq!(connect_requested_version(&[]), None);
        assert_eq!("4.1".parse::<Version>(), Ok(Version::V4_1));
        assert!("2.9".parse::<Version>().is_err());
    }
}
