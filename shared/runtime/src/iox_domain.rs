//! The iceoryx2 *domain* of one run: its root directory, the file prefix derived from the run
//! prefix, and the repair of what killed processes leave in it.
//!
//! # Root directory
//!
//! iceoryx2 keeps its sockets and service and node files under a root directory (its default,
//! `/tmp/iceoryx2/`, is shared by every user: after a run as root it is `root:root 0750` and
//! every other user's processes fail). Ours is per user by default, [`default_root`]:
//! `/tmp/iceoryx2-u<uid>`, created `0700`; `--iceoryx2-root DIR` (or `ipc.root_dir`) chooses
//! another, e.g. systemd's `RuntimeDirectory=`. [`prepare_root`] refuses a root that is a
//! symbolic link, not a directory, owned by another user, or writable by group or others:
//! such a directory would let another local user replace the run's files.
//!
//! Both processes of a loop must use the same root (and prefix): it is part of the contract.
//!
//! # Shared memory
//!
//! The data segments in `/dev/shm` are created `0600`. iceoryx2 creates the prefix's "global
//! management" segment (a 16-byte node counter) with global access (`0666`); any local user
//! could overwrite it and make the next run fail (`UnableToGenerateUniqueNodeId`). So an
//! endpoint checks it before creating its node ([`check_management_segment`]: one owned by
//! another user is refused, naming it) and narrows it to `0600` once it exists
//! ([`restrict_management_segment`]). What another user can still do is deny service: create
//! the segment first under a predictable name. That is reported, not prevented.
//!
//! # Repair after a kill
//!
//! A process killed while it removes a dead node (every node does so when it starts) can leave
//! the dead node's monitor token without its details file. iceoryx2 then cleans the node with
//! its *default* configuration (another domain), fails, and the entry stays for ever, keeping
//! the prefix's management segment alive. [`repair_dead_nodes_without_details`] writes the
//! details back (this domain's configuration), so iceoryx2's own clean-up removes the node.
//! A process killed between writing its details and creating its monitor leaves a node
//! directory nobody lists (and one killed while creating its monitor, a monitor that never
//! finished); [`remove_orphan_node_entries`] removes those once they are old enough
//! not to belong to a process starting right now.

use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::time::Duration;

use iceoryx2::config::Config;
use iceoryx2::node::{NodeDetails, NodeView};
use iceoryx2::prelude::{ipc, CallbackProgression, Node, NodeName, NodeState};

/// `sun_path` holds 108 bytes including the terminating NUL.
const MAX_SOCKET_PATH: usize = 107;
/// Longest file name iceoryx2 gives an event socket after the prefix: a `u128` listener id in
/// decimal (39 digits) and `.event`.
const SOCKET_NAME_TAIL: usize = 39 + ".event".len();
/// A node directory without a monitor younger than this may belong to a process that is
/// creating its node right now (microseconds between the two); older ones are orphans.
pub const ORPHAN_MIN_AGE: Duration = Duration::from_secs(5);

/// What is wrong with the run's iceoryx2 domain; the message names the option to change.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DomainError {
    #[error("--iceoryx2-root {0}: cannot create or read it: {1}")]
    RootIo(PathBuf, String),
    #[error("--iceoryx2-root {0}: is a symbolic link or not a directory")]
    RootNotDir(PathBuf),
    #[error("--iceoryx2-root {root}: its entry {entry} is a {kind}, where iceoryx2 keeps a directory; remove it or use another root")]
    RootEntryNotDir { root: PathBuf, entry: &'static str, kind: &'static str },
    #[error("--iceoryx2-root {0}: iceoryx2 accepts only a UTF-8 path of letters, digits and . _ - / here")]
    RootChars(PathBuf),
    #[error("--iceoryx2-root {path}: owned by uid {owner}, not by this user (uid {me}): another user could replace the run's files; use a directory of your own")]
    RootForeignOwner { path: PathBuf, owner: u32, me: u32 },
    #[error("--iceoryx2-root {path}: mode {mode:o} lets group or others write to it; use a directory only its owner can write (0700)")]
    RootWritable { path: PathBuf, mode: u32 },
    #[error("--prefix {prefix:?}: {len} bytes, but with --iceoryx2-root {root} the longest usable prefix is {max} bytes (a Unix socket path holds at most 107 bytes)")]
    PrefixTooLong { prefix: String, len: usize, max: usize, root: PathBuf },
    #[error("--prefix {prefix:?}: its iceoryx2 management segment {path} belongs to uid {owner}, not to this user (uid {me}); another local user created it (remove it as root, or choose another --prefix)")]
    ForeignManagementSegment { prefix: String, path: PathBuf, owner: u32, me: u32 },
}

