//! The recording's MCAP writer: append-only, its memory bounded however long the session.
//!
//! The `mcap` crate's writer keeps every chunk's index (a record with a map of each channel's
//! message-index offset) in memory until the file is finished: at one chunk a second and some
//! 70 channels for ten vehicles, 9 MB an hour (measured, docs/performance.md#soak). Here each
//! chunk index goes, as the record it will be, into an unlinked spool file beside the recording
//! as soon as its chunk is written, and is copied into the summary at the end; what stays in
//! memory is the open chunk, one entry per channel and schema, and the metadata records' index.
//!
//! The layout is the MCAP specification's (mcap.dev/spec): magic, header, the data section
//! (schemas and channels where first used, zstd chunks each followed by its message indexes,
//! metadata records), data end with the data section's CRC, the summary (schemas, channels,
//! statistics, chunk indexes, metadata indexes), the summary offsets, the footer with the
//! summary's CRC, magic. Every length and CRC is checked by the `mcap` crate's reader in the
//! tests below, and by PyPI `mcap` and foxglove's readers in tests/recording_peers.rs.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{self, Read, Seek, SeekFrom, Write};

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

mod op {
    pub const HEADER: u8 = 0x01;
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const MESSAGE_INDEX: u8 = 0x07;
    pub const CHUNK_INDEX: u8 = 0x08;
    pub const STATISTICS: u8 = 0x0B;
    pub const METADATA: u8 = 0x0C;
    pub const METADATA_INDEX: u8 = 0x0D;
    pub const SUMMARY_OFFSET: u8 = 0x0E;
    pub const DATA_END: u8 = 0x0F;
}

/// A chunk is closed past this many uncompressed bytes (and by [`McapWriter::flush`]).
const CHUNK_BYTES: usize = 1 << 20;

/// zstd's level for the chunks: 1, the fastest (a session's JSON and MAVLink compress 4–6×).
const ZSTD_LEVEL: i32 = 1;

/// A record's body, built in place: `op`, a length patched at the end, then what `body` writes.
fn record(
    out: &mut Vec<u8>,
    op: u8,
    body: impl FnOnce(&mut Vec<u8>) -> io::Result<()>,
) -> io::Result<()> {
    out.push(op);
    let at = out.len();
    out.extend_from_slice(&[0; 8]);
    body(out)?;
    let len = (out.len() - at - 8) as u64;
    out[at..at + 8].copy_from_slice(&len.to_le_bytes());
    Ok(())
}

fn u16le(out: &mut Vec<u8>, v: u16) {
    out.extend_from_slice(&v.to_le_bytes());
}

fn u32le(out: &mut Vec<u8>, v: u32) {
    out.extend_from_slice(&v.to_le_bytes());
}

fn u64le(out: &mut Vec<u8>, v: u64) {
    out.extend_from_slice(&v.to_le_bytes());
}

/// A length as MCAP's u32 prefix; a string or map past 4 GiB is refused, not wrapped.
fn len32(n: usize) -> io::Result<u32> {
    u32::try_from(n).map_err(|_| io::Error::new(io::ErrorKind::InvalidInput, "over 4 GiB"))
}

fn string(out: &mut Vec<u8>, s: &str) -> io::Result<()> {
    u32le(out, len32(s.len())?);
    out.extend_from_slice(s.as_bytes());
    Ok(())
}

/// A `Map<string, string>`: its byte length, then each key and value.
fn string_map(out: &mut Vec<u8>, m: &BTreeMap<String, String>) -> io::Result<()> {
    let at = out.len();
    u32le(out, 0);
    for (k, v) in m {
        string(out, k)?;
        string(out, v)?;
    }
    let n = len32(out.len() - at - 4)?;
    out[at..at + 4].copy_from_slice(&n.to_le_bytes());
    Ok(())
}

/// The open chunk: its records uncompressed, and each channel's (log time, offset) entries.
#[derive(Default)]
struct Chunk {
    records: Vec<u8>,
    /// By channel id; a channel's `Vec` is kept (emptied) from chunk to chunk.
    index: BTreeMap<u16, Vec<(u64, u64)>>,
    bounds: Option<(u64, u64)>,
}

