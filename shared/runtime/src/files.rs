//! The files a run reads and writes, made safe against what a user, a full disk or a second
//! process can put in their way.
//!
//! * **Inputs** ([`read_bounded`], [`read_head_and_tail`]) are opened without blocking
//!   (`O_NONBLOCK`: a FIFO or a device is refused at once instead of waiting for a writer for
//!   ever), must be regular files, and are read up to a documented cap, so `/dev/zero` or a
//!   48 MB file cannot take gigabytes of memory.
//! * **Output directories** are claimed with [`OutDir::claim`] before anything in them is
//!   created, opened for writing or truncated: an exclusive `flock` on `<dir>/.<role>.lock`,
//!   held for the process's life (the kernel drops it when the process dies, `kill -9`
//!   included). A second process on the same directory, of the same role or another, is
//!   refused, so it cannot damage the live run's records; so is a directory holding an ended
//!   run of another role (its lock file stays), whose files a run of this role would replace
//!   or mix with its own. A refused claim removes a lock file it made, and a claim only counts
//!   once the file it locked is still the one at the path.
//! * **Record files** ([`RowFile`]) take one whole row per `write(2)`; when a write fails
//!   (full disk: a partial write, then `ENOSPC`) the file is cut back to its last whole row and
//!   the error names the file and the row, so a row on disk is whole or absent.
//! * **Whole-file replacements** ([`write_atomic`]) write a temporary file and rename it; a
//!   failed write removes the temporary file.

use std::fs::File;
use std::io::{self, Read, Seek, SeekFrom, Write};
use std::os::unix::fs::{FileTypeExt, MetadataExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

/// Largest `--config` file accepted, bytes (the paper's scenario written out is 2 KB).
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;
/// Largest `--table` file accepted, bytes (the default 32-entry table is about 60 KB).
pub const MAX_TABLE_BYTES: u64 = 16 << 20;
/// Largest recording `controller replay` reads (it reads the whole file into memory; a day of
/// the paper's 10 Hz loop is about 0.83 GB: a lockstep rehearsal of 201 periods records 193 KB).
pub const MAX_RECORDING_BYTES: u64 = 4 << 30;
/// How much of the end of a `--resume-from` file is read to find its last whole row, bytes.
pub const RESUME_TAIL_BYTES: u64 = 64 << 10;

/// Why an input file was refused or could not be read. `option` names the command-line
/// option (or configuration key) the path came from.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    #[error("{option} {path}: {source}")]
    Io {
        option: &'static str,
        path: PathBuf,
        source: io::Error,
    },
    #[error("{option} {path}: is a {kind}, not a regular file")]
    NotRegular {
        option: &'static str,
        path: PathBuf,
        kind: &'static str,
    },
    #[error("{option} {path}: is {size} bytes, more than the {max} bytes accepted")]
    TooLarge {
        option: &'static str,
        path: PathBuf,
        size: u64,
        max: u64,
    },
    #[error("{option} {path}: is not UTF-8 text")]
    NotText { option: &'static str, path: PathBuf },
}

/// What a path that is not a regular file is, for the error that names it.
pub fn file_kind(ft: &std::fs::FileType) -> &'static str {
    if ft.is_dir() {
        "directory"
    } else if ft.is_fifo() {
        "FIFO"
    } else if ft.is_char_device() {
        "character device"
    } else if ft.is_block_device() {
        "block device"
    } else if ft.is_socket() {
        "socket"
    } else if ft.is_symlink() {
        "symbolic link"
    } else if ft.is_file() {
        "regular file"
    } else {
        "special file"
    }
}

/// Opens `path` for reading without blocking and checks that it is a regular file; also
/// for files another process grows (a FIFO put in their place must not hang the reader).
pub fn open_regular(option: &'static str, path: &Path) -> Result<(File, u64), InputError> {
    let io = |source| InputError::Io { option, path: path.to_path_buf(), source };
    let file = std::fs::OpenOptions::new().read(true).custom_flags(libc::O_NONBLOCK | libc::O_CLOEXEC).open(path).map_err(io)?;
    let meta = file.metadata().map_err(io)?;
    if !meta.file_type().is_file() {
        return Err(InputError::NotRegular { option, path: path.to_path_buf(), kind: file_kind(&meta.file_type()) });
    }
    Ok((file, meta.len()))
}

/// Reads a whole regular file of at most `max` bytes (a device, FIFO or socket is refused
/// at once, without blocking).
pub fn read_bounded_bytes(option: &'static str, path: &Path, max: u64) -> Result<Vec<u8>, InputError> {
    let (file, size) = open_regular(option, path)?;
    let too_large = |size| InputError::TooLarge { option, path: path.to_path_buf(), size, max };
    if size > max {
        return Err(too_large(size));
    }
    let mut bytes = Vec::with_capacity(size as usize);
    // `take` bounds the read even if the file grows after the size check
    file.take(max + 1).read_to_end(&mut bytes).map_err(|source| InputError::Io { option, path: path.to_path_buf(), source })?;
    if bytes.len() as u64 > max {
        return Err(too_large(bytes.len() as u64));
    }
    Ok(bytes)
}

