//! Writing a recording ([`RecordingFile`]) and reading one back ([`Recording::read`]).
//!
//! Durability: messages go into uncompressed MCAP chunks; [`RecordingFile::flush_if_due`]
//! closes the open chunk and flushes the file at least every flush interval (default 100 ms),
//! so a recorder killed with SIGKILL leaves a file whose every closed chunk reads back. Such
//! a file has no summary section and no footer: readers must read it linearly and stop at its
//! end ([`Recording::read`] does; `mcap` tools call this "recover").

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use mcap::records::Metadata;
use mcap::{WriteOptions, Writer};
use shared::contract::{StateSample, TorqueSample, CONTRACT_VERSION};

use crate::format::*;

/// Why a recording could not be written: always names the file.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    /// The file exists already: a recording is never overwritten.
    #[error("--out {0}: the file exists (a recording is never overwritten; choose another name)")]
    Exists(PathBuf),
    /// Something that is not a file, nor a character device, is in the way (a symbolic link,
    /// which could point at a file that would be overwritten; a FIFO, whose open would wait
    /// for a reader; a directory).
    #[error("--out {0}: is a {1}, not a file (give the path of a new file)")]
    NotAFile(PathBuf, &'static str),
    /// Creating or writing the file failed (unwritable directory, full disk...).
    #[error("--out {path}: {detail}")]
    Io { path: PathBuf, detail: String },
}

/// mcap's message with the system's cause: its I/O variant alone says only "I/O error from
/// writing", not that the disk is full.
fn mcap_detail(e: &mcap::McapError) -> String {
    match e {
        mcap::McapError::Io(cause) => format!("{e}: {cause}"),
        other => other.to_string(),
    }
}

/// Channel ids of one service: the JSON channel and, optionally, the raw one.
#[derive(Debug, Clone, Copy)]
struct Channels {
    json: u16,
    raw: Option<u16>,
}

enum NewFile {
    Exists,
    NotAFile(&'static str),
    Io(std::io::Error),
}

/// Creates `path` as a new file, never following a symbolic link (O_EXCL), or opens the
/// character device already there (/dev/full in the tests) without waiting.
fn open_new(path: &Path) -> Result<File, NewFile> {
    use std::os::unix::fs::{FileTypeExt, OpenOptionsExt};
    match File::options().write(true).create_new(true).open(path) {
        Ok(f) => return Ok(f),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        // `DIR/`: a directory named as a file
        Err(e) if e.raw_os_error() == Some(libc::EISDIR) => return Err(NewFile::NotAFile("directory")),
        Err(e) => return Err(NewFile::Io(e)),
    }
    let ft = std::fs::symlink_metadata(path).map_err(NewFile::Io)?.file_type();
    if ft.is_file() {
        return Err(NewFile::Exists);
    }
    if !ft.is_char_device() {
        return Err(NewFile::NotAFile(runtime::files::file_kind(&ft)));
    }
    let f = File::options().write(true).custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK | libc::O_NOCTTY).open(path).map_err(NewFile::Io)?;
    // what was opened is what was looked at
    match f.metadata().map_err(NewFile::Io)?.file_type() {
        t if t.is_char_device() => Ok(f),
        t => Err(NewFile::NotAFile(runtime::files::file_kind(&t))),
    }
}

/// An open recording.
pub struct RecordingFile {
    path: PathBuf,
    writer: Writer<BufWriter<File>>,
    state: Channels,
    torque: Channels,
    sequence: u32,
    flush_every_ns: u64,
    last_flush_ns: u64,
    /// Messages written (JSON channels), states and torques.
    pub written: (u64, u64),
}

/// What goes into a new recording.
pub struct RecordingSpec<'a> {
    /// Service names: the topics.
    pub state_topic: &'a str,
    pub torque_topic: &'a str,
    /// Also write the raw payload channels.
    pub raw: bool,
    /// The metadata record's entries (besides `format_version` and `contract_version`).
    pub metadata: BTreeMap<String, String>,
    /// Longest time between two flushes (closed chunks), ns.
    pub flush_every_ns: u64,
}