/// This process's effective user id.
pub fn euid() -> u32 {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() }
}

/// The default root: `/tmp/iceoryx2-u<euid>`.
pub fn default_root() -> PathBuf {
    PathBuf::from(format!("/tmp/iceoryx2-u{}", euid()))
}

/// The root as iceoryx2 wants it: without a trailing slash here, with one there.
pub fn normalized(root: &Path) -> PathBuf {
    let s = root.to_string_lossy();
    let t = s.trim_end_matches('/');
    PathBuf::from(if t.is_empty() { "/" } else { t })
}

/// Longest run prefix whose event sockets fit under `root` (iceoryx2 prefix `lm<len>_<p>_`).
pub fn max_prefix_len(root: &Path) -> usize {
    let budget = MAX_SOCKET_PATH.saturating_sub(normalized(root).as_os_str().len() + 1 + SOCKET_NAME_TAIL);
    (0..=budget).rev().find(|p| p + 4 + p.to_string().len() <= budget).unwrap_or(0)
}

/// Checks that `prefix` fits under `root` (see [`max_prefix_len`]).
pub fn check_prefix_fits(prefix: &str, root: &Path) -> Result<(), DomainError> {
    let max = max_prefix_len(root);
    if prefix.len() > max {
        return Err(DomainError::PrefixTooLong { prefix: prefix.into(), len: prefix.len(), max, root: normalized(root) });
    }
    Ok(())
}

/// Creates the root (`0700`) or checks the existing one (see the module docs).
pub fn prepare_root(root: &Path) -> Result<(), DomainError> {
    let root = normalized(root);
    let meta = match std::fs::symlink_metadata(&root) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            std::fs::DirBuilder::new().recursive(true).mode(0o700).create(&root).map_err(|e| DomainError::RootIo(root.clone(), e.to_string()))?;
            std::fs::symlink_metadata(&root).map_err(|e| DomainError::RootIo(root.clone(), e.to_string()))?
        }
        Err(e) => return Err(DomainError::RootIo(root, e.to_string())),
    };
    if !meta.file_type().is_dir() {
        return Err(DomainError::RootNotDir(root));
    }
    if meta.uid() != euid() {
        return Err(DomainError::RootForeignOwner { path: root, owner: meta.uid(), me: euid() });
    }
    if meta.mode() & 0o022 != 0 {
        return Err(DomainError::RootWritable { path: root, mode: meta.mode() & 0o7777 });
    }
    // iceoryx2 fails on these with a long internal dump that names neither
    for entry in ROOT_ENTRIES {
        let path = root.join(entry);
        // followed: a link to a directory serves iceoryx2 as well
        let kind = match (std::fs::symlink_metadata(&path), std::fs::metadata(&path)) {
            (Err(_), _) => continue,
            (Ok(_), Err(_)) => "broken symbolic link",
            (Ok(_), Ok(m)) if m.is_dir() => continue,
            (Ok(_), Ok(m)) if m.file_type().is_file() => "regular file",
            (Ok(_), Ok(m)) => crate::files::file_kind(&m.file_type()),
        };
        return Err(DomainError::RootEntryNotDir { root, entry, kind });
    }
    // iceoryx2 makes the missing ones itself, and where it cannot (/proc, /sys, a read-only
    // mount) fails with an `InternalError` naming nothing: tried here with a folder of our own
    if ROOT_ENTRIES.iter().any(|e| std::fs::symlink_metadata(root.join(e)).is_err()) {
        let probe = root.join(format!(".labmate-probe-{}", std::process::id()));
        std::fs::DirBuilder::new().mode(0o700).create(&probe).map_err(|e| DomainError::RootIo(root.clone(), format!("cannot make iceoryx2's folders in it: {e}")))?;
        let _ = std::fs::remove_dir(&probe);
    }
    Ok(())
}

