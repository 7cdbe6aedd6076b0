//! MAVLink telemetry logs from a recording: `fieldpilot export tlog`. One `.tlog` per vehicle,
//! both directions merged in time order; each record is the 8-byte big-endian µs Unix time,
//! then one raw frame (pymavlink `mavutil.mavlogfile`). The time's low two bits say the
//! direction as MAVProxy stamps them: 0 for what the vehicle sent (the first link), 3 for
//! what the ground station sent (PROTOCOLS.md G). Frames are cut from the recorded datagrams
//! by the `mavlink` crate's reader; bytes of a datagram that are not a frame are left out.
//!
//! With `record.tlog` ([`Live`]) the recording's thread also writes them as they come, one
//! file per vehicle beside the recording, in time order (a frame is held back 0.2 s, so one
//! producer's frame that reaches the queue after another's newer one still goes first), flushed
//! every second with the recording's chunks: a `kill -9` loses at most the last second or so.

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

/// A frame is written once the newest frame seen is this much newer, ns.
const HOLD_NS: u64 = 200_000_000;

/// One vehicle's live tlog ([`super::RecordConfig::tlog`]).
pub struct Live {
    path: PathBuf,
    out: Option<std::io::BufWriter<std::fs::File>>,
    /// (time stamp with the direction bits, frame), not yet written.
    pending: Vec<(u64, Vec<u8>)>,
    newest_ns: u64,
}

impl Live {
    /// A datagram of topic `/mavlink/VEHICLE/rx|tx` into that vehicle's tlog (opened on its
    /// first frame); other topics are not MAVLink of a vehicle.
    pub fn take(
        all: &mut BTreeMap<String, Live>,
        dir: &Path,
        stem: &str,
        topic: &str,
        log_ns: u64,
        datagram: &[u8],
    ) {
        let Some(rest) = topic.strip_prefix("/mavlink/") else {
            return;
        };
        let (vehicle, sent) = match (rest.strip_suffix("/rx"), rest.strip_suffix("/tx")) {
            (Some(v), _) => (v, false),
            (_, Some(v)) => (v, true),
            _ => return,
        };
        if !all.contains_key(vehicle) {
            let path = dir.join(format!("{stem}-{vehicle}.tlog"));
            let out = match std::fs::File::create(&path) {
                Ok(f) => {
                    tracing::info!(path = %path.display(), vehicle, "live tlog");
                    Some(std::io::BufWriter::new(f))
                }
                Err(e) => {
                    tracing::warn!(path = %path.display(), error = %e, "cannot write the live tlog (the recording goes on)");
                    None
                }
            };
            all.insert(
                vehicle.to_string(),
                Live {
                    path,
                    out,
                    pending: Vec::new(),
                    newest_ns: 0,
                },
            );
        }
        let Some(l) = all.get_mut(vehicle) else {
            return;
        };
        if l.out.is_none() {
            return;
        }
        let usec = (log_ns / 1000) & !3 | if sent { 3 } else { 0 };
        for (frame, _) in frames(datagram) {
            l.pending.push((usec, frame));
        }
        l.newest_ns = l.newest_ns.max(log_ns);
    }

    /// Writes what is old enough (everything at the end) and flushes.
    pub fn flush_all(all: &mut BTreeMap<String, Live>, end: bool) {
        for l in all.values_mut() {
            let Some(out) = l.out.as_mut() else {
                continue;
            };
            // Stable: one producer's frames keep their order within a stamp.
            l.pending.sort_by_key(|p| p.0 >> 2);
            let upto = l.newest_ns.saturating_sub(HOLD_NS) / 1000;
            let n = if end {
                l.pending.len()
            } else {
                l.pending.partition_point(|p| p.0 >> 2 <= upto >> 2)
            };
            let mut r = Ok(());
            for (usec, frame) in l.pending.drain(..n) {
                r = r
                    .and_then(|_| out.write_all(&usec.to_be_bytes()))
                    .and_then(|_| out.write_all(&frame));
            }
            let r = r.and_then(|_| out.flush());
            let r = if end {
                r.and_then(|_| out.get_ref().sync_all())
            } else {
                r
            };
            if let Err(e) = r {
                tracing::warn!(path = %l.path.display(), error = %e, "the live tlog stopped (the recording goes on)");
                l.out = None;
                l.pending.clear();
            }
        }
    }
}