/// The summary section as it is written: its CRC, and where each group of records went.
struct Summary<'a> {
    out: &'a mut io::BufWriter<File>,
    start: u64,
    pos: u64,
    crc: crc32fast::Hasher,
    /// (opcode, start, length) of each group, for the summary offsets.
    groups: Vec<(u8, u64, u64)>,
}

impl Summary<'_> {
    fn put(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.out.write_all(bytes)?;
        self.crc.update(bytes);
        self.pos += bytes.len() as u64;
        Ok(())
    }

    /// A group of records of one opcode (none: no group).
    fn group(&mut self, op: u8, records: &[Vec<u8>]) -> io::Result<()> {
        let at = self.pos;
        for r in records {
            self.put(r)?;
        }
        if self.pos > at {
            self.groups.push((op, at, self.pos - at));
        }
        Ok(())
    }

    /// The chunk indexes, back from the spool.
    fn spooled(&mut self, spool: io::BufWriter<File>, len: u64, chunks: u32) -> io::Result<()> {
        let mut spool = spool.into_inner().map_err(|e| e.into_error())?;
        spool.seek(SeekFrom::Start(0))?;
        let mut block = vec![0u8; 1 << 16];
        let (at, mut left) = (self.pos, len);
        while left > 0 {
            let want = usize::try_from(left.min(1 << 16)).unwrap_or(1 << 16);
            let n = spool.read(&mut block[..want])?;
            if n == 0 {
                return Err(io::Error::new(
                    io::ErrorKind::UnexpectedEof,
                    "the chunk index spool is short",
                ));
            }
            self.put(&block[..n])?;
            left -= n as u64;
        }
        if chunks > 0 {
            self.groups.push((op::CHUNK_INDEX, at, self.pos - at));
        }
        Ok(())
    }

    /// The summary offsets, the footer with the summary's CRC, and the closing magic.
    fn end(mut self) -> io::Result<()> {
        let offsets_at = self.pos;
        let mut rec = Vec::new();
        for (g, start, len) in std::mem::take(&mut self.groups) {
            rec.clear();
            record(&mut rec, op::SUMMARY_OFFSET, |b| {
                b.push(g);
                u64le(b, start);
                u64le(b, len);
                Ok(())
            })?;
            self.put(&rec)?;
        }
        rec.clear();
        rec.push(op::FOOTER);
        u64le(&mut rec, 20);
        u64le(&mut rec, self.start);
        u64le(&mut rec, offsets_at);
        self.crc.update(&rec);
        u32le(&mut rec, self.crc.finalize());
        self.out.write_all(&rec)?;
        self.out.write_all(MAGIC)
    }
}

/// An MCAP file being written; [`McapWriter::finish`] writes its summary and end.
pub struct McapWriter {
    out: io::BufWriter<File>,
    /// Bytes written so far (the next record's offset).
    pos: u64,
    /// The data section's CRC, over every byte up to the data end record.
    crc: crc32fast::Hasher,
    chunk: Chunk,
    zstd: zstd::bulk::Compressor<'static>,
    /// The chunk indexes, as records, in an unlinked file (gone with the process).
    spool: io::BufWriter<File>,
    spool_len: u64,
    chunks: u32,
    /// Schema and channel records as written, for the summary.
    schemas: Vec<Vec<u8>>,
    channels: Vec<Vec<u8>>,
    /// (offset, length, name) of each metadata record.
    metadata: Vec<(u64, u64, String)>,
    /// Messages per channel id.
    counts: BTreeMap<u16, u64>,
    bounds: Option<(u64, u64)>,
    scratch: Vec<u8>,
}