/// The directories iceoryx2 0.10 keeps under its root.
const ROOT_ENTRIES: [&str; 2] = ["nodes", "services"];

/// The prefix's management segments in `/dev/shm` (one per iceoryx2 version).
fn management_segments(iox_prefix: &str) -> Vec<(PathBuf, std::fs::Metadata)> {
    let Ok(dir) = std::fs::read_dir("/dev/shm") else { return Vec::new() };
    dir.filter_map(Result::ok)
        .filter(|e| {
            let n = e.file_name();
            let n = n.to_string_lossy();
            n.starts_with(iox_prefix) && n.ends_with(".global_mgmt")
        })
        .filter_map(|e| std::fs::symlink_metadata(e.path()).ok().map(|m| (e.path(), m)))
        .collect()
}

/// Refuses a management segment of the prefix that another user owns (before the node is
/// created: iceoryx2 would open it and fail, or run with a counter that user controls).
pub fn check_management_segment(prefix: &str, iox_prefix: &str) -> Result<(), DomainError> {
    let me = euid();
    match management_segments(iox_prefix).into_iter().find(|(_, m)| m.uid() != me) {
        Some((path, m)) => Err(DomainError::ForeignManagementSegment { prefix: prefix.into(), path, owner: m.uid(), me }),
        None => Ok(()),
    }
}

/// How long ago a file was last modified (zero when that cannot be told, so it never counts as
/// old).
fn age(m: &std::fs::Metadata) -> Duration {
    m.modified().ok().and_then(|t| t.elapsed().ok()).unwrap_or(Duration::ZERO)
}

/// The time-stamp age from which an empty segment counts as abandoned, for a sweep that began
/// at `started`: `min_age`, or any age once the sweep itself has watched for `min_age` (a time
/// stamp in the future would otherwise never age, and iceoryx2 would wait on it for ever).
fn abandoned_after(started: std::time::Instant, min_age: Duration) -> Duration {
    if started.elapsed() >= min_age { Duration::ZERO } else { min_age }
}

/// One pass of the sweeper: removes this user's empty management segments of the prefix at
/// least `min_age` old.
fn remove_old_empty_segments(iox_prefix: &str, min_age: Duration) {
    let me = euid();
    for (path, m) in management_segments(iox_prefix) {
        if m.uid() == me && m.len() == 0 && age(&m) >= min_age {
            let _ = std::fs::remove_file(&path);
        }
    }
}

/// How often [`while_sweeping_empty_segments`] looks.
const SWEEP_EVERY: Duration = Duration::from_millis(50);

/// Runs `open` (an iceoryx2 call that opens the prefix's management segment: node creation)
/// while a second thread removes this user's empty management segments of the prefix once they
/// are `min_age` old, or once it has watched them for `min_age`. A process killed between
/// creating the segment and sizing it leaves one that iceoryx2 0.10 waits on for ever when it
/// creates a node (`posix_shared_memory::open_impl` retries a zero-size mapping without its
/// timeout), so every later process of the prefix would hang at start-up, whether the segment
/// was left before this call or during it. An empty segment is usable by no one, so it is
/// removed whether or not nodes are alive; the age keeps a segment whose creator is sizing it
/// right now. Removed, the open fails or creates a new segment and returns.
pub fn while_sweeping_empty_segments<T>(iox_prefix: &str, min_age: Duration, open: impl FnOnce() -> T) -> T {
    let done = std::sync::atomic::AtomicBool::new(false);
    std::thread::scope(|scope| {
        let sweeper = scope.spawn(|| {
            let started = std::time::Instant::now();
            while !done.load(std::sync::atomic::Ordering::Acquire) {
                remove_old_empty_segments(iox_prefix, abandoned_after(started, min_age));
                std::thread::park_timeout(SWEEP_EVERY);
            }
        });
        // the sweeper is told to end however `open` ends: a panic in it (iceoryx2 panics on
        // some descriptor errors) would otherwise leave the scope waiting for it for ever
        let _ends_sweeper = EndsSweeper { done: &done, sweeper: sweeper.thread() };
        open()
    })
}

