//! Reading a recording back (export, replay, recover): the file's records one by one, each
//! chunk decompressed and its CRC checked by the `mcap` crate, the framing walked here so that
//! every error names the byte offset of the record it is in. A file cut short (a `kill -9`, a
//! full disk) reads up to its last complete chunk: [`Recording::truncated`] says where it ends.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// One message of a recording.
#[derive(Clone, Debug)]
pub struct Msg {
    pub topic: String,
    pub encoding: String,
    pub log_ns: u64,
    pub data: Vec<u8>,
}

/// A recording's channels and messages, in file order.
#[derive(Clone, Debug, Default)]
pub struct Recording {
    pub profile: String,
    pub library: String,
    pub messages: Vec<Msg>,
    /// Metadata records by name (the last of each name).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Channel topic → its encoding, schema and metadata.
    pub channels: BTreeMap<String, ChannelInfo>,
    /// The file ends early: what was wrong where (the messages before it are all here).
    pub truncated: Option<String>,
    /// Whether the file's summary (statistics, indexes) was written: it was closed properly.
    pub complete: bool,
}

impl Recording {
    /// Messages per topic.
    pub fn counts(&self) -> BTreeMap<String, u64> {
        let mut c = BTreeMap::new();
        for m in &self.messages {
            *c.entry(m.topic.clone()).or_insert(0) += 1;
        }
        c
    }

    /// The `fieldpilot` metadata record, checked: a recording of another layout version names
    /// both versions.
    pub fn fieldpilot_meta(&self) -> Result<&BTreeMap<String, String>, String> {
        if self.profile != super::PROFILE {
            return Err(format!(
                "not a fieldpilot recording: its MCAP profile is {:?} (written by {:?}), not {:?}",
                self.profile,
                self.library,
                super::PROFILE
            ));
        }
        let m = self
            .metadata
            .get("fieldpilot")
            .ok_or("no `fieldpilot` metadata record: not a recording of `fieldpilot run`")?;
        let v = m.get("format_version").map(String::as_str).unwrap_or("?");
        if v != super::FORMAT_VERSION.to_string() {
            return Err(format!(
                "a recording of layout version {v} (fieldpilot {}); this is fieldpilot {} and reads layout version {}: topics and encodings differ between them",
                m.get("version").map(String::as_str).unwrap_or("?"),
                env!("CARGO_PKG_VERSION"),
                super::FORMAT_VERSION
            ));
        }
        Ok(m)
    }
}

/// A JSON `[x, y, z]` of a recorded message as a vector (`None`: not one).
pub fn vec3_of(v: &serde_json::Value) -> Option<crate::geometry::Vec3> {
    let a = v.as_array()?;
    Some(crate::geometry::Vec3::new(
        a.first()?.as_f64()?,
        a.get(1)?.as_f64()?,
        a.get(2)?.as_f64()?,
    ))
}

/// A channel as declared in the file.
#[derive(Clone, Debug, Default)]
pub struct ChannelInfo {
    pub encoding: String,
    /// Schema name, encoding and data.
    pub schema: Option<(String, String, Vec<u8>)>,
    pub metadata: BTreeMap<String, String>,
}

/// A file that could not be read at all.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("{path}: {error}")]
    Io { path: String, error: std::io::Error },
    #[error("{path}: not an MCAP file (its first 8 bytes are not the MCAP magic)")]
    NotMcap { path: String },
}

const OP_FOOTER: u8 = 0x02;
/// The largest chunk read, uncompressed (256 MiB).
const MAX_CHUNK: u64 = 256 << 20;
const OP_DATA_END: u8 = 0x0F;

/// A zstd chunk of `size` bytes, decompressed: the buffer is only reserved in full when the
/// frame itself says it holds that much (a damaged header cannot make a 100-byte chunk reserve
/// 256 MiB); a frame that does not say grows its buffer as it decompresses.
fn unzstd(data: &[u8], size: usize) -> Result<Vec<u8>, String> {
    use std::io::Read as _;
    match zstd::zstd_safe::get_frame_content_size(data) {
        Ok(Some(n)) if n != size as u64 => Err(format!(
            "its zstd frame holds {n} bytes where it says {size}"
        )),
        Ok(Some(_)) => zstd::bulk::decompress(data, size).map_err(|e| e.to_string()),
        _ => {
            let mut out = Vec::new();
            zstd::stream::read::Decoder::with_buffer(data)
                .map_err(|e| e.to_string())?
                .take(size as u64 + 1)
                .read_to_end(&mut out)
                .map_err(|e| e.to_string())?;
            Ok(out)
        }
    }
}