impl McapWriter {
    /// Starts a file in `out` (empty), spooling its chunk indexes into `spool` (an unlinked
    /// file, read back at the end).
    pub fn create(out: File, spool: File, profile: &str, library: &str) -> io::Result<Self> {
        let mut w = McapWriter {
            out: io::BufWriter::with_capacity(1 << 16, out),
            pos: 0,
            crc: crc32fast::Hasher::new(),
            chunk: Chunk::default(),
            zstd: zstd::bulk::Compressor::new(ZSTD_LEVEL)?,
            spool: io::BufWriter::new(spool),
            spool_len: 0,
            chunks: 0,
            schemas: Vec::new(),
            channels: Vec::new(),
            metadata: Vec::new(),
            counts: BTreeMap::new(),
            bounds: None,
            scratch: Vec::new(),
        };
        w.put(MAGIC)?;
        let mut rec = Vec::new();
        record(&mut rec, op::HEADER, |b| {
            string(b, profile)?;
            string(b, library)
        })?;
        w.put(&rec)?;
        Ok(w)
    }

    /// Bytes in the data section (its CRC kept).
    fn put(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.out.write_all(bytes)?;
        self.crc.update(bytes);
        self.pos += bytes.len() as u64;
        Ok(())
    }

    /// A schema (id from 1: 0 means none), written where it is first used and in the summary.
    pub fn add_schema(&mut self, name: &str, encoding: &str, data: &[u8]) -> io::Result<u16> {
        let id = u16::try_from(self.schemas.len() + 1)
            .map_err(|_| io::Error::new(io::ErrorKind::InvalidInput, "over 65535 schemas"))?;
        let mut rec = Vec::new();
        record(&mut rec, op::SCHEMA, |b| {
            u16le(b, id);
            string(b, name)?;
            string(b, encoding)?;
            u32le(b, len32(data.len())?);
            b.extend_from_slice(data);
            Ok(())
        })?;
        self.put(&rec)?;
        self.schemas.push(rec);
        Ok(id)
    }

    /// A channel (id from 0) of `schema` (0: none).
    pub fn add_channel(
        &mut self,
        schema: u16,
        topic: &str,
        encoding: &str,
        metadata: &BTreeMap<String, String>,
    ) -> io::Result<u16> {
        let id = u16::try_from(self.channels.len())
            .map_err(|_| io::Error::new(io::ErrorKind::InvalidInput, "over 65536 channels"))?;
        let mut rec = Vec::new();
        record(&mut rec, op::CHANNEL, |b| {
            u16le(b, id);
            u16le(b, schema);
            string(b, topic)?;
            string(b, encoding)?;
            string_map(b, metadata)
        })?;
        self.put(&rec)?;
        self.channels.push(rec);
        self.counts.insert(id, 0);
        Ok(id)
    }