/// Reads a whole regular file of at most `max` bytes as text.
pub fn read_bounded(option: &'static str, path: &Path, max: u64) -> Result<String, InputError> {
    let bytes = read_bounded_bytes(option, path, max)?;
    String::from_utf8(bytes).map_err(|_| InputError::NotText { option, path: path.to_path_buf() })
}

/// The first line and the last `tail` bytes of a regular file of any size (the tail starts
/// at a line boundary unless it is the whole file): enough to check a CSV's header and find
/// its last whole row without reading the rest.
pub fn read_head_and_tail(option: &'static str, path: &Path, tail: u64) -> Result<(String, String), InputError> {
    let (mut file, size) = open_regular(option, path)?;
    let io = |source| InputError::Io { option, path: path.to_path_buf(), source };
    let mut head = Vec::new();
    (&mut file).take(4096).read_to_end(&mut head).map_err(io)?;
    let head_end = head.iter().position(|b| *b == b'\n').map_or(head.len(), |i| i + 1);
    head.truncate(head_end);
    let start = size.saturating_sub(tail).max(head_end as u64);
    file.seek(SeekFrom::Start(start)).map_err(io)?;
    let mut rest = Vec::new();
    file.take(tail).read_to_end(&mut rest).map_err(io)?;
    if start > head_end as u64 {
        // drop the first, probably partial, line of the tail
        let cut = rest.iter().position(|b| *b == b'\n').map_or(rest.len(), |i| i + 1);
        rest.drain(..cut);
    }
    let text = |b: Vec<u8>| String::from_utf8(b).map_err(|_| InputError::NotText { option, path: path.to_path_buf() });
    Ok((text(head)?, text(rest)?))
}

/// Reads (bounded, see [`read_bounded`]) and validates a configuration file (`--config`).
pub fn load_config(path: &Path) -> Result<shared::config::Config, shared::config::ConfigError> {
    // bounded and non-blocking: /dev/zero, a FIFO or a 48 MB file is refused at once
    let text = read_bounded("--config", path, MAX_CONFIG_BYTES).map_err(|e| shared::config::ConfigError::new("--config", e.to_string()))?;
    shared::config::Config::from_toml(&text)
}

