//! **Pure** Qualisys QTM real-time protocol (RT 1.8 and later, little-endian port 22223):
//! packet framing, the 6DOF data components, the 6D parameters' body names, and the encoders the
//! mock server uses (PROTOCOLS.md B).
//!
//! Every packet is `u32 size` (the whole packet, header included) + `u32 type` + payload, little
//! endian. Commands, their answers and errors are NUL-terminated ASCII; parameters are XML; a data
//! packet is `i64 timestamp (µs) · u32 frame · u32 component count` and components of
//! `u32 size · u32 type · body`. A 6D component (type 5; 6D Res 11 adds an f32 residual) holds
//! `u32 body count · u16 2D drop rate · u16 out-of-sync rate` and per body 3 × f32 position (mm)
//! and a 3 × 3 rotation matrix (9 × f32) **stored column by column** (the body's x axis in the
//! QTM frame first: Qualisys' LiveLink plugin builds the rotation from R[0..3] and R[3..6] as
//! the x and y axes, and mocap4r2's qualisys_driver reads `R[5] − R[7]` as 2·w·x). An untracked
//! body has NaN position and matrix.

/// Packet types.
pub mod packet {
    pub const ERROR: u32 = 0;
    pub const COMMAND: u32 = 1;
    pub const XML: u32 = 2;
    pub const DATA: u32 = 3;
    pub const NO_MORE_DATA: u32 = 4;
    pub const EVENT: u32 = 6;
}

/// Component types used here.
pub mod component {
    pub const SIX_D: u32 = 5;
    pub const SIX_D_RES: u32 = 11;
}

/// Events (type-6 packets, one byte) after which the 6D parameters may have changed.
pub mod event {
    pub const CONNECTED: u8 = 1;
    pub const CAPTURE_STARTED: u8 = 3;
    pub const CALIBRATION_STOPPED: u8 = 7;
    pub const RT_FROM_FILE_STARTED: u8 = 8;
    pub const CAMERA_SETTINGS_CHANGED: u8 = 11;
    pub const QTM_SHUTTING_DOWN: u8 = 12;

    /// Whether the measurement (and so, possibly, its bodies) restarted.
    pub fn restarts_measurement(e: u8) -> bool {
        matches!(
            e,
            CONNECTED
                | CAPTURE_STARTED
                | CALIBRATION_STOPPED
                | RT_FROM_FILE_STARTED
                | CAMERA_SETTINGS_CHANGED
        )
    }
}

/// The protocol version asked for (QTM answers "Version set to 1.25").
pub const VERSION: &str = "1.25";
/// The header: size + type.
pub const HEADER: usize = 8;
/// Largest packet taken (a 6D frame of 1000 bodies is ~52 kB).
pub const MAX_PACKET: usize = 1 << 20;

/// Why a packet was refused.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum QtmError {
    #[error("truncated packet: {0}")]
    Truncated(&'static str),
    #[error("packet size {0} out of range")]
    BadSize(usize),
    #[error("no 6D component in the data packet")]
    No6d,
    #[error("{0} bodies in a 6D component that holds {1} bytes")]
    BodyCount(u32, usize),
    #[error("the 6D parameters are not QTM XML: {0}")]
    BadXml(&'static str),
}

fn u32_at(b: &[u8], at: usize) -> Option<u32> {
    b.get(at..at + 4)
        .map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
}

fn f32_at(b: &[u8], at: usize) -> Option<f32> {
    u32_at(b, at).map(f32::from_bits)
}

/// A packet's type, its payload, and the bytes it took in the stream.
pub type Packet<'a> = (u32, &'a [u8], usize);

/// Where a `StreamFrames` command asks for UDP frames: an address (if given) and a port.
pub type UdpTarget = Option<(Option<String>, u16)>;

/// The first whole packet of a TCP byte stream: its type, payload and total length; `Ok(None)`
/// while more bytes are needed.
pub fn split_packet(buf: &[u8]) -> Result<Option<Packet<'_>>, QtmError> {
    let (Some(size), Some(kind)) = (u32_at(buf, 0), u32_at(buf, 4)) else {
        return Ok(None);
    };
    let size = size as usize;
    if !(HEADER..=MAX_PACKET).contains(&size) {
        return Err(QtmError::BadSize(size));
    }
    if buf.len() < size {
        return Ok(None);
    }
    Ok(Some((kind, &buf[HEADER..size], size)))
}

