//! Per-run output folders: `--out-root DIR --keep-runs N` instead of `--out DIR`.
//!
//! Each run gets a new folder `DIR/<UTC start, YYYYMMDDTHHMMSSZ>` (`-2`, `-3`... when a run of
//! the same second exists), claimed like any `--out` ([`OutDir::claim`]). After claiming it,
//! the runs of this role (folders with this name form holding `.<role>.lock`) beyond the `N`
//! newest are removed, oldest first; a run whose lock a live process holds is never removed,
//! nor anything else in `DIR`. Naming, claiming and pruning happen under an exclusive lock on
//! `DIR/.runs.lock`, so processes sharing a root cannot prune a run that is being created.

use std::io;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

use shared::config::ConfigError;

use crate::files::{lock_role, open_lock, try_flock, OutDir, OutputError, Role};

/// Default of `--keep-runs`.
pub const DEFAULT_KEEP_RUNS: usize = 20;
/// Largest `--keep-runs` accepted.
pub const MAX_KEEP_RUNS: usize = 10_000;
/// Longest wait for another process's `.runs.lock` (it holds it for a few file operations).
const ROOT_LOCK_WAIT: Duration = Duration::from_secs(2);

/// The per-run options both processes take (`--out` stays as it was; the two exclude each
/// other).
#[derive(Debug, Clone, PartialEq, Eq, clap::Args)]
pub struct RunsArgs {
    /// Write each run into a new folder DIR/<UTC start time> instead of --out, keeping the
    /// --keep-runs newest runs of this process's role.
    #[arg(long, value_name = "DIR", conflicts_with = "out")]
    pub out_root: Option<PathBuf>,
    /// With --out-root: how many runs (this one included) to keep; older ones are removed.
    #[arg(long, value_name = "N", default_value_t = DEFAULT_KEEP_RUNS, requires = "out_root")]
    pub keep_runs: usize,
}

impl RunsArgs {
    /// Bounds of `--keep-runs` (the error names it).
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(1..=MAX_KEEP_RUNS).contains(&self.keep_runs) {
            return Err(ConfigError::new("--keep-runs", format!("{} must be in [1, {MAX_KEEP_RUNS}]", self.keep_runs)));
        }
        Ok(())
    }

    /// Checks that `out` (`--out`) could be claimed now and gives it up at once, leaving it as
    /// it was: for a process with slow work before its claim, so that a bad `--out` is refused
    /// within a second. A new folder under `--out-root` is made by the claim alone: there the
    /// root itself is checked (a folder, or absent).
    pub fn check_claimable(&self, out: &Path, role: Role) -> Result<(), OutputError> {
        match &self.out_root {
            None => OutDir::claim_unannounced("--out", out, role)?.abandon(),
            Some(root) => match std::fs::metadata(root) {
                Ok(m) if !m.is_dir() => return Err(OutputError::NotDirectory { option: "--out-root", path: root.clone(), kind: crate::files::file_kind(&m.file_type()) }),
                _ => {}
            },
        }
        Ok(())
    }

    /// Claims `out` (`--out`), or a new run folder under `--out-root`. Removed old runs are
    /// reported on stderr.
    pub fn claim(&self, out: &Path, role: Role) -> Result<OutDir, OutputError> {
        match &self.out_root {
            None => OutDir::claim("--out", out, role),
            Some(root) => {
                let (dir, removed) = claim_new_run(root, self.keep_runs, role)?;
                for r in &removed {
                    eprintln!("{role}: --keep-runs {}: removed the old run {}", self.keep_runs, r.display());
                }
                Ok(dir)
            }
        }
    }
}

/// `YYYYMMDDTHHMMSSZ` of `t` (UTC).
pub fn run_stamp(t: SystemTime) -> String {
    humantime::format_rfc3339_seconds(t).to_string().replace(['-', ':'], "")
}