/// A field of an MCAP record, as the specification lays it out.
#[derive(Clone, Copy)]
enum Field {
    U16,
    U32,
    U64,
    /// A u32 length, then that many bytes (a string, or a u32-prefixed byte array).
    Bytes32,
    /// A u64 length, then that many bytes (a chunk's records).
    Bytes64,
    /// A u32 byte length, then string → string entries filling it exactly.
    StrMap,
}

/// Whether record `op` is one this reader takes (header, schema, channel, message, chunk,
/// metadata, data end), every length in it within the record: `mcap::parse_record` is given
/// nothing else. The rest — indexes, statistics, summary offsets, attachments — is skipped:
/// this reader reads the data section in order and needs none of them. Found by the fuzzing
/// campaign: mcap 0.26 panics on an attachment shorter than its header (its read.rs,
/// `&body[header_len..body.len() - 4]`, `fuzz/corpus/recording/crash-mcap-attachment`), and
/// binrw reserves a string's declared length before reading it (a 70-byte chunk index claimed
/// 4 GiB).
fn read_here(op: u8, body: &[u8]) -> Result<bool, String> {
    use Field::*;
    let layout: &[Field] = match op {
        0x01 => &[Bytes32, Bytes32],               // header: profile, library
        0x03 => &[U16, Bytes32, Bytes32, Bytes32], // schema
        0x04 => &[U16, U16, Bytes32, Bytes32, StrMap], // channel
        0x05 => &[U16, U32, U64, U64],             // message (then its data)
        0x06 => &[U64, U64, U64, U32, Bytes32, Bytes64], // chunk
        0x0C => &[Bytes32, StrMap],                // metadata
        OP_DATA_END => &[U32],
        _ => return Ok(false),
    };
    let mut at = 0usize;
    for f in layout {
        at = field_end(body, at, *f).ok_or_else(|| {
            format!(
                "a field at {at} runs past the record's {} bytes",
                body.len()
            )
        })?;
    }
    Ok(true)
}

/// Where `f` at `at` in `b` ends, if it fits.
fn field_end(b: &[u8], at: usize, f: Field) -> Option<usize> {
    let int = |n: usize| -> Option<u64> {
        let raw = b.get(at..at.checked_add(n)?)?;
        Some(raw.iter().rev().fold(0u64, |v, x| v << 8 | u64::from(*x)))
    };
    let end = match f {
        Field::U16 => at + 2,
        Field::U32 => at + 4,
        Field::U64 => at + 8,
        Field::Bytes32 => (at + 4).checked_add(usize::try_from(int(4)?).ok()?)?,
        Field::Bytes64 => (at + 8).checked_add(usize::try_from(int(8)?).ok()?)?,
        Field::StrMap => {
            let end = (at + 4).checked_add(usize::try_from(int(4)?).ok()?)?;
            let map = b.get(..end)?;
            let mut k = at + 4;
            while k < end {
                k = field_end(map, k, Field::Bytes32)?;
                k = field_end(map, k, Field::Bytes32)?;
            }
            (k == end).then_some(end)?
        }
    };
    (end <= b.len()).then_some(end)
}

/// Reads `path` whole.
pub fn read_file(path: &Path) -> Result<Recording, ReadError> {
    let buf = std::fs::read(path).map_err(|error| ReadError::Io {
        path: path.display().to_string(),
        error,
    })?;
    read_bytes(&buf).map_err(|_| ReadError::NotMcap {
        path: path.display().to_string(),
    })
}

/// The bytes do not start with the MCAP magic.
#[derive(Debug, thiserror::Error)]
#[error("not an MCAP file")]
pub struct NotMcap;