/// Tells [`while_sweeping_empty_segments`]'s sweeper to end when dropped (also in an unwind).
struct EndsSweeper<'a> {
    done: &'a std::sync::atomic::AtomicBool,
    sweeper: &'a std::thread::Thread,
}

impl Drop for EndsSweeper<'_> {
    fn drop(&mut self) {
        self.done.store(true, std::sync::atomic::Ordering::Release);
        self.sweeper.unpark();
    }
}

/// What the prefix's management segments are (path, kind or size, mode, owner), for a message.
pub fn describe_management_segments(iox_prefix: &str) -> String {
    let found: Vec<String> = management_segments(iox_prefix)
        .iter()
        .map(|(p, m)| {
            let t = m.file_type();
            let kind = if t.is_file() {
                format!("{} bytes", m.len())
            } else if t.is_dir() {
                "a directory, not a file".into()
            } else if t.is_symlink() {
                "a symbolic link, not a file".into()
            } else {
                "a FIFO, socket or device, not a file".into()
            };
            format!("{} ({kind}, mode {:04o}, owner uid {})", p.display(), m.mode() & 0o7777, m.uid())
        })
        .collect();
    if found.is_empty() { "none".into() } else { found.join(", ") }
}

/// Narrows this user's management segments of the prefix to `0600` (iceoryx2 makes them
/// `0666`), so another local user cannot overwrite the node counter.
pub fn restrict_management_segment(iox_prefix: &str) {
    let me = euid();
    for (path, m) in management_segments(iox_prefix) {
        if m.uid() == me && m.mode() & 0o077 != 0 {
            let _ = std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600));
        }
    }
}

/// Removes this user's management segments of the prefix that are older than `min_age` when
/// no node of the domain is alive. A process killed while it created the segment leaves one
/// iceoryx2 cannot open (node creation then fails with `UnableToGenerateUniqueNodeId`, for
/// every later process of the prefix); with no live node nobody uses its counter, and the age
/// keeps a segment another process is creating right now. Returns how many were removed.
pub fn remove_stale_management_segments(config: &Config, iox_prefix: &str, min_age: Duration) -> u64 {
    if has_live_node(config) {
        return 0;
    }
    let me = euid();
    let mut removed = 0;
    for (path, m) in management_segments(iox_prefix) {
        let old = age(&m) >= min_age;
        if m.uid() == me && old && std::fs::remove_file(&path).is_ok() {
            removed += 1;
        }
    }
    removed
}

/// Whether a node of the domain is alive.
pub fn has_live_node(config: &Config) -> bool {
    let mut alive = false;
    let _ = Node::<ipc::Service>::list(config, |state| {
        alive |= matches!(state, NodeState::Alive(_));
        CallbackProgression::Continue
    });
    alive
}

/// Ids of the dead nodes of the domain whose details cannot be read.
fn dead_nodes_without_details(config: &Config) -> Vec<u128> {
    let mut ids = Vec::new();
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Dead(view) = &state {
            if view.details().is_none() {
                ids.push(view.id().value());
            }
        }
        CallbackProgression::Continue
    });
    ids
}

fn node_dir(config: &Config) -> PathBuf {
    PathBuf::from(config.global.node_dir().to_string())
}