/// A command or answer text without its NUL terminator(s).
pub fn text(payload: &[u8]) -> &str {
    let end = payload
        .iter()
        .position(|&b| b == 0)
        .unwrap_or(payload.len());
    std::str::from_utf8(&payload[..end]).unwrap_or("(not text)")
}

/// Appends one packet of `kind` holding `payload`.
pub fn encode_packet(kind: u32, payload: &[u8], out: &mut Vec<u8>) {
    out.extend_from_slice(&((HEADER + payload.len()) as u32).to_le_bytes());
    out.extend_from_slice(&kind.to_le_bytes());
    out.extend_from_slice(payload);
}

/// Appends a NUL-terminated text packet (a command, an answer or an error).
pub fn encode_text(kind: u32, s: &str, out: &mut Vec<u8>) {
    out.extend_from_slice(&((HEADER + s.len() + 1) as u32).to_le_bytes());
    out.extend_from_slice(&kind.to_le_bytes());
    out.extend_from_slice(s.as_bytes());
    out.push(0);
}

/// One 6DOF body as QTM sends it: position in mm, rotation matrix column by column.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Body6d {
    pub pos_mm: [f32; 3],
    pub rot: [f32; 9],
    pub residual: Option<f32>,
}

impl Body6d {
    /// QTM marks an untracked body with NaN.
    pub fn tracked(&self) -> bool {
        self.pos_mm.iter().chain(&self.rot).all(|v| v.is_finite())
    }

    /// The rotation as a unit quaternion x, y, z, w (body → QTM frame).
    pub fn quat_xyzw(&self) -> [f64; 4] {
        // Column-major: r(row, col) = rot[3 * col + row].
        let r = |row: usize, col: usize| f64::from(self.rot[3 * col + row]);
        matrix_to_quat([
            [r(0, 0), r(0, 1), r(0, 2)],
            [r(1, 0), r(1, 1), r(1, 2)],
            [r(2, 0), r(2, 1), r(2, 2)],
        ])
    }
}

/// A rotation matrix (rows) → unit quaternion x, y, z, w (Shepperd's method: the largest of
/// the four candidates, so no division by a small number).
pub fn matrix_to_quat(m: [[f64; 3]; 3]) -> [f64; 4] {
    let t = m[0][0] + m[1][1] + m[2][2];
    let q = if t > 0.0 {
        let s = (t + 1.0).sqrt() * 2.0;
        [
            (m[2][1] - m[1][2]) / s,
            (m[0][2] - m[2][0]) / s,
            (m[1][0] - m[0][1]) / s,
            0.25 * s,
        ]
    } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
        let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
        [
            0.25 * s,
            (m[0][1] + m[1][0]) / s,
            (m[0][2] + m[2][0]) / s,
            (m[2][1] - m[1][2]) / s,
        ]
    } else if m[1][1] > m[2][2] {
        let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
        [
            (m[0][1] + m[1][0]) / s,
            0.25 * s,
            (m[1][2] + m[2][1]) / s,
            (m[0][2] - m[2][0]) / s,
        ]
    } else {
        let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
        [
            (m[0][2] + m[2][0]) / s,
            (m[1][2] + m[2][1]) / s,
            0.25 * s,
            (m[1][0] - m[0][1]) / s,
        ]
    };
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if n > 0.0 && n.is_finite() {
        q.map(|v| v / n)
    } else {
        [0.0, 0.0, 0.0, 1.0]
    }
}

/// A unit quaternion x, y, z, w → rotation matrix column by column (the mock's encoder).
pub fn quat_to_columns(q: [f64; 4]) -> [f32; 9] {
    let [x, y, z, w] = q;
    let m = [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ];
    let mut out = [0f32; 9];
    for col in 0..3 {
        for row in 0..3 {
            out[3 * col + row] = m[row][col] as f32;
        }
    }
    out
}