impl RecordingFile {
    /// Creates `path` (refused when it exists as a regular file), writes the header, schemas,
    /// channels and the metadata record, and flushes them.
    pub fn create(path: &Path, spec: &RecordingSpec, now_ns: u64) -> Result<RecordingFile, WriteError> {
        let io = |detail: String| WriteError::Io { path: path.to_path_buf(), detail };
        let file = open_new(path).map_err(|e| match e {
            NewFile::Exists => WriteError::Exists(path.to_path_buf()),
            NewFile::NotAFile(kind) => WriteError::NotAFile(path.to_path_buf(), kind),
            NewFile::Io(e) => io(e.to_string()),
        })?;
        let options = WriteOptions::new().compression(None).chunk_size(Some(64 * 1024)).profile("").library(format!("labmate-recorder {}", env!("CARGO_PKG_VERSION")));
        let mut writer = options.create(BufWriter::new(file)).map_err(|e| io(mcap_detail(&e)))?;
        let mut channel = |topic: &str, schema_name: &str, schema: String| -> Result<Channels, mcap::McapError> {
            let schema_id = writer.add_schema(schema_name, "jsonschema", schema.as_bytes())?;
            let json = writer.add_channel(schema_id, topic, "json", &BTreeMap::new())?;
            let raw = match spec.raw {
                true => Some(writer.add_channel(0, &format!("{topic}{RAW_SUFFIX}"), RAW_ENCODING, &BTreeMap::new())?),
                false => None,
            };
            Ok(Channels { json, raw })
        };
        let state = channel(spec.state_topic, STATE_SCHEMA, state_schema()).map_err(|e| io(mcap_detail(&e)))?;
        let torque = channel(spec.torque_topic, TORQUE_SCHEMA, torque_schema()).map_err(|e| io(mcap_detail(&e)))?;
        let mut metadata = spec.metadata.clone();
        metadata.insert("format_version".into(), FORMAT_VERSION.to_string());
        metadata.insert("contract_version".into(), CONTRACT_VERSION.to_string());
        writer.write_metadata(&Metadata { name: METADATA_NAME.into(), metadata }).map_err(|e| io(mcap_detail(&e)))?;
        writer.flush().map_err(|e| io(mcap_detail(&e)))?;
        Ok(RecordingFile { path: path.to_path_buf(), writer, state, torque, sequence: 0, flush_every_ns: spec.flush_every_ns, last_flush_ns: now_ns, written: (0, 0) })
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn io(&self, e: mcap::McapError) -> WriteError {
        WriteError::Io { path: self.path.clone(), detail: mcap_detail(&e) }
    }

    fn put(&mut self, channel: u16, log_time: u64, publish_time: u64, data: &[u8]) -> Result<(), WriteError> {
        let header = mcap::records::MessageHeader { channel_id: channel, sequence: self.sequence, log_time, publish_time };
        self.writer.write_to_known_channel(&header, data).map_err(|e| self.io(e))
    }

    /// One state sample, received at `log_time`.
    pub fn write_state(&mut self, s: &StateSample, log_time: u64) -> Result<(), WriteError> {
        self.sequence = self.sequence.wrapping_add(1);
        let ch = self.state;
        self.put(ch.json, log_time, s.send_mono_ns, &state_json(s))?;
        if let Some(raw) = ch.raw {
            self.put(raw, log_time, s.send_mono_ns, state_raw(s))?;
        }
        self.written.0 += 1;
        Ok(())
    }

    /// One torque sample, received at `log_time`.
    pub fn write_torque(&mut self, t: &TorqueSample, log_time: u64) -> Result<(), WriteError> {
        self.sequence = self.sequence.wrapping_add(1);
        let ch = self.torque;
        self.put(ch.json, log_time, t.send_mono_ns, &torque_json(t))?;
        if let Some(raw) = ch.raw {
            self.put(raw, log_time, t.send_mono_ns, torque_raw(t))?;
        }
        self.written.1 += 1;
        Ok(())
    }

    /// Closes the open chunk and flushes the file when the flush interval has passed.
    pub fn flush_if_due(&mut self, now_ns: u64) -> Result<(), WriteError> {
        if now_ns.saturating_sub(self.last_flush_ns) >= self.flush_every_ns {
            self.last_flush_ns = now_ns;
            self.writer.flush().map_err(|e| self.io(e))?;
        }
        Ok(())
    }

    /// Writes the summary, footer and end magic, and syncs the file.
    pub fn finish(mut self) -> Result<(), WriteError> {
        self.writer.finish().map_err(|e| self.io(e))?;
        let path = self.path;
        let io = |detail: String| WriteError::Io { path: path.clone(), detail };
        let file = self.writer.into_inner().into_inner().map_err(|e| io(e.error().to_string()))?;
        // a character device (EINVAL) has nothing to sync
        match file.sync_all() {
            Err(e) if e.raw_os_error() != Some(libc::EINVAL) => Err(io(e.to_string())),
            _ => Ok(()),
        }
    }
}

/// A sample with its two MCAP times.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stamped<T> {
    /// The recorder's receive time (MCAP `log_time`).
    pub log_time: u64,
    pub sample: T,
}