/// Why an output directory or file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("{option} {path}: {source}")]
    Io {
        option: &'static str,
        path: PathBuf,
        source: io::Error,
    },
    #[error("{option} {path}: in use by a live {role} (pid {pid}); stop it or choose another {option}")]
    InUse {
        option: &'static str,
        path: PathBuf,
        role: String,
        pid: String,
    },
    #[error("{option} {path}: is a {kind}, not a regular file")]
    NotRegular { option: &'static str, path: PathBuf, kind: &'static str },
    #[error("{option} {path}: has {links} hard links (it is another file too); not written")]
    HardLinked { option: &'static str, path: PathBuf, links: u64 },
    #[error("{option} {path}: is a {kind}, not a folder; nothing is written through it")]
    NotDirectory { option: &'static str, path: PathBuf, kind: &'static str },
    #[error("{option} {path}: {why}; it is not replaced (choose another name, or remove it)")]
    NotReplaceable { option: &'static str, path: PathBuf, why: String },
    #[error("{option} {path}: holds an earlier {role} run (its .{role}.lock): its files would be replaced or mixed with this one's; choose another {option}, or move that run away")]
    EarlierRun { option: &'static str, path: PathBuf, role: &'static str },
}

impl OutputError {
    /// What is at the path is not this run's to write (a live run's, a link, another file's
    /// hard link, not a file or folder): bad input, exit 2, where an I/O failure is 1.
    pub fn is_refusal(&self) -> bool {
        !matches!(self, OutputError::Io { .. })
    }
}

/// Refuses an existing `path` that an output file must not be written through (see
/// [`create_regular`]), without touching it: for a run that writes some outputs only at its
/// end, so that they are refused before its work, not after.
pub fn check_output_file(option: &'static str, path: &Path) -> Result<(), OutputError> {
    match std::fs::symlink_metadata(path) {
        Ok(meta) => of_its_own(option, path, &meta),
        Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(()),
        Err(source) => Err(OutputError::Io { option, path: path.to_path_buf(), source }),
    }
}

/// A single output file replaces only an earlier output of its own kind (`is_ours`, given its
/// text): an existing file of anything else (a recording, a configuration, another tool's
/// output, a link, a FIFO) is refused before any work starts, so nothing already written is
/// lost.
pub fn check_replaceable(option: &'static str, path: &Path, what: &str, is_ours: impl Fn(&str) -> bool) -> Result<(), OutputError> {
    let refuse = |why: String| OutputError::NotReplaceable { option, path: path.to_path_buf(), why };
    let md = match std::fs::symlink_metadata(path) {
        Ok(md) => md,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(refuse(e.to_string())),
    };
    if !md.file_type().is_file() {
        return Err(refuse(format!("is a {}", file_kind(&md.file_type()))));
    }
    let text = read_bounded(option, path, MAX_TABLE_BYTES).map_err(|e| refuse(format!("exists and cannot be checked ({e})")))?;
    match is_ours(&text) {
        true => Ok(()),
        false => Err(refuse(format!("exists and is not an earlier {what}"))),
    }
}

/// Refuses `dir` when a live run (any role) holds it: for a tool that writes a file or two
/// into a folder without claiming it (`bench --out`, the folder of `replay --out` or `table
/// --out`), whose file the live run could replace or which could replace the run's. A folder
/// that does not exist, or whose locks cannot be probed, is not refused here (the write
/// reports what is wrong with it).
pub fn refuse_live_run(option: &'static str, dir: &Path) -> Result<(), OutputError> {
    match live_other_role(dir, None) {
        Ok(Some((role, pid))) => Err(OutputError::InUse { option, path: dir.to_path_buf(), role, pid }),
        _ => Ok(()),
    }
}

/// The folder `parent/name` of a run's outputs, made if absent; an existing entry there that is
/// not a folder (a symbolic link to one elsewhere included) is refused, so that nothing is
/// written outside the run's `--out`.
pub fn output_subdir(option: &'static str, parent: &Path, name: &str) -> Result<PathBuf, OutputError> {
    let path = parent.join(name);
    let io = |source| OutputError::Io { option, path: path.clone(), source };
    let existing = |meta: std::fs::Metadata| match meta.is_dir() {
        true => Ok(path.clone()),
        false => Err(OutputError::NotDirectory { option, path: path.clone(), kind: file_kind(&meta.file_type()) }),
    };
    match std::fs::symlink_metadata(&path) {
        Ok(meta) => return existing(meta),
        Err(e) if e.kind() == io::ErrorKind::NotFound => {}
        Err(e) => return Err(io(e)),
    }
    match std::fs::create_dir(&path) {
        Ok(()) => Ok(path),
        // made meanwhile: looked at again
        Err(e) if e.kind() == io::ErrorKind::AlreadyExists => std::fs::symlink_metadata(&path).map_err(io).and_then(existing),
        Err(e) => Err(io(e)),
    }
}

/// An output directory claimed by this process (see the module docs). Dropping it, or the
/// process ending in any way, releases the claim.
#[derive(Debug)]
pub struct OutDir {
    path: PathBuf,
    lock: File,
    lock_path: PathBuf,
    /// This claim made the lock file (it was not there from an earlier run), and the folder.
    created: bool,
    made_dir: bool,
}

impl OutDir {
    /// Creates `dir` if needed and takes its `<role>` lock without waiting. Refused with
    /// [`OutputError::InUse`] while another live process holds it. Nothing else in `dir` is
    /// touched.
    pub fn claim(option: &'static str, dir: &Path, role: Role) -> Result<OutDir, OutputError> {
        let claim = OutDir::claim_unannounced(option, dir, role)?;
        claim.announce();
        Ok(claim)
    }

    /// [`OutDir::claim`] without writing this process's pid into the lock yet (see
    /// [`OutDir::announce`]): for a claimant that may still give the folder up, so that an
    /// earlier run's lock file stays as it was.
    pub fn claim_unannounced(option: &'static str, dir: &Path, role: Role) -> Result<OutDir, OutputError> {
        let io = |source| OutputError::Io { option, path: dir.to_path_buf(), source };
        let made_dir = std::fs::symlink_metadata(dir).is_err();
        std::fs::create_dir_all(dir).map_err(io)?;
        let lock_path = dir.join(role.lock_name());
        let mut created = std::fs::symlink_metadata(&lock_path).is_err();
        // errors about the lock itself name the lock file, not only the folder
        let lock_io = |source| OutputError::Io { option, path: lock_path.clone(), source };
        let mut lock = open_lock(&lock_path, true).map_err(|e| unopenable(option, &lock_path, e))?;
        let mut attempts = 1;
        loop {
            of_its_own(option, &lock_path, &lock.metadata().map_err(lock_io)?)?;
            if !try_flock(&lock, true).map_err(io)? {
                return Err(OutputError::InUse { option, path: dir.to_path_buf(), role: role.name().into(), pid: holder(&lock) });
            }
            // A refused claimant removes the lock file it made while holding it; one that
            // opened that file just before and locks it just after would hold a file that is no
            // longer in the folder. Held and still the folder's: ours.
            if still_at(&lock, &lock_path) {
                break;
            }
            if attempts == 3 {
                let source = io::Error::new(io::ErrorKind::WouldBlock, format!("{} keeps being replaced", lock_path.display()));
                return Err(OutputError::Io { option, path: dir.to_path_buf(), source });
            }
            attempts += 1;
            created = std::fs::symlink_metadata(&lock_path).is_err();
            lock = open_lock(&lock_path, true).map_err(|e| unopenable(option, &lock_path, e))?;
        }
        // A live process of another role in the same directory would write its summary.json
        // (and figures) over ours, or we over its: one live role per directory.
        let refusal = match live_other_role(dir, Some(role)) {
            // an ended run of another role: its summary.json (or trajectory.csv) would be
            // replaced by ours, or left mixed with ours; one role's runs per folder
            Ok(None) => earlier_other_role(dir, role).map(|other| OutputError::EarlierRun { option, path: dir.to_path_buf(), role: other }),
            Ok(Some((other, pid))) => Some(OutputError::InUse { option, path: dir.to_path_buf(), role: other, pid }),
            // not known to be free: refused, not taken blind
            Err(source) => Some(io(source)),
        };
        let claim = OutDir { path: dir.to_path_buf(), lock, lock_path, created, made_dir };
        if let Some(refusal) = refusal {
            // refused: nothing of ours stays in the live run's folder (a lock file left there
            // would make it look like a run of this role, e.g. to --keep-runs)
            claim.abandon();
            return Err(refusal);
        }
        Ok(claim)
    }

    /// Says who holds the folder: writes this process's pid into the lock (for the message a
    /// refused claimant prints; until then it names the holder "unknown").
    pub fn announce(&self) {
        let mut lock = &self.lock;
        let _ = lock.set_len(0).and_then(|_| lock.write_all(format!("{}\n", std::process::id()).as_bytes()));
    }

    /// Gives the claim up before the run has written anything (it was refused after the
    /// claim, e.g. for an earlier run in the folder): a lock file this claim made goes too, and
    /// the folder when this claim made it and it is empty, so the refused run leaves things
    /// as it found them.
    pub fn abandon(self) {
        if self.created {
            // removed while still held; a claimant that opened it meanwhile sees that it is no
            // longer the folder's lock (`still_at`) and tries again
            let _ = std::fs::remove_file(&self.lock_path);
        }
        if self.made_dir {
            let _ = std::fs::remove_dir(&self.path);
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn join(&self, name: &str) -> PathBuf {
        self.path.join(name)
    }
}

/// Whether `a` and `b` name one existing file (links followed, hard links too).
pub fn same_file(a: &Path, b: &Path) -> bool {
    same_inode(std::fs::metadata(a), std::fs::metadata(b))
}

/// Whether `path` still names the file `file` is open on.
fn still_at(file: &File, path: &Path) -> bool {
    same_inode(file.metadata(), std::fs::symlink_metadata(path))
}

fn same_inode(a: std::io::Result<std::fs::Metadata>, b: std::io::Result<std::fs::Metadata>) -> bool {
    matches!((a, b), (Ok(a), Ok(b)) if a.dev() == b.dev() && a.ino() == b.ino())
}

/// The pid written in a held lock file ("unknown" when it has none yet).
fn holder(lock: &File) -> String {
    let mut pid = String::new();
    let _ = lock.take(32).read_to_string(&mut pid);
    let pid = pid.trim();
    if pid.is_empty() { "unknown".into() } else { pid.into() }
}

/// The processes that claim output folders; a role's lock is `<dir>/.<role>.lock`. One list,
/// so a claim can tell this project's locks (which must be probed) from anyone else's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Plant,
    Controller,
    Offline,
    Campaign,
    Rehearse,
}

impl Role {
    pub const ALL: [Role; 5] = [Role::Plant, Role::Controller, Role::Offline, Role::Campaign, Role::Rehearse];

    /// The name in the lock file and in messages.
    pub fn name(self) -> &'static str {
        match self {
            Role::Plant => "plant",
            Role::Controller => "controller",
            Role::Offline => "offline",
            Role::Campaign => "campaign",
            Role::Rehearse => "rehearse",
        }
    }

    /// This role's lock file name, `.<role>.lock`.
    pub(crate) fn lock_name(self) -> String {
        format!(".{}.lock", self.name())
    }
}

impl std::fmt::Display for Role {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The role whose lock file `name` is (`.<role>.lock`).
pub(crate) fn lock_role(name: &std::ffi::OsStr) -> Option<&str> {
    name.to_str()?.strip_prefix('.')?.strip_suffix(".lock").filter(|r| !r.is_empty())
}

/// Opens a lock file without following a link or blocking; `create` for the claimant.
pub(crate) fn open_lock(path: &Path, create: bool) -> io::Result<File> {
    std::fs::OpenOptions::new()
        .read(true)
        .write(create)
        .create(create)
        .truncate(false)
        .mode(0o644)
        .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK | libc::O_CLOEXEC)
        .open(path)
}

/// Takes `file`'s flock without waiting (exclusive, or shared to only probe it): false when a
/// live process holds it. Dropping the file releases it.
pub(crate) fn try_flock(file: &File, exclusive: bool) -> io::Result<bool> {
    use std::os::fd::AsRawFd;
    let mode = if exclusive { libc::LOCK_EX } else { libc::LOCK_SH };
    // SAFETY: flock on a descriptor we own; LOCK_NB never blocks.
    if unsafe { libc::flock(file.as_raw_fd(), mode | libc::LOCK_NB) } == 0 {
        return Ok(true);
    }
    let e = io::Error::last_os_error();
    if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
        Ok(false)
    } else {
        Err(e)
    }
}