/// Gives every dead node of the domain that lost its details a details file with this
/// domain's configuration, so that iceoryx2's clean-up (run by the caller afterwards) removes
/// it instead of looking for it in the default domain. Returns how many were repaired.
pub fn repair_dead_nodes_without_details(config: &Config) -> u64 {
    let ids = dead_nodes_without_details(config);
    if ids.is_empty() {
        return 0;
    }
    let Ok(name) = NodeName::new("labmate-repaired") else { return 0 };
    let Ok(text) = toml::to_string(&NodeDetails::__internal_new(&Some(name), config)) else { return 0 };
    let prefix = config.global.prefix.to_string();
    let mut repaired = 0;
    for id in ids {
        let dir = node_dir(config).join(id.to_string());
        let file = dir.join(format!("{prefix}node{}", config.global.node.static_config_suffix));
        let written = std::fs::DirBuilder::new()
            .recursive(true)
            .mode(0o750)
            .create(&dir)
            .and_then(|_| match std::fs::remove_file(&file) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(e),
                _ => Ok(()),
            })
            .and_then(|_| std::fs::write(&file, &text))
            // read-only is iceoryx2's mark of a finished details file
            .and_then(|_| std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o400)));
        repaired += u64::from(written.is_ok());
    }
    repaired
}

/// Removes the files of nodes of this domain that iceoryx2 does not list (no monitor token,
/// or one that never finished: a process killed while creating its node) once every file of
/// the node is older than `min_age`. Such a node opened no service (services are opened after
/// the node exists), so its files are all there is. Returns how many nodes were removed.
pub fn remove_orphan_node_entries(config: &Config, min_age: Duration) -> u64 {
    let nodes = node_dir(config);
    let prefix = config.global.prefix.to_string();
    let monitor = config.global.node.monitor_suffix.to_string();
    let mut listed = std::collections::HashSet::new();
    let _ = Node::<ipc::Service>::list(config, |state| {
        listed.insert(state.node_id().value());
        CallbackProgression::Continue
    });
    let Ok(entries) = std::fs::read_dir(&nodes) else { return 0 };
    // id -> the node's paths (its details directory and its monitor files)
    let mut found: std::collections::BTreeMap<u128, Vec<PathBuf>> = std::collections::BTreeMap::new();
    for e in entries.filter_map(Result::ok) {
        let name = e.file_name().to_string_lossy().into_owned();
        let id = match name.parse::<u128>() {
            // a details directory: ours only if it holds nothing but this domain's files
            Ok(id) => {
                let files: Vec<_> = std::fs::read_dir(e.path()).into_iter().flatten().filter_map(Result::ok).collect();
                if files.is_empty() || !files.iter().all(|f| f.file_name().to_string_lossy().starts_with(&prefix)) {
                    continue;
                }
                id
            }
            Err(_) => match name.strip_prefix(&prefix).and_then(|r| r.split_once(&monitor)).and_then(|(id, _)| id.parse::<u128>().ok()) {
                Some(id) => id,
                None => continue,
            },
        };
        found.entry(id).or_default().push(e.path());
    }
    let old = |p: &Path| -> bool {
        let mut stack = vec![p.to_path_buf()];
        while let Some(q) = stack.pop() {
            let Ok(m) = std::fs::symlink_metadata(&q) else { return false };
            if !m.modified().is_ok_and(|t| t.elapsed().is_ok_and(|a| a >= min_age)) {
                return false;
            }
            if m.is_dir() {
                stack.extend(std::fs::read_dir(&q).into_iter().flatten().filter_map(Result::ok).map(|e| e.path()));
            }
        }
        true
    };
    let mut removed = 0;
    for (id, paths) in found {
        if listed.contains(&id) || !paths.iter().all(|p| old(p)) {
            continue;
        }
        for p in &paths {
            let _ = if p.is_dir() { std::fs::remove_dir_all(p) } else { std::fs::remove_file(p) };
        }
        removed += 1;
    }
    removed
}