/// A recording read back: the metadata record and both streams in file order.
#[derive(Debug, Clone, Default)]
pub struct Recording {
    pub metadata: BTreeMap<String, String>,
    pub states: Vec<Stamped<StateSample>>,
    pub torques: Vec<Stamped<TorqueSample>>,
    /// Why reading stopped before a footer (a recorder killed or out of disk), if it did.
    pub truncated: Option<String>,
    /// Bytes after the end magic of a finished file (not part of the recording: appended
    /// data, or the file was extended), ignored.
    pub trailing_bytes: u64,
}

/// Why a recording cannot be read: always names the file.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The file cannot be read as a recording: missing, not a regular file, too large.
    #[error(transparent)]
    Input(#[from] runtime::files::InputError),
    #[error("{0}: {1}")]
    Io(PathBuf, std::io::Error),
    #[error("{0}: not an MCAP file (no MCAP magic at its start)")]
    NotMcap(PathBuf),
    #[error("{path}: channel {topic:?} has schema {schema:?} (encoding {encoding:?}), not one of this build's ({STATE_SCHEMA}, {TORQUE_SCHEMA})")]
    UnknownSchema { path: PathBuf, topic: String, schema: String, encoding: String },
    #[error("{path}: {what} is {found}, this build reads {expected}")]
    Version { path: PathBuf, what: &'static str, found: String, expected: String },
    #[error("{0}: {1}")]
    Message(PathBuf, crate::format::DecodeError),
    /// The second field says why reading stopped early, when it did (a damaged chunk before
    /// the metadata), or is empty.
    #[error("{0}: no {METADATA_NAME} metadata record (not written by the labmate recorder?){note}", note = damaged_note(.1))]
    NoMetadata(PathBuf, String),
    #[error("{0}: chunks compressed with {1:?}; this build reads uncompressed recordings (as the recorder writes them)")]
    Compressed(PathBuf, String),
    /// A record the MCAP reader cannot take apart (a length that overruns its record).
    #[error("{0}: a damaged record: {1}")]
    Damaged(PathBuf, String),
}

#[derive(Clone, Copy, PartialEq)]
enum Kind {
    State,
    Torque,
    Raw,
}

struct Reader<'p> {
    path: &'p Path,
    /// Reading the records of a chunk.
    in_chunk: bool,
    schemas: BTreeMap<u16, String>,
    channels: BTreeMap<u16, Kind>,
    out: Recording,
}

impl Reader<'_> {
    fn record(&mut self, record: mcap::records::Record) -> Result<bool, ReadError> {
        use mcap::records::Record;
        match record {
            Record::Schema { header, .. } => {
                self.schemas.insert(header.id, header.name);
            }
            Record::Channel(c) => {
                let schema = self.schemas.get(&c.schema_id).cloned().unwrap_or_default();
                let kind = match (schema.as_str(), c.message_encoding.as_str()) {
                    (STATE_SCHEMA, "json") => Kind::State,
                    (TORQUE_SCHEMA, "json") => Kind::Torque,
                    ("", RAW_ENCODING) => Kind::Raw,
                    _ => return Err(ReadError::UnknownSchema { path: self.path.into(), topic: c.topic, schema, encoding: c.message_encoding }),
                };
                self.channels.insert(c.id, kind);
            }
            Record::Message { header, data } => {
                let bad = |e| ReadError::Message(self.path.into(), e);
                match self.channels.get(&header.channel_id) {
                    Some(Kind::State) => {
                        let sample = decode_state(&data).map_err(bad)?;
                        check_contract(self.path, sample.contract_version)?;
                        self.out.states.push(Stamped { log_time: header.log_time, sample });
                    }
                    Some(Kind::Torque) => {
                        let sample = decode_torque(&data).map_err(bad)?;
                        check_contract(self.path, sample.contract_version)?;
                        self.out.torques.push(Stamped { log_time: header.log_time, sample });
                    }
                    Some(Kind::Raw) => {}
                    None => return Err(ReadError::UnknownSchema { path: self.path.into(), topic: format!("(channel id {})", header.channel_id), schema: String::new(), encoding: String::new() }),
                }
            }
            Record::Metadata(m) if m.name == METADATA_NAME => {
                // before any message: a recording of another version is refused as such
                check_versions(self.path, &m.metadata)?;
                self.out.metadata = m.metadata;
            }
            Record::Chunk { .. } if self.in_chunk => {
                // MCAP has no chunks inside chunks; the recorder never writes one
                self.out.truncated = Some("a chunk inside a chunk (damaged); read up to the chunk before it".into());
                return Ok(false);
            }
            Record::Chunk { header, data } => {
                // the chunk's CRC before any of its records is used: mcap checks it only after
                // yielding them all
                if header.compression.is_empty() && header.uncompressed_crc != 0 && crc32fast::hash(&data) != header.uncompressed_crc {
                    self.out.truncated = Some("a chunk whose CRC does not match its contents (damaged); read up to the chunk before it".into());
                    return Ok(false);
                }
                let compressed = |e: mcap::McapError| match e {
                    mcap::McapError::UnsupportedCompression(c) => ReadError::Compressed(self.path.into(), c),
                    e => ReadError::Io(self.path.into(), std::io::Error::other(e)),
                };
                let chunk = mcap::read::ChunkReader::new(header, &data).map_err(compressed)?;
                for r in chunk {
                    match r {
                        Ok(r) => {
                            self.in_chunk = true;
                            let go_on = self.record(r);
                            self.in_chunk = false;
                            if !go_on? {
                                return Ok(false);
                            }
                        }
                        Err(mcap::McapError::UnsupportedCompression(c)) => return Err(ReadError::Compressed(self.path.into(), c)),
                        Err(e) => {
                            self.out.truncated = Some(format!("a damaged chunk: {e}"));
                            return Ok(false);
                        }
                    }
                }
            }
            Record::Footer(_) => return Ok(false),
            _ => {}
        }
        Ok(true)
    }
}