/// Another role's lock in `dir` that a live process holds: (role, pid). Probed with a shared
/// lock, so two claimants probing at once do not take each other for live runs. An error when
/// that cannot be told: the folder cannot be listed, or another role's lock file cannot be
/// opened and probed (a symbolic link, an unreadable file).
fn live_other_role(dir: &Path, role: Option<Role>) -> io::Result<Option<(String, String)>> {
    let unprobed = |path: &Path, e: io::Error| io::Error::new(e.kind(), format!("cannot tell whether {} is a live run's lock: {e}", path.display()));
    for entry in std::fs::read_dir(dir).map_err(|e| io::Error::new(e.kind(), format!("cannot list it to look for a live run of another role: {e}")))? {
        let entry = entry?;
        let name = entry.file_name();
        let Some(other) = lock_role(&name).filter(|r| role.is_none_or(|role| *r != role.name())) else { continue };
        let path = entry.path();
        // a lock of one of this project's roles must be probed; another `.x.lock` counts
        // only when it is held
        let known = Role::ALL.iter().any(|r| r.name() == other);
        let f = match open_lock(&path, false) {
            Ok(f) => f,
            Err(e) if known => return Err(unprobed(&path, e)),
            Err(_) => continue,
        };
        match try_flock(&f, false) {
            Ok(false) => return Ok(Some((other.to_string(), holder(&f)))),
            Ok(true) => {}
            Err(e) if known => return Err(unprobed(&path, e)),
            Err(_) => {}
        }
    }
    Ok(None)
}

