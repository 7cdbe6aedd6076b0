//! MAVLink telemetry logs from a recording: `fieldpilot export tlog`. One `.tlog` per vehicle,
//! both directions merged in time order; each record is the 8-byte big-endian µs Unix time,
//! then one raw frame (pymavlink `mavutil.mavlogfile`). The time's low two bits say the
//! direction as MAVProxy stamps them: 0 for what the vehicle sent (the first link), 3 for
//! what the ground station sent (PROTOCOLS.md G). Frames are cut from the recorded datagrams
//! by the `mavlink` crate's reader; bytes of a datagram that are not a frame are left out.

use super::read::Recording;
use mavlink::dialects::common::MavMessage;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// What one vehicle's tlog holds.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct TlogSummary {
    pub path: PathBuf,
    /// Frames from the vehicle, and to it.
    pub rx_frames: u64,
    pub tx_frames: u64,
    /// Frames per message name (both directions).
    pub by_type: BTreeMap<String, u64>,
}

/// The frames of one datagram, raw, each with its message name (`None`: an id the dialect does
/// not know).
pub fn frames(datagram: &[u8]) -> Vec<(Vec<u8>, Option<&'static str>)> {
    use mavlink::Message as _;
    let mut reader =
        mavlink::MavlinkReader::with_capacity(mavlink::consts::MAX_FRAME_SIZE, datagram);
    let mut out = Vec::new();
    while let Ok(raw) = reader.read_any_raw_message_signed::<MavMessage>(None) {
        let bytes = match &raw {
            mavlink::MAVLinkMessageRaw::V1(m) => m.raw_bytes().to_vec(),
            mavlink::MAVLinkMessageRaw::V2(m) => m.raw_bytes().to_vec(),
        };
        let name = MavMessage::parse(raw.version(), raw.message_id(), raw.payload())
            .ok()
            .map(|m| m.message_name());
        out.push((bytes, name));
    }
    out
}

/// The vehicles whose MAVLink is in `rec` (topics `/mavlink/NAME/rx` and `/tx`).
pub fn vehicles(rec: &Recording) -> Vec<String> {
    let mut v: Vec<String> = rec
        .channels
        .keys()
        .filter_map(|t| t.strip_prefix("/mavlink/"))
        .filter_map(|t| t.strip_suffix("/rx").or_else(|| t.strip_suffix("/tx")))
        .map(str::to_string)
        .collect();
    v.dedup();
    v
}

/// Writes `DIR/STEM-VEHICLE.tlog` for each vehicle of `rec`.
pub fn export(rec: &Recording, stem: &str, dir: &Path) -> anyhow::Result<Vec<TlogSummary>> {
    std::fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
    let mut out = Vec::new();
    for v in vehicles(rec) {
        let (rx, tx) = (format!("/mavlink/{v}/rx"), format!("/mavlink/{v}/tx"));
        let path = dir.join(format!("{stem}-{v}.tlog"));
        let file =
            std::fs::File::create(&path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        let mut w = std::io::BufWriter::new(file);
        let mut s = TlogSummary {
            path: path.clone(),
            ..TlogSummary::default()
        };
        // File order is log-time order per producer; merge the two directions by time (stable).
        let mut msgs: Vec<_> = rec
            .messages
            .iter()
            .filter(|m| m.topic == rx || m.topic == tx)
            .collect();
        msgs.sort_by_key(|m| m.log_ns);
        for m in msgs {
            let sent = m.topic == tx;
            let usec = (m.log_ns / 1000) & !3 | if sent { 3 } else { 0 };
            for (frame, name) in frames(&m.data) {
                w.write_all(&usec.to_be_bytes())?;
                w.write_all(&frame)?;
                if sent {
                    s.tx_frames += 1;
                } else {
                    s.rx_frames += 1;
                }
                *s.by_type
                    .entry(name.unwrap_or("UNKNOWN").to_string())
                    .or_insert(0) += 1;
            }
        }
        w.flush()?;
        out.push(s);
    }
    Ok(out)
}