    /// A message on `channel` into the open chunk.
    pub fn write_message(
        &mut self,
        channel: u16,
        sequence: u32,
        log_time: u64,
        data: &[u8],
    ) -> io::Result<()> {
        if usize::from(channel) >= self.channels.len() {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "no such channel",
            ));
        }
        let c = &mut self.chunk;
        let offset = c.records.len() as u64;
        record(&mut c.records, op::MESSAGE, |b| {
            u16le(b, channel);
            u32le(b, sequence);
            u64le(b, log_time);
            u64le(b, log_time);
            b.extend_from_slice(data);
            Ok(())
        })?;
        c.index.entry(channel).or_default().push((log_time, offset));
        c.bounds = Some(match c.bounds {
            None => (log_time, log_time),
            Some((a, z)) => (a.min(log_time), z.max(log_time)),
        });
        *self.counts.entry(channel).or_default() += 1;
        self.bounds = Some(match self.bounds {
            None => (log_time, log_time),
            Some((a, z)) => (a.min(log_time), z.max(log_time)),
        });
        if self.chunk.records.len() >= CHUNK_BYTES {
            self.close_chunk()?;
        }
        Ok(())
    }

    /// A metadata record (in the data section, after the open chunk).
    pub fn write_metadata(
        &mut self,
        name: &str,
        values: &BTreeMap<String, String>,
    ) -> io::Result<()> {
        self.close_chunk()?;
        let mut rec = Vec::new();
        record(&mut rec, op::METADATA, |b| {
            string(b, name)?;
            string_map(b, values)
        })?;
        let at = self.pos;
        self.put(&rec)?;
        self.metadata.push((at, rec.len() as u64, name.to_string()));
        Ok(())
    }

    /// Closes the open chunk and hands the file what was written (a crash loses no more).
    pub fn flush(&mut self) -> io::Result<()> {
        self.close_chunk()?;
        self.out.flush()
    }

    /// The open chunk, compressed, with its message indexes after it; its index to the spool.
    fn close_chunk(&mut self) -> io::Result<()> {
        let Some((start, end)) = self.chunk.bounds.take() else {
            return Ok(());
        };
        let plain = std::mem::take(&mut self.chunk.records);
        let packed = self.zstd.compress(&plain)?;
        let chunk_at = self.pos;
        let mut head = std::mem::take(&mut self.scratch);
        head.clear();
        head.push(op::CHUNK);
        let body = 8 + 8 + 8 + 4 + 4 + 4 + 8 + packed.len() as u64;
        u64le(&mut head, body);
        u64le(&mut head, start);
        u64le(&mut head, end);
        u64le(&mut head, plain.len() as u64);
        u32le(&mut head, crc32fast::hash(&plain));
        string(&mut head, "zstd")?;
        u64le(&mut head, packed.len() as u64);
        let r = self.put(&head).and_then(|_| self.put(&packed));
        let chunk_len = self.pos - chunk_at;
        // The message indexes, one record per channel in the chunk.
        let mut offsets = BTreeMap::new();
        let index_at = self.pos;
        let mut index = std::mem::take(&mut self.chunk.index);
        let mut r = r;
        for (&channel, entries) in index.iter_mut() {
            if entries.is_empty() || r.is_err() {
                continue;
            }
            head.clear();
            r = record(&mut head, op::MESSAGE_INDEX, |b| {
                u16le(b, channel);
                u32le(b, len32(entries.len() * 16)?);
                for &(t, o) in entries.iter() {
                    u64le(b, t);
                    u64le(b, o);
                }
                Ok(())
            });
            offsets.insert(channel, self.pos);
            entries.clear();
            r = r.and_then(|_| self.put(&head));
        }
        self.chunk.index = index;
        let index_len = self.pos - index_at;
        // The chunk's index, for the summary.
        head.clear();
        let r = r.and_then(|_| {
            record(&mut head, op::CHUNK_INDEX, |b| {
                u64le(b, start);
                u64le(b, end);
                u64le(b, chunk_at);
                u64le(b, chunk_len);
                u32le(b, (offsets.len() * 10) as u32);
                for (&c, &o) in &offsets {
                    u16le(b, c);
                    u64le(b, o);
                }
                u64le(b, index_len);
                string(b, "zstd")?;
                u64le(b, packed.len() as u64);
                u64le(b, plain.len() as u64);
                Ok(())
            })
        });
        let r = r.and_then(|_| self.spool.write_all(&head));
        self.spool_len += head.len() as u64;
        self.chunks += 1;
        self.scratch = head;
        let mut plain = plain;
        plain.clear();
        self.chunk.records = plain;
        r
    }

    /// Closes the last chunk, writes the summary and the footer: the file is complete.
    pub fn finish(mut self) -> io::Result<File> {
        self.close_chunk()?;
        let mut rec = Vec::new();
        let crc = self.crc.clone().finalize();
        record(&mut rec, op::DATA_END, |b| {
            u32le(b, crc);
            Ok(())
        })?;
        self.put(&rec)?;
        let mut stats = Vec::new();
        self.statistics(&mut stats)?;
        let McapWriter {
            mut out,
            pos,
            spool,
            spool_len,
            chunks,
            schemas,
            channels,
            metadata,
            ..
        } = self;
        let mut s = Summary {
            out: &mut out,
            start: pos,
            pos,
            crc: crc32fast::Hasher::new(),
            groups: Vec::new(),
        };
        s.group(op::SCHEMA, &schemas)?;
        s.group(op::CHANNEL, &channels)?;
        s.group(op::STATISTICS, &[stats])?;
        s.spooled(spool, spool_len, chunks)?;
        let mut index = Vec::new();
        for (offset, length, name) in &metadata {
            let mut rec = Vec::new();
            record(&mut rec, op::METADATA_INDEX, |b| {
                u64le(b, *offset);
                u64le(b, *length);
                string(b, name)
            })?;
            index.push(rec);
        }
        s.group(op::METADATA_INDEX, &index)?;
        s.end()?;
        out.flush()?;
        out.into_inner().map_err(|e| e.into_error())
    }

    fn statistics(&self, rec: &mut Vec<u8>) -> io::Result<()> {
        let (start, end) = self.bounds.unwrap_or((0, 0));
        record(rec, op::STATISTICS, |b| {
            u64le(b, self.counts.values().sum());
            u16le(b, self.schemas.len() as u16);
            u32le(b, self.channels.len() as u32);
            u32le(b, 0);
            u32le(b, self.metadata.len() as u32);
            u32le(b, self.chunks);
            u64le(b, start);
            u64le(b, end);
            u32le(b, (self.counts.len() * 10) as u32);
            for (&c, &n) in &self.counts {
                u16le(b, c);
                u64le(b, n);
            }
            Ok(())
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spool() -> File {
        static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let p = std::env::temp_dir().join(format!("fieldpilot-spool-{}-{n}", std::process::id()));
        let f = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(&p)
            .unwrap();
        std::fs::remove_file(&p).unwrap();
        f
    }

    /// A message as written: (topic, log time, data).
    type Sent = (String, u64, Vec<u8>);

    /// A file of `chunks` chunks on three channels (two schemas, one without), with two
    /// metadata records; its bytes and the messages written, (topic, log time, data).
    fn sample(chunks: u64) -> (Vec<u8>, Vec<Sent>) {
        static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let path =
            std::env::temp_dir().join(format!("fieldpilot-write-{}-{n}.mcap", std::process::id()));
        let file = File::create(&path).unwrap();
        let mut w = McapWriter::create(file, spool(), "fieldpilot", "test").unwrap();
        let s1 = w.add_schema("a", "jsonschema", b"{}").unwrap();
        let s2 = w
            .add_schema("b", "jsonschema", b"{\"type\":\"object\"}")
            .unwrap();
        let mut meta = BTreeMap::new();
        meta.insert("k".to_string(), "v".to_string());
        let topics = [("/a", s1), ("/b", s2), ("/raw", 0)];
        let mut ids = Vec::new();
        for (t, s) in topics {
            ids.push(w.add_channel(s, t, "json", &meta).unwrap());
        }
        w.write_metadata("first", &meta).unwrap();
        let mut sent = Vec::new();
        let mut seq = 0;
        for c in 0..chunks {
            for k in 0..(c % 5 + 1) {
                // Channel /b only every other chunk: a chunk index names only its channels.
                for (j, &(t, _)) in topics.iter().enumerate() {
                    if j == 1 && c % 2 == 1 {
                        continue;
                    }
                    let log = 1_000_000_000 * c + 1000 * k + j as u64;
                    let data = format!("{{\"c\":{c},\"k\":{k},\"t\":\"{t}\"}}").into_bytes();
                    seq += 1;
                    w.write_message(ids[j], seq, log, &data).unwrap();
                    sent.push((t.to_string(), log, data));
                }
            }
            w.flush().unwrap();
        }
        w.write_metadata("last", &BTreeMap::new()).unwrap();
        w.finish().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        (bytes, sent)
    }

    fn le64(b: &[u8], at: usize) -> u64 {
        u64::from_le_bytes(b[at..at + 8].try_into().unwrap())
    }

    #[test]
    fn the_mcap_crate_reads_every_message_linearly_with_chunk_crcs_checked() {
        let (bytes, sent) = sample(12);
        let opts = mcap::read::Options::ValidateChunkCrcs.into();
        let got: Vec<Sent> = mcap::MessageStream::new_with_options(&bytes, opts)
            .unwrap()
            .map(|m| {
                let m = m.unwrap();
                (m.channel.topic.clone(), m.log_time, m.data.to_vec())
            })
            .collect();
        assert_eq!(got, sent);
        let schemas: Vec<_> = mcap::MessageStream::new(&bytes)
            .unwrap()
            .take(3)
            .map(|m| m.unwrap().channel.schema.as_ref().map(|s| s.name.clone()))
            .collect();
        assert_eq!(schemas, [Some("a".into()), Some("b".into()), None]);
    }

    #[test]
    fn the_summary_indexes_every_chunk_and_message_and_both_crcs_hold() {
        let (bytes, sent) = sample(12);
        let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
        let stats = summary.stats.clone().unwrap();
        assert_eq!(stats.message_count, sent.len() as u64);
        assert_eq!(
            (stats.schema_count, stats.channel_count, stats.chunk_count),
            (2, 3, 12)
        );
        assert_eq!(stats.metadata_count, 2);
        assert_eq!(stats.message_start_time, 0);
        assert_eq!(
            stats.message_end_time,
            sent.iter().map(|m| m.1).max().unwrap()
        );
        assert_eq!(summary.chunk_indexes.len(), 12);
        let mut via_index = Vec::new();
        for ci in &summary.chunk_indexes {
            let indexes = summary.read_message_indexes(&bytes, ci).unwrap();
            assert_eq!(indexes.len(), ci.message_index_offsets.len());
            let mut n = 0;
            for (channel, entries) in &indexes {
                for e in entries {
                    let m = summary.seek_message(&bytes, ci, e).unwrap();
                    assert_eq!(m.channel.topic, channel.topic);
                    assert_eq!(m.log_time, e.log_time);
                    n += 1;
                }
            }
            let streamed: Vec<_> = summary
                .stream_chunk(&bytes, ci)
                .unwrap()
                .map(|m| {
                    let m = m.unwrap();
                    (m.channel.topic.clone(), m.log_time, m.data.to_vec())
                })
                .collect();
            assert_eq!(streamed.len(), n);
            assert!(streamed
                .iter()
                .all(|m| (ci.message_start_time..=ci.message_end_time).contains(&m.1)));
            via_index.extend(streamed);
        }
        assert_eq!(via_index, sent);
        let names: Vec<_> = summary
            .metadata_indexes
            .iter()
            .map(|i| mcap::read::metadata(&bytes, i).unwrap().name)
            .collect();
        assert_eq!(names, ["first", "last"]);
        // The footer's summary CRC, over the summary and offsets and the footer up to it.
        let end = bytes.len() - 8;
        let footer = end - 29;
        assert_eq!(bytes[footer], op::FOOTER);
        let summary_at = le64(&bytes, footer + 9) as usize;
        let crc = u32::from_le_bytes(bytes[end - 4..end].try_into().unwrap());
        assert_eq!(crc, crc32fast::hash(&bytes[summary_at..end - 4]));
        // The data end's CRC, over everything before it.
        let data_end = summary_at - 13;
        assert_eq!(bytes[data_end], op::DATA_END);
        let crc = u32::from_le_bytes(bytes[data_end + 9..summary_at].try_into().unwrap());
        assert_eq!(crc, crc32fast::hash(&bytes[..data_end]));
        assert_eq!(&bytes[..8], MAGIC);
        assert_eq!(&bytes[bytes.len() - 8..], MAGIC);
    }

    #[test]
    fn a_file_without_messages_is_complete() {
        let (bytes, sent) = sample(0);
        assert!(sent.is_empty());
        let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
        assert_eq!(summary.stats.unwrap().chunk_count, 0);
        assert_eq!(summary.channels.len(), 3);
        assert_eq!(mcap::MessageStream::new(&bytes).unwrap().count(), 0);
    }
}