/// One decoded 6D data packet (reused from frame to frame: no allocation once its body vector
/// has grown to the rig's body count).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Frame6d {
    /// QTM's capture timestamp, µs.
    pub timestamp_us: i64,
    pub frame: u32,
    pub drop_rate: u16,
    pub out_of_sync_rate: u16,
    pub bodies: Vec<Body6d>,
}

/// Decodes the payload of a data packet (after the 8-byte header) into `out`; the first 6D or
/// 6D Res component is read, others are skipped.
pub fn decode_6d(payload: &[u8], out: &mut Frame6d) -> Result<(), QtmError> {
    if payload.len() < 16 {
        return Err(QtmError::Truncated("data header"));
    }
    out.timestamp_us = i64::from_le_bytes(payload[0..8].try_into().unwrap_or([0; 8]));
    out.frame = u32_at(payload, 8).unwrap_or(0);
    let count = u32_at(payload, 12).unwrap_or(0);
    let mut at = 16usize;
    for _ in 0..count.min(64) {
        let (Some(size), Some(kind)) = (u32_at(payload, at), u32_at(payload, at + 4)) else {
            return Err(QtmError::Truncated("component header"));
        };
        let size = size as usize;
        if size < 8 || at + size > payload.len() {
            return Err(QtmError::Truncated("component"));
        }
        if kind == component::SIX_D || kind == component::SIX_D_RES {
            return decode_bodies(
                &payload[at + 8..at + size],
                kind == component::SIX_D_RES,
                out,
            );
        }
        at += size;
    }
    Err(QtmError::No6d)
}

fn decode_bodies(c: &[u8], residual: bool, out: &mut Frame6d) -> Result<(), QtmError> {
    let Some(n) = u32_at(c, 0) else {
        return Err(QtmError::Truncated("6D header"));
    };
    out.drop_rate = c.get(4..6).map_or(0, |s| u16::from_le_bytes([s[0], s[1]]));
    out.out_of_sync_rate = c.get(6..8).map_or(0, |s| u16::from_le_bytes([s[0], s[1]]));
    let each = if residual { 52 } else { 48 };
    let need = (n as usize)
        .checked_mul(each)
        .and_then(|b| b.checked_add(8));
    if need.is_none_or(|need| need > c.len()) {
        return Err(QtmError::BodyCount(n, c.len()));
    }
    out.bodies.clear();
    for i in 0..n as usize {
        let at = 8 + i * each;
        let f = |k: usize| f32_at(c, at + 4 * k).unwrap_or(f32::NAN);
        out.bodies.push(Body6d {
            pos_mm: [f(0), f(1), f(2)],
            rot: [f(3), f(4), f(5), f(6), f(7), f(8), f(9), f(10), f(11)],
            residual: residual.then(|| f(12)),
        });
    }
    Ok(())
}

/// Appends a data packet with one 6D (or 6D Res) component.
pub fn encode_6d(frame: &Frame6d, residual: bool, out: &mut Vec<u8>) {
    let each = if residual { 52 } else { 48 };
    let comp = 8 + 8 + frame.bodies.len() * each;
    let total = HEADER + 16 + comp;
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&packet::DATA.to_le_bytes());
    out.extend_from_slice(&frame.timestamp_us.to_le_bytes());
    out.extend_from_slice(&frame.frame.to_le_bytes());
    out.extend_from_slice(&1u32.to_le_bytes());
    out.extend_from_slice(&(comp as u32).to_le_bytes());
    let kind = if residual {
        component::SIX_D_RES
    } else {
        component::SIX_D
    };
    out.extend_from_slice(&kind.to_le_bytes());
    out.extend_from_slice(&(frame.bodies.len() as u32).to_le_bytes());
    out.extend_from_slice(&frame.drop_rate.to_le_bytes());
    out.extend_from_slice(&frame.out_of_sync_rate.to_le_bytes());
    for b in &frame.bodies {
        for v in b.pos_mm.iter().chain(&b.rot) {
            out.extend_from_slice(&v.to_le_bytes());
        }
        if residual {
            out.extend_from_slice(&b.residual.unwrap_or(0.0).to_le_bytes());
        }
    }
}