/// Removes a dead node whose clean-up iceoryx2 refuses for ever ("another cleaner crashed
/// during clean-up": a process killed while it removed this node, which also leaves the node
/// half removed, so the regular clean-up fails on what is already gone): the node leaves each
/// service its tags name (iceoryx2's own removal, with this domain's configuration), then its
/// files go. Only for a node that is dead and has been refused for [`ORPHAN_MIN_AGE`] (a live
/// cleaner needs well under a second), or when no process of the domain is alive.
pub fn force_remove_dead_node(config: &Config, id: &iceoryx2::identifiers::UniqueNodeId) -> bool {
    use iceoryx2::service::internal::ServiceInternal;
    use iceoryx2::service::service_hash::ServiceHash;
    let nodes = node_dir(config);
    let prefix = config.global.prefix.to_string();
    let monitor = config.global.node.monitor_suffix.to_string();
    let static_suffix = config.global.service.static_config_storage_suffix.to_string();
    // every service of the domain, not only those its tags name: a half-removed node may have
    // lost its tags while a service still lists its ports
    let services = PathBuf::from(config.global.service_dir().to_string());
    let mut ok = true;
    for f in std::fs::read_dir(&services).into_iter().flatten().filter_map(Result::ok) {
        let name = f.file_name().to_string_lossy().into_owned();
        let Some(hash) = name.strip_prefix(&prefix).and_then(|r| r.strip_suffix(&static_suffix)) else { continue };
        let removed = ServiceHash::try_from(hash)
            .is_ok_and(|h| <ipc::Service as ServiceInternal<ipc::Service>>::__internal_remove_node_from_service(id, &h, config).is_ok());
        // a definition that vanished meanwhile holds nothing
        ok &= removed || !f.path().exists();
    }
    if !ok {
        return false;
    }
    let _ = std::fs::remove_dir_all(nodes.join(id.value().to_string()));
    for tail in ["", "_owner_lock", "_context"] {
        let _ = std::fs::remove_file(nodes.join(format!("{prefix}{}{monitor}{tail}", id.value())));
    }
    true
}

/// Dead nodes whose clean-up was refused because "another instance is cleaning up", with the
/// time that was first seen (see [`force_remove_dead_node`]).
static REFUSED_SINCE: std::sync::Mutex<Vec<(u128, std::time::Instant)>> = std::sync::Mutex::new(Vec::new());

/// Notes this scan's refused dead nodes; returns those refused for at least `min_age`.
pub fn refused_long_enough(refused: &[iceoryx2::identifiers::UniqueNodeId], min_age: Duration) -> Vec<iceoryx2::identifiers::UniqueNodeId> {
    let mut seen = REFUSED_SINCE.lock().unwrap_or_else(|p| p.into_inner());
    let now = std::time::Instant::now();
    seen.retain(|(id, _)| refused.iter().any(|r| r.value() == *id));
    let mut due = Vec::new();
    for r in refused {
        let since = match seen.iter().find(|(id, _)| *id == r.value()) {
            Some((_, since)) => *since,
            None => {
                seen.push((r.value(), now));
                now
            }
        };
        if now.duration_since(since) >= min_age {
            due.push(*r);
        }
    }
    due
}