/// "; reading stopped early at <why>" for an error that a damaged file may explain (`truncated`
/// is [`Recording::truncated`]'s reason), else "".
pub fn damaged_note(truncated: &str) -> String {
    match truncated {
        "" => String::new(),
        why => format!("; reading stopped early at {why}"),
    }
}

fn check_versions(path: &Path, metadata: &BTreeMap<String, String>) -> Result<(), ReadError> {
    match metadata.get("format_version").map(String::as_str) {
        None => return Err(ReadError::NoMetadata(path.into(), String::new())),
        Some(v) if v == FORMAT_VERSION.to_string() => {}
        Some(v) => return Err(ReadError::Version { path: path.into(), what: "format_version", found: v.into(), expected: FORMAT_VERSION.to_string() }),
    }
    match metadata.get("contract_version") {
        Some(v) if *v != CONTRACT_VERSION.to_string() => Err(ReadError::Version { path: path.into(), what: "contract_version", found: v.clone(), expected: CONTRACT_VERSION.to_string() }),
        _ => Ok(()),
    }
}

fn check_contract(path: &Path, found: u32) -> Result<(), ReadError> {
    if found != CONTRACT_VERSION {
        return Err(ReadError::Version { path: path.into(), what: "a sample's contract_version", found: found.to_string(), expected: CONTRACT_VERSION.to_string() });
    }
    Ok(())
}

impl Recording {
    /// Reads a recording linearly: a file cut short (recorder killed, disk full) gives every
    /// message up to its last complete chunk and says so in [`Recording::truncated`].
    pub fn read(path: &Path) -> Result<Recording, ReadError> {
        let bytes = runtime::files::read_bounded_bytes("recording", path, runtime::files::MAX_RECORDING_BYTES)?;
        if !bytes.starts_with(mcap::MAGIC) {
            return Err(ReadError::NotMcap(path.into()));
        }
        let mut reader = Reader { path, in_chunk: false, schemas: BTreeMap::new(), channels: BTreeMap::new(), out: Recording::default() };
        let mut footer = false;
        // mcap 0.26 panics on some damaged records (a length that wraps, an attachment cut
        // short); that is a damaged file, not a failure of this program
        let parsed = quietly_catching_panics(|| -> Result<(), ReadError> {
            let records = mcap::read::LinearReader::new_with_options(&bytes, mcap::read::Options::IgnoreEndMagic.into()).map_err(|e| ReadError::Io(path.into(), std::io::Error::other(e)))?;
            for r in records {
                match r {
                    Ok(r) => {
                        let is_footer = matches!(r, mcap::records::Record::Footer(_));
                        if !reader.record(r)? {
                            footer = is_footer;
                            break;
                        }
                    }
                    Err(e) => {
                        reader.out.truncated = Some(format!("cut short after the last complete record: {e}"));
                        break;
                    }
                }
            }
            Ok(())
        });
        match parsed {
            Ok(result) => result?,
            Err(why) => return Err(ReadError::Damaged(path.into(), format!("the MCAP reader gave up on it ({why})"))),
        }
        if footer && !bytes.ends_with(mcap::MAGIC) {
            // the end magic follows the footer: the last one in the file is the recording's end
            let end = bytes.windows(mcap::MAGIC.len()).rposition(|w| w == mcap::MAGIC).map_or(bytes.len(), |p| p + mcap::MAGIC.len());
            reader.out.trailing_bytes = (bytes.len() - end) as u64;
        }
        if !footer && reader.out.truncated.is_none() {
            reader.out.truncated = Some("no footer (the recorder did not finish the file)".into());
        }
        let out = reader.out;
        if out.metadata.is_empty() {
            return Err(ReadError::NoMetadata(path.into(), out.truncated.unwrap_or_default()));
        }
        Ok(out)
    }
}