/// The 6DOF body names of a `GetParameters 6D` answer, in index order (the order of the bodies
/// in every 6D component). Both layouts are read: `<The_6D><Body><Name>…` (RT ≥ 1.21) and the
/// older one with `<Bodies>N</Bodies>` before the bodies.
pub fn parse_6d_names(xml: &str) -> Result<Vec<String>, QtmError> {
    let Some(start) = xml.find("<The_6D>") else {
        return Err(QtmError::BadXml("no <The_6D> element"));
    };
    let end = xml[start..]
        .find("</The_6D>")
        .map_or(xml.len(), |e| start + e);
    let mut section = &xml[start..end];
    let mut names = Vec::new();
    while let Some(b) = section.find("<Body>") {
        let rest = &section[b + 6..];
        let body_end = rest.find("</Body>").unwrap_or(rest.len());
        let body = &rest[..body_end];
        let name = body
            .find("<Name>")
            .and_then(|s| {
                let v = &body[s + 6..];
                v.find("</Name>").map(|e| &v[..e])
            })
            .ok_or(QtmError::BadXml("a <Body> without a <Name>"))?;
        names.push(unescape(name.trim()));
        section = &rest[body_end..];
    }
    Ok(names)
}

fn unescape(s: &str) -> String {
    s.replace("&lt;", "<")
        .replace("&gt;", ">")
        .replace("&quot;", "\"")
        .replace("&apos;", "'")
        .replace("&amp;", "&")
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// The `GetParameters 6D` answer the mock server gives (the RT ≥ 1.21 layout).
pub fn encode_6d_parameters(names: &[String]) -> String {
    let mut xml = format!("<QTM_Parameters_Ver_{VERSION}>\n<The_6D>\n");
    for n in names {
        xml.push_str(&format!(
            "<Body>\n<Name>{}</Name>\n<Enabled>true</Enabled>\n<Color R=\"255\" G=\"0\" B=\"0\"/>\n<MaximumResidual>10</MaximumResidual>\n<MinimumMarkersInBody>3</MinimumMarkersInBody>\n<Points></Points>\n</Body>\n",
            escape(n)
        ));
    }
    xml.push_str(&format!("</The_6D>\n</QTM_Parameters_Ver_{VERSION}>\n"));
    xml
}

/// The UDP port a `StreamFrames … UDP[:ADDR]:PORT …` command asks for, if any; whether it asks
/// for 6D Res; whether it asks for 6D at all.
pub fn parse_stream_command(cmd: &str) -> Option<(UdpTarget, bool)> {
    let mut words = cmd.split_whitespace();
    if !words.next()?.eq_ignore_ascii_case("streamframes") {
        return None;
    }
    let mut udp = None;
    let mut six_d = None;
    for w in words {
        let lw = w.to_ascii_lowercase();
        if let Some(rest) = lw.strip_prefix("udp:") {
            let (addr, port) = match rest.rsplit_once(':') {
                Some((a, p)) => (Some(a.to_string()), p),
                None => (None, rest),
            };
            udp = Some((addr, port.parse().ok()?));
        } else if lw == "6d" {
            six_d = Some(false);
        } else if lw == "6dres" {
            six_d = Some(true);
        }
    }
    Some((udp, six_d?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_6d_frame_round_trips_and_nan_is_untracked() {
        let frame = Frame6d {
            timestamp_us: 123_456_789,
            frame: 42,
            drop_rate: 1,
            out_of_sync_rate: 2,
            bodies: vec![
                Body6d {
                    pos_mm: [1000.0, -250.0, 1500.0],
                    rot: quat_to_columns([0.0, 0.0, 0.5f64.sqrt(), 0.5f64.sqrt()]),
                    residual: Some(0.7),
                },
                Body6d {
                    pos_mm: [f32::NAN; 3],
                    rot: [f32::NAN; 9],
                    residual: Some(0.0),
                },
            ],
        };
        for residual in [false, true] {
            let mut wire = Vec::new();
            encode_6d(&frame, residual, &mut wire);
            let (kind, payload, n) = split_packet(&wire).unwrap().unwrap();
            assert_eq!((kind, n), (packet::DATA, wire.len()));
            let mut out = Frame6d::default();
            decode_6d(payload, &mut out).unwrap();
            assert_eq!((out.timestamp_us, out.frame), (123_456_789, 42));
            assert_eq!((out.drop_rate, out.out_of_sync_rate), (1, 2));
            assert_eq!(out.bodies.len(), 2);
            assert_eq!(out.bodies[0].pos_mm, [1000.0, -250.0, 1500.0]);
            assert_eq!(out.bodies[0].residual.is_some(), residual);
            assert!(out.bodies[0].tracked());
            assert!(!out.bodies[1].tracked());
            // 90° about z: the body's x axis is the frame's y axis (column 0 = (0, 1, 0)).
            let r = out.bodies[0].rot;
            assert!((r[0]).abs() < 1e-6 && (r[1] - 1.0).abs() < 1e-6, "{r:?}");
            let q = out.bodies[0].quat_xyzw();
            assert!((q[2] - 0.5f64.sqrt()).abs() < 1e-6 && (q[3] - 0.5f64.sqrt()).abs() < 1e-6);
        }
    }

    #[test]
    fn matrices_turn_into_the_quaternions_they_came_from() {
        let qs = [
            [0.0, 0.0, 0.0, 1.0],
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.1, -0.7, 0.3, 0.2],
            [-0.5, 0.5, 0.5, -0.5],
        ];
        for q in qs {
            let n = q.iter().map(|v: &f64| v * v).sum::<f64>().sqrt();
            let q = q.map(|v| v / n);
            let back = Body6d {
                rot: quat_to_columns(q),
                ..Body6d::default()
            }
            .quat_xyzw();
            // q and −q are the same rotation.
            let dot: f64 = q.iter().zip(&back).map(|(a, b)| a * b).sum();
            assert!(dot.abs() > 1.0 - 1e-6, "{q:?} → {back:?}");
        }
    }

    #[test]
    fn body_names_come_in_index_order_from_both_layouts() {
        let new = encode_6d_parameters(&["cf1".into(), "wand & tip".into()]);
        assert_eq!(parse_6d_names(&new).unwrap(), ["cf1", "wand & tip"]);
        let old = "<QTM_Parameters_Ver_1.12><The_6D><Bodies>2</Bodies><Body><Name>a</Name><RGBColor>255</RGBColor><Point><X>1</X></Point></Body><Body><Name> b </Name></Body></The_6D></QTM_Parameters_Ver_1.12>";
        assert_eq!(parse_6d_names(old).unwrap(), ["a", "b"]);
        assert_eq!(
            parse_6d_names("<QTM_Parameters_Ver_1.25><The_6D></The_6D></QTM_Parameters_Ver_1.25>")
                .unwrap(),
            Vec::<String>::new()
        );
        assert!(parse_6d_names("<General/>").is_err());
    }

    #[test]
    fn stream_commands_name_their_port_and_component() {
        assert_eq!(
            parse_stream_command("StreamFrames AllFrames UDP:4545 6D"),
            Some((Some((None, 4545)), false))
        );
        assert_eq!(
            parse_stream_command("streamframes allframes udp:10.0.0.2:4545 6dres"),
            Some((Some((Some("10.0.0.2".into()), 4545)), true))
        );
        assert_eq!(
            parse_stream_command("streamframes allframes 6d"),
            Some((None, false))
        );
        assert_eq!(parse_stream_command("streamframes allframes 3d"), None);
        assert_eq!(parse_stream_command("getparameters 6d"), None);
    }

    #[test]
    fn bad_packets_are_errors_not_panics() {
        assert_eq!(
            split_packet(&[1, 0, 0, 0, 1, 0, 0, 0]),
            Err(QtmError::BadSize(1))
        );
        assert_eq!(split_packet(&[20, 0, 0, 0, 1, 0]), Ok(None));
        let mut out = Frame6d::default();
        assert!(decode_6d(&[0; 10], &mut out).is_err());
        // A 6D component claiming a million bodies in 8 bytes.
        let mut p = vec![0u8; 16];
        p[12] = 1;
        p.extend_from_slice(&16u32.to_le_bytes());
        p.extend_from_slice(&5u32.to_le_bytes());
        p.extend_from_slice(&1_000_000u32.to_le_bytes());
        p.extend_from_slice(&[0; 4]);
        assert!(matches!(
            decode_6d(&p, &mut out),
            Err(QtmError::BodyCount(..))
        ));
    }
}