/// The role of another of this project's roles whose lock (held or not) is in `dir`: a run of
/// that role wrote there.
fn earlier_other_role(dir: &Path, role: Role) -> Option<&'static str> {
    let entries = std::fs::read_dir(dir).ok()?;
    entries.flatten().find_map(|e| {
        let name = e.file_name();
        let other = lock_role(&name)?;
        Role::ALL.iter().find(|r| **r != role && r.name() == other).map(|r| r.name())
    })
}

/// An output (or lock) file must be a regular file of its own: not a FIFO or a device, and
/// without another hard link (e.g. from a `cp -al` backup), through which writing it would
/// damage another file too.
fn of_its_own(option: &'static str, path: &Path, meta: &std::fs::Metadata) -> Result<(), OutputError> {
    if !meta.file_type().is_file() {
        return Err(OutputError::NotRegular { option, path: path.to_path_buf(), kind: file_kind(&meta.file_type()) });
    }
    if meta.nlink() > 1 {
        return Err(OutputError::HardLinked { option, path: path.to_path_buf(), links: meta.nlink() });
    }
    Ok(())
}

/// Why an output could not be opened: what is at `path` when that is the reason (a symbolic
/// link, which `O_NOFOLLOW` refuses, or a FIFO without a reader, which `O_NONBLOCK` does), else
/// the error itself.
fn unopenable(option: &'static str, path: &Path, source: io::Error) -> OutputError {
    match std::fs::symlink_metadata(path) {
        Ok(m) if !m.file_type().is_file() => OutputError::NotRegular { option, path: path.to_path_buf(), kind: file_kind(&m.file_type()) },
        _ => OutputError::Io { option, path: path.to_path_buf(), source },
    }
}

/// Creates (or truncates) a regular output file, refusing FIFOs, devices and symbolic links
/// without blocking on them.
pub fn create_regular(path: &Path) -> Result<File, OutputError> {
    let io = |source| OutputError::Io { option: "--out", path: path.to_path_buf(), source };
    let file = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(false)
        .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK | libc::O_CLOEXEC)
        .open(path)
        .map_err(|e| unopenable("--out", path, e))?;
    of_its_own("--out", path, &file.metadata().map_err(io)?)?;
    file.set_len(0).map_err(io)?;
    Ok(file)
}

/// A failed row write: which file, which row, why; the file holds only whole rows.
#[derive(Debug, thiserror::Error)]
#[error("{}: writing row {row}: {source} (the file keeps its {row} whole rows before it)", path.display())]
pub struct RowWriteError {
    pub path: PathBuf,
    /// Rows before the failed one (the header counts as row 0's predecessor, not a row).
    pub row: u64,
    #[source]
    pub source: io::Error,
}

/// A record file written one whole row at a time (see the module docs). The header is not
/// counted as a row.
#[derive(Debug)]
pub struct RowFile {
    file: File,
    path: PathBuf,
    /// Bytes of whole rows (and the header) on disk.
    len: u64,
    rows: u64,
    failed: bool,
}