/// Runs `f`, turning a panic into its message, without the panic hook's report on stderr
/// (the caller reports it as an error). The hook is global: while `f` runs, another thread's
/// panic is not reported either (its unwinding is unchanged).
fn quietly_catching_panics<R>(f: impl FnOnce() -> R) -> Result<R, String> {
    // one swap at a time: two readers interleaving take/set would leave the silent hook in
    static SWAP: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one = SWAP.lock().unwrap_or_else(|p| p.into_inner());
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    std::panic::set_hook(hook);
    r.map_err(|p| p.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| p.downcast_ref::<String>().cloned()).unwrap_or_else(|| "a panic".into()))
}

#[cfg(test)]
mod damaged_files {
    use super::*;

    /// A finished recording of `n` states, one chunk per state (flushed after each).
    fn recording(path: &Path, n: u64) -> Vec<u8> {
        let spec = RecordingSpec { state_topic: "s", torque_topic: "t", raw: false, metadata: BTreeMap::new(), flush_every_ns: 1 };
        let mut f = RecordingFile::create(path, &spec, 0).unwrap();
        for k in 0..n {
            f.write_state(&StateSample::new(7, k, k as f64 * 0.1, [k as f64, 0.0, 0.0, 0.0, 0.0], 0), k + 1).unwrap();
            f.flush_if_due(u64::MAX / 2 + k).unwrap();
        }
        f.finish().unwrap();
        std::fs::read(path).unwrap()
    }

    /// (offset, opcode, body length) of the top-level records.
    fn records(b: &[u8]) -> Vec<(usize, u8, usize)> {
        let mut out = Vec::new();
        let mut off = 8;
        while off + 9 <= b.len() {
            let len = u64::from_le_bytes(b[off + 1..off + 9].try_into().unwrap()) as usize;
            out.push((off, b[off], len));
            off += 9 + len;
        }
        out
    }

    fn record(op: u8, body: &[u8]) -> Vec<u8> {
        let mut r = vec![op];
        r.extend_from_slice(&(body.len() as u64).to_le_bytes());
        r.extend_from_slice(body);
        r
    }

    /// An uncompressed chunk record around `inner` records, with a correct CRC.
    fn chunk(inner: &[u8]) -> Vec<u8> {
        let mut body = Vec::new();
        body.extend_from_slice(&0u64.to_le_bytes());
        body.extend_from_slice(&0u64.to_le_bytes());
        body.extend_from_slice(&(inner.len() as u64).to_le_bytes());
        body.extend_from_slice(&crc32fast::hash(inner).to_le_bytes());
        body.extend_from_slice(&0u32.to_le_bytes()); // compression ""
        body.extend_from_slice(&(inner.len() as u64).to_le_bytes());
        body.extend_from_slice(inner);
        record(0x06, &body)
    }

    const CHUNK: u8 = 0x06;

    /// The file with `insert` placed before the first chunk.
    fn with_before_first_chunk(good: &[u8], insert: &[u8]) -> Vec<u8> {
        let first = records(good).into_iter().find(|r| r.1 == CHUNK).unwrap().0;
        [&good[..first], insert, &good[first..]].concat()
    }