/// The sort key of a run folder's name (`stamp`, collision number), None for other names.
pub fn run_key(name: &str) -> Option<(String, u32)> {
    let (stamp, n) = match name.split_once('-') {
        Some((s, n)) => (s, n.parse::<u32>().ok().filter(|n| *n >= 2)?),
        None => (name, 1),
    };
    let b = stamp.as_bytes();
    let digits = |r: std::ops::Range<usize>| b[r].iter().all(u8::is_ascii_digit);
    (b.len() == 16 && digits(0..8) && b[8] == b'T' && digits(9..15) && b[15] == b'Z').then(|| (stamp.to_string(), n))
}

/// Creates and claims a new run folder under `root`, then removes this role's runs beyond the
/// `keep` newest (see the module docs). Returns the claim and the folders removed.
pub fn claim_new_run(root: &Path, keep: usize, role: Role) -> Result<(OutDir, Vec<PathBuf>), OutputError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| OutputError::Io { option: "--out-root", path, source }
    };
    std::fs::create_dir_all(root).map_err(io(root))?;
    let lock_path = root.join(".runs.lock");
    let root_lock = open_lock(&lock_path, true).map_err(io(&lock_path))?;
    // a FIFO or a device there is somebody else's, not the lock other runs take
    let kind = root_lock.metadata().map_err(io(&lock_path))?.file_type();
    if !kind.is_file() {
        return Err(OutputError::NotRegular { option: "--out-root", path: lock_path, kind: crate::files::file_kind(&kind) });
    }
    let give_up = Instant::now() + ROOT_LOCK_WAIT;
    while !try_flock(&root_lock, true).map_err(io(&lock_path))? {
        if Instant::now() >= give_up {
            let source = io::Error::new(io::ErrorKind::WouldBlock, format!("{} held by another process for over {ROOT_LOCK_WAIT:?}", lock_path.display()));
            return Err(OutputError::Io { option: "--out-root", path: root.to_path_buf(), source });
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let stamp = run_stamp(SystemTime::now());
    // after the newest run of the same second, never in a gap an old run's removal left: a
    // name handed out again would sort before runs made after it, and --keep-runs would then
    // remove the newer run
    let mut n = std::fs::read_dir(root)
        .map_err(io(root))?
        .flatten()
        .filter_map(|e| run_key(e.file_name().to_str()?))
        .filter(|(s, _)| *s == stamp)
        .map(|(_, n)| n.saturating_add(1))
        .max()
        .unwrap_or(1);
    let dir = loop {
        let name = if n == 1 { stamp.clone() } else { format!("{stamp}-{n}") };
        let dir = root.join(name);
        match std::fs::create_dir(&dir) {
            Ok(()) => break dir,
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists && n < 10_000 => n += 1,
            Err(e) => return Err(io(&dir)(e)),
        }
    };
    let claimed = OutDir::claim("--out-root", &dir, role)?;
    let removed = prune(root, keep, role);
    drop(root_lock);
    Ok((claimed, removed))
}

/// Points `root/latest` at the run folder `dir` (a relative symbolic link, replaced
/// atomically), so scripts find the newest run at one path. A `latest` that is not a symbolic
/// link is someone else's and is left alone (an error says so).
pub fn point_latest(root: &Path, dir: &Path) -> io::Result<()> {
    let latest = root.join("latest");
    if std::fs::symlink_metadata(&latest).is_ok_and(|m| !m.file_type().is_symlink()) {
        return Err(io::Error::new(io::ErrorKind::AlreadyExists, format!("{} exists and is not a symbolic link; not replaced", latest.display())));
    }
    let name = dir.file_name().ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, format!("{} has no folder name", dir.display())))?;
    let tmp = root.join(format!(".latest.{}", std::process::id()));
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(name, &tmp)?;
    std::fs::rename(&tmp, &latest).inspect_err(|_| {
        let _ = std::fs::remove_file(&tmp);
    })
}

/// Whether `dir` holds a lock file of another role: then it is not (only) this role's run,
/// and pruning must not take it.
fn has_other_role_lock(dir: &Path, role: Role) -> bool {
    std::fs::read_dir(dir).map_or(true, |d| {
        d.flatten().any(|e| lock_role(&e.file_name()).is_some_and(|r| r != role.name()))
    })
}