/// Reads an MCAP image; `Err` only when it does not start as one.
pub fn read_bytes(buf: &[u8]) -> Result<Recording, NotMcap> {
    if buf.len() < 8 || &buf[..8] != mcap::MAGIC {
        return Err(NotMcap);
    }
    let mut r = Reader::default();
    let mut at = 8usize;
    while at < buf.len() {
        match r.record(buf, at) {
            Ok(Some(next)) => at = next,
            Ok(None) => break,
            Err(why) => {
                r.rec.truncated = Some(why);
                break;
            }
        }
    }
    let mut rec = r.rec;
    if !rec.complete && rec.truncated.is_none() {
        rec.truncated = Some(format!(
            "ends at byte {} without its summary and footer",
            buf.len()
        ));
    }
    Ok(rec)
}

/// The reader's state between records.
#[derive(Default)]
struct Reader {
    rec: Recording,
    chans: HashMap<u16, (String, String)>,
    schemas: HashMap<u16, (String, String, Vec<u8>)>,
    /// Past the data end: the summary repeats schemas and channels, and indexes.
    in_summary: bool,
}

impl Reader {
    /// The record at `at`: the offset of the next, `None` at the footer, or what is wrong.
    fn record(&mut self, buf: &[u8], at: usize) -> Result<Option<usize>, String> {
        let op = buf[at];
        let len = buf
            .get(at + 1..at + 9)
            .and_then(|b| b.try_into().ok())
            .map(u64::from_le_bytes)
            .ok_or_else(|| format!("cut short at byte {at}: a record's header is incomplete"))?;
        let body_at = at + 9;
        let body = usize::try_from(len)
            .ok()
            .and_then(|l| body_at.checked_add(l))
            .and_then(|end| buf.get(body_at..end))
            .ok_or_else(|| {
                format!(
                    "cut short at byte {at}: a record (opcode 0x{op:02x}) of {len} bytes, {} left",
                    buf.len() - body_at.min(buf.len())
                )
            })?;
        let next = body_at + body.len();
        if op == OP_DATA_END {
            self.in_summary = true;
        }
        if op == OP_FOOTER {
            self.rec.complete = buf.get(next..next + 8) == Some(mcap::MAGIC);
            return Ok(None);
        }
        if !read_here(op, body)
            .map_err(|e| format!("a bad record (opcode 0x{op:02x}) at byte {at}: {e}"))?
        {
            return Ok(Some(next));
        }
        let record = mcap::parse_record(op, body)
            .map_err(|e| format!("a bad record (opcode 0x{op:02x}) at byte {at}: {e}"))?;
        match record {
            mcap::records::Record::Header(h) => {
                self.rec.profile = h.profile;
                self.rec.library = h.library;
            }
            mcap::records::Record::Chunk { header, data } => self.chunk(header, &data, at)?,
            r => self.take(r).map_err(|e| format!("at byte {at}: {e}"))?,
        }
        Ok(Some(next))
    }

    /// A chunk, whole or not at all: its CRC covers every record in it. Decompressed here,
    /// within the size its header gives (at most [`MAX_CHUNK`]), and its records framed here
    /// too, each within the chunk: a damaged chunk cannot make the reader allocate more.
    fn chunk(
        &mut self,
        header: mcap::records::ChunkHeader,
        data: &[u8],
        at: usize,
    ) -> Result<(), String> {
        let bad = |why: String| format!("a bad chunk at byte {at}: {why}");
        if header.uncompressed_size > MAX_CHUNK {
            return Err(bad(format!(
                "it says it holds {} bytes (at most {MAX_CHUNK} are read)",
                header.uncompressed_size
            )));
        }
        let size = header.uncompressed_size as usize;
        let plain = match header.compression.as_str() {
            "zstd" => unzstd(data, size).map_err(bad)?,
            "" => data.to_vec(),
            other => return Err(bad(format!("{other:?} compression is not read here"))),
        };
        if plain.len() != size {
            return Err(bad(format!("{} bytes where it says {size}", plain.len())));
        }
        let crc = crc32fast::hash(&plain);
        if header.uncompressed_crc != 0 && crc != header.uncompressed_crc {
            return Err(bad(format!(
                "its CRC is {crc:08x}, it says {:08x}",
                header.uncompressed_crc
            )));
        }
        let mut k = 0usize;
        while k < plain.len() {
            let op = plain[k];
            let body = plain
                .get(k + 1..k + 9)
                .and_then(|b| b.try_into().ok())
                .map(u64::from_le_bytes)
                .and_then(|len| usize::try_from(len).ok())
                .and_then(|len| plain.get(k + 9..(k + 9).checked_add(len)?))
                .ok_or_else(|| bad(format!("a record at {k} in it runs past its end")))?;
            if !read_here(op, body).map_err(|e| {
                bad(format!(
                    "a bad record (opcode 0x{op:02x}) at {k} in it: {e}"
                ))
            })? {
                k += 9 + body.len();
                continue;
            }
            let r = mcap::parse_record(op, body).map_err(|e| {
                bad(format!(
                    "a bad record (opcode 0x{op:02x}) at {k} in it: {e}"
                ))
            })?;
            self.take(r)
                .map_err(|e| format!("in the chunk at byte {at}: {e}"))?;
            k += 9 + body.len();
        }
        Ok(())
    }