    fn scratch(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("recorder-damaged-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn read_bytes(dir: &Path, name: &str, bytes: &[u8]) -> Result<Recording, ReadError> {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        Recording::read(&p)
    }

    #[test]
    fn records_that_crash_the_mcap_reader_are_a_damaged_file() {
        let d = scratch("crash");
        let good = recording(&d.join("good.mcap"), 5);
        assert_eq!(Recording::read(&d.join("good.mcap")).unwrap().states.len(), 5);
        // a record inside a chunk whose length wraps around u64
        let mut wrap = vec![0x05u8];
        wrap.extend_from_slice(&(u64::MAX - 8).to_le_bytes());
        let e = read_bytes(&d, "wrap.mcap", &with_before_first_chunk(&good, &chunk(&wrap))).unwrap_err();
        assert!(matches!(e, ReadError::Damaged(..)), "{e}");
        assert!(e.to_string().contains("wrap.mcap") && e.to_string().contains("damaged record"), "{e}");
        // an attachment cut short after its data length (no data, no CRC)
        let mut att = Vec::new();
        att.extend_from_slice(&0u64.to_le_bytes());
        att.extend_from_slice(&0u64.to_le_bytes());
        for s in ["a", "b"] {
            att.extend_from_slice(&(s.len() as u32).to_le_bytes());
            att.extend_from_slice(s.as_bytes());
        }
        att.extend_from_slice(&0u64.to_le_bytes());
        let e = read_bytes(&d, "att.mcap", &with_before_first_chunk(&good, &record(0x09, &att))).unwrap_err();
        assert!(matches!(e, ReadError::Damaged(..)), "{e}");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn bytes_after_a_finished_files_end_are_counted_not_read() {
        let d = scratch("trail");
        let good = recording(&d.join("good.mcap"), 4);
        let whole = Recording::read(&d.join("good.mcap")).unwrap();
        assert_eq!((whole.states.len(), whole.trailing_bytes, whole.truncated.is_none()), (4, 0, true));
        let r = read_bytes(&d, "zeros.mcap", &[good.as_slice(), &[0u8; 4096]].concat()).unwrap();
        assert_eq!((r.states.len(), r.trailing_bytes, r.truncated.is_none()), (4, 4096, true));
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn nested_chunks_stop_the_read_without_recursing() {
        let d = scratch("nest");
        let good = recording(&d.join("good.mcap"), 3);
        // 5000 chunks inside each other: the reader used to recurse once per level (a stack
        // overflow near 6000, and memory quadratic in the depth)
        let mut inner = Vec::new();
        for _ in 0..5000 {
            inner = chunk(&inner);
        }
        let t0 = std::time::Instant::now();
        const DATA_END: u8 = 0x0F;
        let end = records(&good).into_iter().find(|r| r.1 == DATA_END).unwrap().0;
        let r = read_bytes(&d, "nest.mcap", &[&good[..end], inner.as_slice(), &good[end..]].concat()).unwrap();
        assert!(t0.elapsed() < std::time::Duration::from_secs(1), "{:?}", t0.elapsed());
        assert_eq!(r.states.len(), 3);
        assert!(r.truncated.as_deref().is_some_and(|t| t.contains("chunk inside a chunk")), "{:?}", r.truncated);
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_chunk_whose_crc_fails_is_not_used() {
        let d = scratch("crc");
        let mut bytes = recording(&d.join("good.mcap"), 6);
        // one byte inside the third chunk's message data, the CRC left as written
        let third = records(&bytes).into_iter().filter(|r| r.1 == CHUNK).nth(2).unwrap();
        let last_byte = third.0 + 9 + third.2 - 1;
        bytes[last_byte] ^= 0x01;
        let r = read_bytes(&d, "crc.mcap", &bytes).unwrap();
        assert!(r.states.len() < 6, "the damaged chunk and those after it are not read");
        for (i, s) in r.states.iter().enumerate() {
            assert_eq!((s.sample.seq, s.sample.z[0]), (i as u64, i as f64), "states before the damage, as written");
        }
        assert!(r.truncated.as_deref().is_some_and(|t| t.contains("CRC")), "{:?}", r.truncated);
        // the first chunk damaged: reading stops before the metadata, and the error says why
        let mut bytes = recording(&d.join("good2.mcap"), 6);
        let first = records(&bytes).into_iter().find(|r| r.1 == CHUNK).unwrap();
        bytes[first.0 + 9 + first.2 - 1] ^= 0x01;
        let e = read_bytes(&d, "crc-first.mcap", &bytes).unwrap_err();
        assert!(matches!(e, ReadError::NoMetadata(..)) && e.to_string().contains("CRC"), "{e}");
        let _ = std::fs::remove_dir_all(&d);
    }
}