impl RowFile {
    /// Creates `path` (see [`create_regular`]) and writes `header` (with its newline).
    pub fn create(path: &Path, header: &str) -> Result<RowFile, OutputError> {
        let file = create_regular(path)?;
        let mut f = RowFile { file, path: path.to_path_buf(), len: 0, rows: 0, failed: false };
        let mut line = Vec::with_capacity(header.len() + 1);
        line.extend_from_slice(header.as_bytes());
        line.push(b'\n');
        f.put(&line).map_err(|e| OutputError::Io { option: "--out", path: path.to_path_buf(), source: e.source })?;
        f.rows = 0;
        Ok(f)
    }

    /// Writes one whole row (`bytes` ends with its newline). After a failure the file is cut
    /// back to its last whole row and every later row is refused with the first error's row.
    pub fn write_row(&mut self, bytes: &[u8]) -> Result<(), RowWriteError> {
        if self.failed {
            return Err(RowWriteError { path: self.path.clone(), row: self.rows, source: io::Error::other("an earlier row could not be written") });
        }
        self.put(bytes)
    }

    fn put(&mut self, bytes: &[u8]) -> Result<(), RowWriteError> {
        match self.file.write_all(bytes) {
            Ok(()) => {
                self.len += bytes.len() as u64;
                self.rows += 1;
                Ok(())
            }
            Err(source) => {
                self.failed = true;
                // a partial row must not stay on disk: cut back to the last whole one
                let _ = self.file.set_len(self.len);
                let _ = self.file.seek(SeekFrom::Start(self.len));
                Err(RowWriteError { path: self.path.clone(), row: self.rows, source })
            }
        }
    }