    fn take(&mut self, r: mcap::records::Record<'_>) -> Result<(), String> {
        use mcap::records::Record as R;
        match r {
            R::Schema { header, data } => {
                self.schemas
                    .insert(header.id, (header.name, header.encoding, data.into_owned()));
            }
            R::Channel(c) => {
                let schema = self.schemas.get(&c.schema_id).cloned();
                self.rec
                    .channels
                    .entry(c.topic.clone())
                    .or_insert(ChannelInfo {
                        encoding: c.message_encoding.clone(),
                        schema,
                        metadata: c.metadata.clone(),
                    });
                self.chans.insert(c.id, (c.topic, c.message_encoding));
            }
            R::Message { header, data } if !self.in_summary => {
                let (topic, encoding) =
                    self.chans.get(&header.channel_id).cloned().ok_or_else(|| {
                        format!(
                            "a message on channel {} that was never declared",
                            header.channel_id
                        )
                    })?;
                self.rec.messages.push(Msg {
                    topic,
                    encoding,
                    log_ns: header.log_time,
                    data: data.into_owned(),
                });
            }
            R::Metadata(m) if !self.in_summary => {
                self.rec.metadata.insert(m.name, m.metadata);
            }
            _ => {}
        }
        Ok(())
    }
}

/// Rewrites what `input` holds up to its last complete chunk as a whole file `output`
/// (indexes, statistics, summary): `fieldpilot record recover`.
pub fn recover(input: &Path, output: &Path) -> anyhow::Result<Recording> {
    let rec = read_file(input)?;
    let file =
        std::fs::File::create(output).map_err(|e| anyhow::anyhow!("{}: {e}", output.display()))?;
    let mut w = mcap::WriteOptions::new()
        .profile(rec.profile.clone())
        .library(format!(
            "fieldpilot {} (recovered)",
            env!("CARGO_PKG_VERSION")
        ))
        .compression(Some(mcap::Compression::Zstd))
        .create(std::io::BufWriter::new(file))?;
    for (name, values) in &rec.metadata {
        w.write_metadata(&mcap::records::Metadata {
            name: name.clone(),
            metadata: values.clone(),
        })?;
    }
    let mut ids = HashMap::new();
    let mut schema_ids = HashMap::new();
    for (topic, c) in &rec.channels {
        let sid = match &c.schema {
            Some((name, encoding, data)) => match schema_ids.get(name) {
                Some(&id) => id,
                None => {
                    let id = w.add_schema(name, encoding, data)?;
                    schema_ids.insert(name.clone(), id);
                    id
                }
            },
            None => 0,
        };
        ids.insert(
            topic.clone(),
            w.add_channel(sid, topic, &c.encoding, &c.metadata)?,
        );
    }
    for (seq, m) in rec.messages.iter().enumerate() {
        let Some(&channel_id) = ids.get(&m.topic) else {
            anyhow::bail!("a message on {} that has no channel", m.topic);
        };
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id,
                sequence: seq as u32,
                log_time: m.log_ns,
                publish_time: m.log_ns,
            },
            &m.data,
        )?;
    }
    w.finish()?;
    Ok(rec)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::{Payload, RecordConfig, Recorder, Topic};
    use std::time::{Duration, Instant};

    /// A small recording made by the recorder itself: `n` raw and `n` JSON messages.
    fn recording(name: &str, n: usize, meta: BTreeMap<String, String>) -> Vec<u8> {
        let dir =
            std::env::temp_dir().join(format!("fieldpilot-read-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let cfg = RecordConfig {
            dir: Some(dir.clone()),
            ..RecordConfig::default()
        };
        let base = Instant::now();
        let r = Recorder::start(&cfg, base, meta).unwrap();
        let raw = r.channel(Topic::raw("/mavlink/drone1/rx", "mavlink"));
        let js = r.channel(Topic::json(
            "/vehicles/drone1/mode",
            "fieldpilot.ModeChange",
            "{}",
        ));
        for i in 0..n {
            let at = base + Duration::from_millis(i as u64);
            raw.bytes(at, &[0xFD, i as u8, 1, 2, 3]);
            js.log(at, Payload::Json(serde_json::json!({"i": i})));
        }
        r.close(Duration::from_secs(5));
        let path = r.status().path.unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        bytes
    }

    fn ours() -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        m.insert(
            "format_version".into(),
            crate::record::FORMAT_VERSION.to_string(),
        );
        m.insert("version".into(), env!("CARGO_PKG_VERSION").into());
        m
    }

    #[test]
    fn a_whole_recording_reads_back_in_order() {
        let b = recording("whole", 100, ours());
        let r = read_bytes(&b).unwrap();
        assert!(r.complete && r.truncated.is_none(), "{:?}", r.truncated);
        assert_eq!(r.messages.len(), 200);
        assert_eq!(r.counts()["/mavlink/drone1/rx"], 100);
        assert_eq!(r.messages[2].data, vec![0xFD, 1, 1, 2, 3]);
        assert!(r.fieldpilot_meta().is_ok());
        assert_eq!(r.channels["/vehicles/drone1/mode"].encoding, "json");
    }

    #[test]
    fn every_truncation_reads_its_complete_chunks_and_names_the_offset() {
        let b = recording("cut", 50, ours());
        let whole = read_bytes(&b).unwrap().messages.len();
        for cut in (8..b.len()).step_by(7) {
            let r = read_bytes(&b[..cut]).unwrap();
            let why = r
                .truncated
                .as_deref()
                .unwrap_or_else(|| panic!("cut at {cut}: not truncated"));
            assert!(why.contains("byte"), "{why}");
            assert!(r.messages.len() <= whole);
        }
        assert!(read_bytes(&b[..4]).is_err());
    }

    #[test]
    fn a_flipped_byte_in_a_chunk_is_a_bad_chunk_at_its_offset() {
        let mut b = recording("flip", 50, ours());
        // Somewhere in the first chunk's compressed data (after the header and metadata).
        let at = b.len() / 3;
        b[at] ^= 0x55;
        let r = read_bytes(&b).unwrap();
        let why = r.truncated.expect("the damage is found");
        assert!(why.contains("at byte"), "{why}");
    }

    #[test]
    fn random_bytes_after_the_magic_never_panic() {
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        for len in [0usize, 1, 9, 17, 64, 1000] {
            for _ in 0..200 {
                let mut b = mcap::MAGIC.to_vec();
                for _ in 0..len {
                    seed ^= seed << 13;
                    seed ^= seed >> 7;
                    seed ^= seed << 17;
                    b.push(seed as u8);
                }
                let r = read_bytes(&b).unwrap();
                assert!(r.truncated.is_some() || r.complete);
            }
        }
    }

    #[test]
    fn another_programs_or_versions_recording_is_named() {
        let b = recording("foreign", 3, ours());
        let mut r = read_bytes(&b).unwrap();
        r.profile = "ros2".into();
        let e = r.fieldpilot_meta().unwrap_err();
        assert!(e.contains("\"ros2\""), "{e}");
        let mut old = ours();
        old.insert("format_version".into(), "0".into());
        old.insert("version".into(), "0.0.9".into());
        let b = recording("old", 3, old);
        let e = read_bytes(&b).unwrap().fieldpilot_meta().unwrap_err();
        assert!(e.contains("layout version 0") && e.contains("0.0.9"), "{e}");
        assert!(
            e.contains(&format!(
                "reads layout version {}",
                crate::record::FORMAT_VERSION
            )),
            "{e}"
        );
    }
}