/// Removes this domain's service definitions whose creation never finished (the creator was
/// killed while creating the service: the static configuration is still writable, iceoryx2's
/// mark of "being created") and that are older than `min_age`. Without this every later
/// process on the prefix fails to open the service with `HangsInCreation`. Returns how many.
pub fn remove_hung_service_definitions(config: &Config, min_age: Duration) -> u64 {
    let dir = PathBuf::from(config.global.service_dir().to_string());
    let prefix = config.global.prefix.to_string();
    let suffix = config.global.service.static_config_storage_suffix.to_string();
    let Ok(entries) = std::fs::read_dir(&dir) else { return 0 };
    let mut removed = 0;
    for e in entries.filter_map(Result::ok) {
        let name = e.file_name().to_string_lossy().into_owned();
        if !(name.starts_with(&prefix) && name.ends_with(&suffix)) {
            continue;
        }
        let Ok(m) = std::fs::symlink_metadata(e.path()) else { continue };
        let finished = m.mode() & 0o200 == 0;
        let old = m.modified().is_ok_and(|t| t.elapsed().is_ok_and(|a| a >= min_age));
        if m.is_file() && !finished && old && std::fs::remove_file(e.path()).is_ok() {
            removed += 1;
        }
    }
    removed
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_panic_in_the_swept_open_reaches_the_caller_instead_of_hanging() {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let r = std::panic::catch_unwind(|| while_sweeping_empty_segments("lm_sweep_panic_", Duration::from_secs(1), || -> () { panic!("as iceoryx2 does") }));
            let _ = tx.send(r.is_err());
        });
        // generous: the sweeper ends within one SWEEP_EVERY (50 ms) of the panic
        assert_eq!(rx.recv_timeout(Duration::from_secs(30)), Ok(true), "the panic did not reach the caller");
    }

    #[test]
    fn the_prefix_limit_follows_the_socket_path_limit() {
        // /tmp/iceoryx2-u0 (16) + '/' + lm<len>_<p>_ + 39 digits + .event <= 107
        let root = Path::new("/tmp/iceoryx2-u0");
        let max = max_prefix_len(root);
        let iox = |p: usize| format!("lm{p}_{}_", "x".repeat(p));
        assert!(16 + 1 + iox(max).len() + SOCKET_NAME_TAIL <= MAX_SOCKET_PATH);
        assert!(16 + 1 + iox(max + 1).len() + SOCKET_NAME_TAIL > MAX_SOCKET_PATH);
        assert_eq!(max_prefix_len(Path::new("/tmp/iceoryx2-u0/")), max, "a trailing slash changes nothing");
        assert!(max_prefix_len(Path::new("/run/a/much/longer/runtime/directory/for/the/labmate/service")) < max);
        let e = check_prefix_fits(&"p".repeat(max + 1), root).unwrap_err().to_string();
        assert!(e.contains("--prefix") && e.contains(&format!("longest usable prefix is {max}")), "{e}");
    }

    #[test]
    fn a_root_of_another_user_or_writable_by_others_is_refused() {
        let scratch = testkit::TempDir::new("root");
        let base = scratch.path();
        let root = base.join("iox");
        prepare_root(&root).unwrap();
        let m = std::fs::metadata(&root).unwrap();
        assert_eq!(m.mode() & 0o777, 0o700);
        prepare_root(&root).unwrap();
        std::fs::set_permissions(&root, std::fs::Permissions::from_mode(0o777)).unwrap();
        assert!(matches!(prepare_root(&root), Err(DomainError::RootWritable { .. })));
        std::fs::set_permissions(&root, std::fs::Permissions::from_mode(0o700)).unwrap();
        let link = base.join("link");
        std::os::unix::fs::symlink(&root, &link).unwrap();
        assert!(matches!(prepare_root(&link), Err(DomainError::RootNotDir(_))));
        let file = base.join("file");
        std::fs::write(&file, "").unwrap();
        assert!(matches!(prepare_root(&file), Err(DomainError::RootNotDir(_))));
        // an entry iceoryx2 keeps as a directory, made a file
        std::fs::write(root.join("services"), "").unwrap();
        let e = prepare_root(&root).unwrap_err();
        assert!(matches!(e, DomainError::RootEntryNotDir { entry: "services", .. }), "{e}");
        std::fs::remove_file(root.join("services")).unwrap();
        prepare_root(&root).unwrap();
        if euid() == 0 {
            // a directory of another user (root can make one)
            let other = base.join("other");
            std::fs::create_dir(&other).unwrap();
            let c = std::ffi::CString::new(other.to_str().unwrap()).unwrap();
            // SAFETY: a valid path; uid/gid 65534 (nobody).
            assert_eq!(unsafe { libc::chown(c.as_ptr(), 65534, 65534) }, 0);
            let e = prepare_root(&other).unwrap_err();
            assert!(matches!(e, DomainError::RootForeignOwner { owner: 65534, .. }), "{e}");
            // a root of ours where nothing can be made (iceoryx2 said only `InternalError`)
            for pseudo in ["/proc", "/sys"] {
                let e = prepare_root(Path::new(pseudo)).unwrap_err();
                assert!(matches!(e, DomainError::RootIo(..)) && e.to_string().contains("cannot make iceoryx2's folders"), "{pseudo}: {e}");
            }
        }
        // the probe leaves nothing behind
        let names: Vec<_> = std::fs::read_dir(&root).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert!(names.is_empty(), "{names:?}");
    }
}