    /// Rows written so far.
    pub fn rows(&self) -> u64 {
        self.rows
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Where whole rows go: a [`RowFile`], or memory in tests.
pub trait RowWrite {
    fn write_row(&mut self, row: &[u8]) -> io::Result<()>;
}

impl RowWrite for RowFile {
    fn write_row(&mut self, row: &[u8]) -> io::Result<()> {
        RowFile::write_row(self, row).map_err(io::Error::other)
    }
}

impl RowWrite for Vec<u8> {
    fn write_row(&mut self, row: &[u8]) -> io::Result<()> {
        self.extend_from_slice(row);
        Ok(())
    }
}

/// Writes `text` to `path` atomically: a temporary file next to it, then a rename. When the
/// write fails (full disk) the temporary file is removed and `path` keeps its old content.
pub fn write_atomic(path: &Path, text: &str) -> io::Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    let written = create_regular(&tmp)
        .map_err(|e| match e {
            OutputError::Io { source, .. } => source,
            other => io::Error::other(other.to_string()),
        })
        .and_then(|mut f| f.write_all(text.as_bytes()).and_then(|_| f.sync_data()))
        .and_then(|_| std::fs::rename(&tmp, path));
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

/// A whole-file replacement ([`replace_file`]) that failed, naming the file.
#[derive(Debug, thiserror::Error)]
#[error("{}: {source}", path.display())]
pub struct ReplaceError {
    pub path: PathBuf,
    pub source: io::Error,
}

/// [`write_atomic`], with an error that names the file: for summaries, histograms and reports
/// whose writers report the failure as it is.
pub fn replace_file(path: &Path, text: &str) -> Result<(), ReplaceError> {
    write_atomic(path, text).map_err(|source| ReplaceError { path: path.to_path_buf(), source })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(tag: &str) -> testkit::TempDir {
        testkit::TempDir::new(tag)
    }

    #[test]
    fn inputs_must_be_small_regular_files() {
        let d = scratch("in");
        let p = d.join("a.toml");
        std::fs::write(&p, "x = 1\n").unwrap();
        assert_eq!(read_bounded("--config", &p, 100).unwrap(), "x = 1\n");
        let e = read_bounded("--config", &p, 3).unwrap_err().to_string();
        assert!(e.contains("--config") && e.contains("6 bytes"), "{e}");
        let e = read_bounded("--config", Path::new("/dev/zero"), 100).unwrap_err().to_string();
        assert!(e.contains("character device"), "{e}");
        let e = read_bounded("--config", &d, 100).unwrap_err().to_string();
        assert!(e.contains("directory"), "{e}");
        let fifo = d.join("fifo");
        testkit::mkfifo(&fifo);
        let t = std::time::Instant::now();
        let e = read_bounded("--resume-from", &fifo, 100).unwrap_err().to_string();
        assert!(e.contains("FIFO") && t.elapsed().as_secs() < 1, "{e}");
        std::fs::write(&p, [0xff, 0xfe]).unwrap();
        assert!(read_bounded("--config", &p, 100).unwrap_err().to_string().contains("UTF-8"));
    }

    #[test]
    fn head_and_tail_of_a_long_file() {
        let d = scratch("tail");
        let p = d.join("log.csv");
        let mut text = String::from("h1,h2\n");
        for i in 0..10_000 {
            text.push_str(&format!("{i},{}\n", i * 2));
        }
        std::fs::write(&p, &text).unwrap();
        let (head, tail) = read_head_and_tail("--resume-from", &p, 100).unwrap();
        assert_eq!(head, "h1,h2\n");
        assert!(tail.ends_with("9999,19998\n") && tail.len() <= 100, "{tail}");
        assert!(tail.lines().all(|l| l.split(',').count() == 2));
        let (head, tail) = read_head_and_tail("--resume-from", &p, 1 << 30).unwrap();
        assert_eq!(head.len() + tail.len(), text.len());
    }

    #[test]
    fn an_output_directory_has_one_live_owner_of_any_role() {
        let d = scratch("out");
        let a = OutDir::claim("--out", &d, Role::Plant).unwrap();
        let e = OutDir::claim("--out", &d, Role::Plant).unwrap_err().to_string();
        assert!(e.contains("in use by a live plant") && e.contains(&std::process::id().to_string()), "{e}");
        // nor may another role share it while the plant lives (both write summary.json)
        let e = OutDir::claim("--out", &d, Role::Controller).unwrap_err().to_string();
        assert!(e.contains("in use by a live plant"), "{e}");
        assert!(!d.join(".controller.lock").exists(), "the refused claim left its lock file in the live folder");
        drop(a);
        // the ended plant's lock: the folder holds a plant run, which another role would
        // replace or mix with its own; the plant's role runs there again
        let e = OutDir::claim("--out", &d, Role::Controller).unwrap_err();
        assert!(matches!(e, OutputError::EarlierRun { role: "plant", .. }), "{e}");
        assert!(!d.join(".controller.lock").exists(), "the refused claim left its lock file");
        let _p = OutDir::claim("--out", &d, Role::Plant).unwrap();
    }

    #[test]
    fn an_abandoned_claim_removes_only_a_lock_file_it_made() {
        let d = scratch("abandon");
        std::fs::write(d.join("summary.json"), "earlier\n").unwrap();
        OutDir::claim("--out", &d, Role::Rehearse).unwrap().abandon();
        let names = |d: &Path| {
            let mut n: Vec<String> = std::fs::read_dir(d).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
            n.sort();
            n
        };
        assert_eq!(names(&d), ["summary.json"]);
        // the lock of an earlier run of the role was there before: it stays
        drop(OutDir::claim("--out", &d, Role::Rehearse).unwrap());
        OutDir::claim("--out", &d, Role::Rehearse).unwrap().abandon();
        assert_eq!(names(&d), [".rehearse.lock", "summary.json"]);
        assert_eq!(std::fs::read_to_string(d.join("summary.json")).unwrap(), "earlier\n");
    }

    #[test]
    fn claims_racing_with_abandoned_claims_never_give_the_folder_two_owners() {
        use std::sync::atomic::{AtomicU32, AtomicUsize, Ordering::SeqCst};
        let d = scratch("race");
        let holders = AtomicU32::new(0);
        let (claims, most) = (AtomicUsize::new(0), AtomicU32::new(0));
        // every claimant gives its claim up with abandon, which removes the lock file it made:
        // others open that file just before and lock it just after
        std::thread::scope(|s| {
            for _ in 0..3 {
                s.spawn(|| {
                    let t0 = std::time::Instant::now();
                    while t0.elapsed() < std::time::Duration::from_millis(400) {
                        if let Ok(claim) = OutDir::claim("--out", &d, Role::Rehearse) {
                            most.fetch_max(holders.fetch_add(1, SeqCst) + 1, SeqCst);
                            claims.fetch_add(1, SeqCst);
                            std::thread::yield_now();
                            holders.fetch_sub(1, SeqCst);
                            claim.abandon();
                        }
                    }
                });
            }
        });
        assert!(claims.load(SeqCst) > 0, "no claim succeeded");
        assert_eq!(most.load(SeqCst), 1, "two claimants held the folder at once ({} claims)", claims.load(SeqCst));
    }

    #[test]
    fn a_hard_linked_lock_or_output_is_refused_and_the_other_file_kept() {
        let d = scratch("hardlink");
        let other = scratch("hardlink-other");
        let elsewhere = other.join("precious.txt");
        std::fs::write(&elsewhere, "keep\n").unwrap();
        std::fs::hard_link(&elsewhere, d.join(".rehearse.lock")).unwrap();
        let e = OutDir::claim("--out", &d, Role::Rehearse).unwrap_err().to_string();
        assert!(e.contains(".rehearse.lock") && e.contains("hard links"), "{e}");
        std::fs::hard_link(&elsewhere, d.join("plant.csv")).unwrap();
        let e = create_regular(&d.join("plant.csv")).unwrap_err().to_string();
        assert!(e.contains("plant.csv") && e.contains("hard links"), "{e}");
        std::os::unix::fs::symlink(&elsewhere, d.join("controller.csv")).unwrap();
        assert!(RowFile::create(&d.join("controller.csv"), "a,b").is_err(), "a CSV through a symbolic link");
        // a whole-file output replaces the link itself
        for (name, link) in [("summary.json", "hard"), ("timing.json", "symbolic")] {
            if link == "hard" {
                std::fs::hard_link(&elsewhere, d.join(name)).unwrap();
            } else {
                std::os::unix::fs::symlink(&elsewhere, d.join(name)).unwrap();
            }
            write_atomic(&d.join(name), "{}\n").unwrap();
            assert_eq!(std::fs::read_to_string(d.join(name)).unwrap(), "{}\n");
            assert!(std::fs::symlink_metadata(d.join(name)).unwrap().nlink() == 1, "{name}: a file of its own");
        }
        assert_eq!(std::fs::read_to_string(&elsewhere).unwrap(), "keep\n");
    }

    #[test]
    fn an_unannounced_claim_leaves_an_earlier_lock_as_it_was_until_announced() {
        let d = scratch("unannounced");
        std::fs::write(d.join(".rehearse.lock"), "12345\n").unwrap();
        let claim = OutDir::claim_unannounced("--out", &d, Role::Rehearse).unwrap();
        let e = OutDir::claim("--out", &d, Role::Rehearse).unwrap_err().to_string();
        assert!(e.contains("in use by a live rehearse"), "{e}");
        assert_eq!(std::fs::read_to_string(d.join(".rehearse.lock")).unwrap(), "12345\n");
        claim.announce();
        assert_eq!(std::fs::read_to_string(d.join(".rehearse.lock")).unwrap(), format!("{}\n", std::process::id()));
        claim.abandon();
        assert!(d.join(".rehearse.lock").exists(), "an earlier run's lock is not removed");
    }

    #[test]
    fn a_lock_file_replaced_after_it_was_opened_is_not_still_at_its_path() {
        let d = scratch("still-at");
        let p = d.join(".plant.lock");
        let f = open_lock(&p, true).unwrap();
        assert!(still_at(&f, &p));
        std::fs::remove_file(&p).unwrap();
        assert!(!still_at(&f, &p), "removed");
        drop(open_lock(&p, true).unwrap());
        assert!(!still_at(&f, &p), "another file at the same path");
    }

    #[test]
    fn another_roles_lock_that_cannot_be_probed_refuses_the_claim() {
        let d = scratch("unprobed");
        std::fs::write(d.join("summary.json"), "earlier\n").unwrap();
        // a link where a plant's lock would be: open without following fails, so whether a
        // live plant holds the folder cannot be told
        std::os::unix::fs::symlink(d.join("elsewhere"), d.join(".plant.lock")).unwrap();
        let e = OutDir::claim("--out", &d, Role::Controller).unwrap_err().to_string();
        assert!(e.starts_with("--out ") && e.contains(".plant.lock") && e.contains("cannot tell whether"), "{e}");
        assert!(!d.join(".controller.lock").exists(), "the refused claim left its lock file");
        assert_eq!(std::fs::read_to_string(d.join("summary.json")).unwrap(), "earlier\n");
        // its own role's lock as a link is refused by the claim's own open, naming the file
        let e = OutDir::claim("--out", &d, Role::Plant).unwrap_err().to_string();
        assert!(e.starts_with("--out ") && e.contains(".plant.lock"), "{e}");
        // as a FIFO, it is refused without blocking, and nothing is written into it
        let fifo = scratch("fifo-lock");
        testkit::mkfifo(&fifo.join(".controller.lock"));
        let e = OutDir::claim("--out", &fifo, Role::Controller).unwrap_err().to_string();
        assert!(e.contains(".controller.lock") && e.contains("not a regular file"), "{e}");
        // a `.x.lock` of no role of this project that cannot be opened is not a live run
        let other = scratch("unprobed-foreign");
        std::os::unix::fs::symlink(other.join("elsewhere"), other.join(".foo.lock")).unwrap();
        assert!(OutDir::claim("--out", &other, Role::Controller).is_ok());
    }

    #[test]
    fn outputs_refuse_fifos_without_blocking_and_atomic_writes_leave_no_temporary() {
        let d = scratch("fifo-out");
        let fifo = d.join("plant.csv");
        testkit::mkfifo(&fifo);
        assert!(RowFile::create(&fifo, "a,b").is_err());
        let p = d.join("summary.json");
        write_atomic(&p, "{}\n").unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "{}\n");
        assert!(!d.join("summary.json.tmp").exists());
        let mut rows = RowFile::create(&d.join("t.csv"), "a,b").unwrap();
        rows.write_row(b"1,2\n").unwrap();
        assert_eq!(rows.rows(), 1);
        assert_eq!(std::fs::read_to_string(d.join("t.csv")).unwrap(), "a,b\n1,2\n");
    }
}