/// Removes this role's runs beyond the `keep` newest; skips (and reports) what it cannot.
fn prune(root: &Path, keep: usize, role: Role) -> Vec<PathBuf> {
    let lock_name = role.lock_name();
    let mut runs: Vec<((String, u32), PathBuf)> = match std::fs::read_dir(root) {
        Ok(d) => d
            .filter_map(|e| e.ok())
            .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
            .filter_map(|e| Some((run_key(e.file_name().to_str()?)?, e.path())))
            .filter(|(_, p)| p.join(&lock_name).is_file() && !has_other_role_lock(p, role))
            .collect(),
        Err(e) => {
            eprintln!("{role}: --keep-runs: cannot list {}: {e}", root.display());
            return Vec::new();
        }
    };
    runs.sort();
    let excess = runs.len().saturating_sub(keep);
    let mut removed = Vec::new();
    for (_, path) in runs.into_iter().take(excess) {
        // a live process of this role still writes there: never pull a run from under it
        let free = open_lock(&path.join(&lock_name), false).and_then(|f| try_flock(&f, true));
        match free {
            Ok(true) => match std::fs::remove_dir_all(&path) {
                Ok(()) => removed.push(path),
                Err(e) => eprintln!("{role}: --keep-runs: cannot remove the old run {}: {e}", path.display()),
            },
            Ok(false) => eprintln!("{role}: --keep-runs: the old run {} is still in use; kept", path.display()),
            Err(e) => eprintln!("{role}: --keep-runs: cannot check the old run {}: {e}", path.display()),
        }
    }
    removed
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fifo_in_place_of_the_root_lock_is_refused_naming_out_root() {
        let dir = testkit::TempDir::new("rootfifo");
        let root = dir.join("runs");
        std::fs::create_dir_all(&root).unwrap();
        testkit::mkfifo(&root.join(".runs.lock"));
        let e = claim_new_run(&root, 3, Role::Plant).map(|_| ()).unwrap_err();
        assert!(matches!(e, OutputError::NotRegular { option: "--out-root", .. }), "{e}");
        assert!(e.to_string().contains(".runs.lock") && e.to_string().contains("fifo"), "{e}");
        // nothing was made beside it
        assert_eq!(std::fs::read_dir(&root).unwrap().count(), 1);
    }

    #[test]
    fn names_sort_by_start_then_collision_number() {
        let t = SystemTime::UNIX_EPOCH + Duration::from_secs(1_797_654_321);
        let s = run_stamp(t);
        assert_eq!(s, "20261219T042521Z");
        assert_eq!(run_key(&s), Some((s.clone(), 1)));
        assert_eq!(run_key(&format!("{s}-10")), Some((s.clone(), 10)));
        assert!(run_key(&format!("{s}-9")) < run_key(&format!("{s}-10")));
        for other in ["latest", "20261218T041521", "20261218X041521Z", &format!("{s}-1"), &format!("{s}-x"), "2026121aT041521Z"] {
            assert_eq!(run_key(other), None, "{other}");
        }
    }

    #[test]
    fn latest_points_at_the_newest_run_and_a_foreign_latest_is_kept() {
        let dir = testkit::TempDir::new("latest");
        let root = dir.join("runs");
        let (a, _) = claim_new_run(&root, 5, Role::Rehearse).unwrap();
        point_latest(&root, a.path()).unwrap();
        let (b, _) = claim_new_run(&root, 5, Role::Rehearse).unwrap();
        point_latest(&root, b.path()).unwrap();
        assert_eq!(std::fs::read_link(root.join("latest")).unwrap(), PathBuf::from(b.path().file_name().unwrap()));
        assert_eq!(std::fs::canonicalize(root.join("latest")).unwrap(), std::fs::canonicalize(b.path()).unwrap());
        let other = dir.join("other");
        std::fs::create_dir_all(other.join("latest")).unwrap();
        std::fs::write(other.join("latest/notes.txt"), "mine").unwrap();
        let e = point_latest(&other, a.path()).unwrap_err();
        assert!(e.to_string().contains("not a symbolic link"), "{e}");
        assert_eq!(std::fs::read_to_string(other.join("latest/notes.txt")).unwrap(), "mine");
        assert_eq!(std::fs::read_dir(&other).unwrap().count(), 1, "no temporary link left behind");
    }

    #[test]
    fn keeps_the_newest_runs_of_its_role_and_nothing_in_use_or_foreign() {
        let dir = testkit::TempDir::new("runs");
        let root = dir.join("runs");
        std::fs::create_dir_all(&root).unwrap();
        // three older plant runs, one of them still claimed; a controller run; a stray folder
        let old: Vec<PathBuf> = ["20200101T000000Z", "20200101T000001Z", "20200101T000002Z"].iter().map(|n| root.join(n)).collect();
        for p in &old {
            std::fs::create_dir(p).unwrap();
            std::fs::write(p.join(".plant.lock"), "").unwrap();
            std::fs::write(p.join("plant.csv"), "seq\n").unwrap();
        }
        let live = OutDir::claim("--out", &old[1], Role::Plant).unwrap();
        let ctrl = root.join("20200101T000000Z-2");
        std::fs::create_dir(&ctrl).unwrap();
        std::fs::write(ctrl.join(".controller.lock"), "").unwrap();
        std::fs::create_dir(root.join("notes")).unwrap();
        // the oldest folder holds a plant's lock and a controller's: not the plant's alone
        let shared = root.join("20190101T000000Z");
        std::fs::create_dir(&shared).unwrap();
        std::fs::write(shared.join(".plant.lock"), "").unwrap();
        std::fs::write(shared.join(".controller.lock"), "").unwrap();

        let (a, removed) = claim_new_run(&root, 2, Role::Plant).unwrap();
        // 4 plant runs, keep 2: the two oldest go, but the claimed one stays
        assert_eq!(removed, vec![old[0].clone()]);
        assert!(shared.is_dir(), "a folder with another role's lock was pruned");
        assert!(old[1].is_dir() && old[2].is_dir() && ctrl.is_dir() && root.join("notes").is_dir());
        assert!(a.path().starts_with(&root) && run_key(a.path().file_name().unwrap().to_str().unwrap()).is_some());
        // same second: a numbered name, never the live one
        let (b, removed) = claim_new_run(&root, 2, Role::Plant).unwrap();
        assert_ne!(a.path(), b.path());
        assert_eq!(removed, vec![old[2].clone()], "the oldest free run goes; the claimed one stays");
        drop(live);
        let (_c, removed) = claim_new_run(&root, 2, Role::Plant).unwrap();
        // now old[1] is free; a and b are still claimed by this test
        assert_eq!(removed, vec![old[1].clone()]);
        assert!(a.path().is_dir() && b.path().is_dir(), "claimed runs are kept beyond the limit");
    }

    #[test]
    fn a_new_run_sorts_after_every_earlier_one_though_pruning_freed_their_names() {
        let dir = testkit::TempDir::new("names");
        let root = dir.join("runs");
        let mut last: Option<(String, u32)> = None;
        for _ in 0..6 {
            // keep 1: each claim removes the previous run, whose name is then free
            let (claim, _) = claim_new_run(&root, 1, Role::Rehearse).unwrap();
            let key = run_key(claim.path().file_name().unwrap().to_str().unwrap()).unwrap();
            assert!(last.as_ref().is_none_or(|l| key > *l), "{key:?} after {last:?}");
            last = Some(key);
        }
    }

    #[test]
    fn bounds_are_named() {
        let a = RunsArgs { out_root: Some("x".into()), keep_runs: 0 };
        assert_eq!(a.validate().unwrap_err().field, "--keep-runs");
        assert!(RunsArgs { keep_runs: MAX_KEEP_RUNS, ..a }.validate().is_ok());
    }
}
