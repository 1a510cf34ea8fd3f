//! Where a rehearsal writes: `--out DIR` (refused when it holds an earlier run, unless
//! `--replace`), else a new folder per run under `--out-root` (default `out/rehearse`).

use std::fs;
use std::os::unix::ffi::OsStrExt;
use std::path::Path;

use runtime::files::{OutDir, Role};
use runtime::runs::{claim_new_run, point_latest};

use crate::cli::Cli;
use crate::two_host::{CONTROLLER_SIDE, PLANT_SIDE};
use crate::{bad, Fail};

/// Root of the run folders when neither --out nor --out-root is given.
pub(crate) const DEFAULT_OUT_ROOT: &str = "out/rehearse";

/// Files a rehearsal writes at the top of its folder; any of them means an earlier run.
const RUN_FILES: [&str; 5] = ["summary.json", "timing.json", "trajectory.csv", "config.toml", "report.md"];
/// Folders a rehearsal writes: the processes' and bridges' own outputs (a restarted one's in
/// `<name>.2`), the recorder's log, the bridges' certificates.
const RUN_DIRS: [&str; 6] = ["plant", "controller", PLANT_SIDE, CONTROLLER_SIDE, "recorder", "tls"];
/// Extensions of the figures and histograms at the top of the folder.
const RUN_EXTENSIONS: [&str; 3] = [".png", ".hist.txt", ".hgrm"];

/// Claims this run's folder (see the module docs).
pub(crate) fn claim(cli: &Cli) -> Result<OutDir, Fail> {
    cli.runs.validate().map_err(|e| bad(e.to_string()))?;
    let root = cli.runs.out_root.clone().unwrap_or_else(|| DEFAULT_OUT_ROOT.into());
    // before anything is made, pruned or claimed
    if let Some(record) = &cli.record {
        match &cli.out {
            Some(dir) => check_record_path("--out", dir, record),
            None => check_record_path("--out-root", &root, record),
        }
        .map_err(bad)?;
    }
    let Some(dir) = &cli.out else {
        let (claim, removed) = claim_new_run(&root, cli.runs.keep_runs, Role::Rehearse).map_err(|e| bad(e.to_string()))?;
        for r in &removed {
            eprintln!("rehearse: --keep-runs {}: removed the old run {}", cli.runs.keep_runs, r.display());
        }
        if let Err(e) = point_latest(&root, claim.path()) {
            eprintln!("rehearse: {}/latest not updated: {e}", root.display());
        }
        return Ok(claim);
    };
    let claim = OutDir::claim_unannounced("--out", dir, Role::Rehearse).map_err(|e| bad(e.to_string()))?;
    if let Some(found) = earlier_run(dir) {
        if !cli.replace {
            claim.abandon();
            return Err(bad(format!(
                "--out {}: holds an earlier run ({found}); give --replace to replace it, or leave --out out for a new folder per run",
                dir.display()
            )));
        }
        remove_run(dir);
    }
    // ours: only now is the pid written into the lock (a refused run leaves an earlier run's
    // lock as it was)
    claim.announce();
    Ok(claim)
}

/// A `--record` file inside the run's folder (`--out`) or the runs' root (`--out-root`) must
/// sit directly in it and end in `.mcap`: anywhere else there it could be one of the run's own
/// files (`plant/plant.csv`, `summary.json`, a figure; under a root, through `latest`, which
/// will point at the new run), which the run and the recorder would write over each other. Nor
/// may it be that folder or one above it, or lie in a folder that does not exist.
pub(crate) fn check_record_path(option: &str, out: &Path, record: &Path) -> Result<(), String> {
    let refuse = |why: &str| Err(format!("--record {}: {why}", record.display()));
    let place = format!("{option} {}", out.display());
    let (Some(out_at), Some(record_at)) = (resolve(out), resolve(record)) else { return Ok(()) };
    if within(&out_at, &record_at).is_some() {
        return refuse(&format!("is {place} or a folder above it"));
    }
    let latest = (option == "--out-root").then(|| out_at.join("latest"));
    if through_latest(record, latest.as_deref()) {
        return refuse(&format!("goes through {}, which will be the new run's folder", out_at.join("latest").display()));
    }
    if let Some(rel) = within(&record_at, &out_at) {
        let name = rel.as_os_str().as_bytes();
        let direct = rel.components().count() == 1;
        if !(direct && name.ends_with(b".mcap") && !RUN_FILES.iter().any(|f| f.as_bytes() == name)) {
            return refuse(&format!("inside {place} where runs write their own files; give a FILE.mcap directly in it or outside it"));
        }
        return Ok(());
    }
    // outside the run's folder: its folder must be there, or be made with the run's (an
    // ancestor of it, as `out/` for `--record out/run.mcap` under `out/rehearse`); the recorder
    // makes only the file
    match record_at.parent() {
        Some(parent) if !parent.is_dir() && !out_at.starts_with(parent) => refuse(&format!("{} is not a folder that exists", parent.display())),
        _ => Ok(()),
    }
}

/// `path` relative to the folder `dir` when it lies inside it (or is it: then empty). Both are
/// resolved paths; an ancestor of `path` that is `dir` by device and inode counts too, so a
/// bind mount of `dir` is inside it.
fn within(path: &Path, dir: &Path) -> Option<std::path::PathBuf> {
    use std::os::unix::fs::MetadataExt;
    if let Ok(rel) = path.strip_prefix(dir) {
        return Some(rel.to_path_buf());
    }
    let id = fs::metadata(dir).ok().map(|m| (m.dev(), m.ino()))?;
    path.ancestors().find(|a| fs::metadata(a).is_ok_and(|m| (m.dev(), m.ino()) == id)).and_then(|a| path.strip_prefix(a).ok()).map(|r| r.to_path_buf())
}

/// Whether resolving `path` passes through `latest` (the root's link to the newest run: it is
/// re-pointed at the new run before the recorder starts, wherever it points now).
fn through_latest(path: &Path, latest: Option<&Path>) -> bool {
    let Some(latest) = latest else { return false };
    let mut seen = false;
    resolve_with(path, &mut |at| seen |= at == latest);
    seen
}

/// The absolute path the kernel will reach through `path`: every symbolic link followed, a
/// dangling one too (a run may make its target later), `..` taken after the link before it;
/// what does not exist yet is taken as written. None for a loop of links.
fn resolve(path: &Path) -> Option<std::path::PathBuf> {
    resolve_with(path, &mut |_| {})
}

/// [`resolve`], calling `visit` with every path it passes through.
fn resolve_with(path: &Path, visit: &mut dyn FnMut(&Path)) -> Option<std::path::PathBuf> {
    use std::ffi::OsString;
    use std::path::{Component, PathBuf};
    fn push_parts(todo: &mut Vec<OsString>, p: &Path) {
        for c in p.components().rev() {
            match c {
                Component::Normal(s) => todo.push(s.to_owned()),
                Component::ParentDir => todo.push("..".into()),
                Component::CurDir | Component::RootDir | Component::Prefix(_) => {}
            }
        }
    }
    let mut todo = Vec::new();
    push_parts(&mut todo, &std::path::absolute(path).ok()?);
    let mut cur = PathBuf::from("/");
    let mut links = 0;
    while let Some(part) = todo.pop() {
        if part == ".." {
            cur.pop();
            continue;
        }
        cur.push(&part);
        visit(&cur);
        if fs::symlink_metadata(&cur).is_ok_and(|m| m.file_type().is_symlink()) {
            links += 1;
            if links > 40 {
                return None;
            }
            let target = fs::read_link(&cur).ok()?;
            cur.pop();
            if target.is_absolute() {
                cur = PathBuf::from("/");
            }
            push_parts(&mut todo, &target);
        }
    }
    Some(cur)
}

/// The first sign of an earlier run in `dir`, if any.
fn earlier_run(dir: &Path) -> Option<String> {
    RUN_FILES.iter().chain(RUN_DIRS.iter()).find(|name| fs::symlink_metadata(dir.join(name)).is_ok()).map(|s| s.to_string())
}

/// Removes what a rehearsal writes (and only that: a folder shared with other files keeps
/// them), so nothing of the earlier run is merged into or mistaken for this one.
fn remove_run(dir: &Path) {
    for f in RUN_FILES {
        let _ = fs::remove_file(dir.join(f));
    }
    for d in RUN_DIRS {
        let _ = fs::remove_dir_all(dir.join(d));
        let _ = fs::remove_dir_all(dir.join(format!("{d}.2")));
    }
    let Ok(entries) = fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        let name = e.file_name();
        let is_figure = name.to_str().is_some_and(|n| RUN_EXTENSIONS.iter().any(|x| n.ends_with(x)));
        if is_figure && e.file_type().is_ok_and(|t| t.is_file()) {
            let _ = fs::remove_file(e.path());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_recording_inside_the_run_folder_must_be_an_mcap_file_directly_in_it() {
        let t = testkit::TempDir::new("record-path");
        let dir = t.join("run");
        fs::create_dir_all(dir.join("plant")).unwrap();
        fs::create_dir_all(t.join("other/plant")).unwrap();
        std::os::unix::fs::symlink(&dir, t.join("alias")).unwrap();
        // dangling now, the run's own folder once the run has made it
        std::os::unix::fs::symlink(dir.join("controller"), t.join("later")).unwrap();
        std::os::unix::fs::symlink(t.join("loop2"), t.join("loop1")).unwrap();
        std::os::unix::fs::symlink(t.join("loop1"), t.join("loop2")).unwrap();
        let odd = std::ffi::OsStr::from_bytes(b"\xffrun.mcap");
        for ok in [t.join("loop.mcap"), dir.join("loop.mcap"), t.join("alias/x.mcap"), t.join("run/../other/plant/plant.csv"), dir.join(odd)] {
            assert_eq!(check_record_path("--out", &dir, &ok), Ok(()), "{}", ok.display());
        }
        let refused = [
            dir.join("plant/plant.csv"),
            dir.join("trajectory.csv"),
            dir.join("summary.json"),
            dir.join("new/x.mcap"),
            t.join("alias/plant/plant.csv"),
            dir.join("controller/../trajectory.csv"),
            t.join("later/trajectory.csv"),
            dir.join("xy.png"),
        ];
        for r in refused {
            let e = check_record_path("--out", &dir, &r).unwrap_err();
            assert!(e.starts_with("--record ") && e.contains("inside --out"), "{e}");
        }
        // the folder itself, one above it, a file in a folder that is not there
        for (r, why) in [(dir.clone(), "or a folder above it"), (t.path().to_path_buf(), "or a folder above it"), (t.join("nowhere/x.mcap"), "not a folder that exists")] {
            let e = check_record_path("--out", &dir, &r).unwrap_err();
            assert!(e.contains(why), "{e}");
        }
        // a folder the run makes (an ancestor of its own): as for `--record out/run.mcap` with
        // the default root out/rehearse on a fresh checkout
        let fresh = t.join("fresh");
        assert_eq!(check_record_path("--out-root", &fresh.join("rehearse"), &fresh.join("run.mcap")), Ok(()));
        // a loop of links is not inside: the recorder's own open then fails on it
        assert_eq!(check_record_path("--out", &dir, &t.join("loop1/x.csv")), Ok(()));
        // under a root: through `latest`, which will point at the new run, wherever it points
        // now (here: outside the root)
        let root = t.join("runs");
        fs::create_dir_all(root.join("20260101T000000Z")).unwrap();
        fs::create_dir_all(t.join("elsewhere/plant")).unwrap();
        std::os::unix::fs::symlink(t.join("elsewhere"), root.join("latest")).unwrap();
        for r in [root.join("latest/plant/plant.csv"), t.join("alias/../runs/latest/summary.json")] {
            assert!(check_record_path("--out-root", &root, &r).unwrap_err().contains("new run's folder"), "{}", r.display());
        }
        assert!(check_record_path("--out-root", &root, &root.join("20260101T000000Z/plant/plant.csv")).unwrap_err().contains("inside --out-root"));
        assert_eq!(check_record_path("--out-root", &root, &root.join("all.mcap")), Ok(()));
    }

    /// A bind mount of the run's folder is the folder (same device and inode), whatever its
    /// path says. Needs the right to mount (root, as the two-host tests): without it, it says
    /// so and checks nothing.
    #[test]
    fn a_recording_through_a_bind_mount_of_the_run_folder_is_inside_it() {
        use std::ffi::CString;
        use std::os::unix::ffi::OsStrExt;
        let t = testkit::TempDir::new("record-bind");
        let (dir, mnt) = (t.join("run"), t.join("mnt"));
        fs::create_dir_all(&dir).unwrap();
        fs::create_dir_all(&mnt).unwrap();
        let c = |p: &Path| CString::new(p.as_os_str().as_bytes()).unwrap();
        let (src, dst) = (c(&dir), c(&mnt));
        // SAFETY: mount(2) with valid NUL-terminated paths and no data
        if unsafe { libc::mount(src.as_ptr(), dst.as_ptr(), std::ptr::null(), libc::MS_BIND, std::ptr::null()) } != 0 {
            eprintln!("not checked: cannot bind-mount here ({})", std::io::Error::last_os_error());
            return;
        }
        struct Unmount(CString);
        impl Drop for Unmount {
            fn drop(&mut self) {
                // SAFETY: umount2(2) of the mount this test made
                unsafe { libc::umount2(self.0.as_ptr(), libc::MNT_DETACH) };
            }
        }
        let _unmount = Unmount(dst);
        let e = check_record_path("--out", &dir, &mnt.join("summary.json")).unwrap_err();
        assert!(e.contains("inside --out"), "{e}");
        assert_eq!(check_record_path("--out", &dir, &mnt.join("loop.mcap")), Ok(()));
    }

    #[test]
    fn an_earlier_run_is_recognised_and_replacing_it_keeps_foreign_files() {
        let t = testkit::TempDir::new("outputs");
        let dir = t.join("run");
        fs::create_dir_all(dir.join("plant")).unwrap();
        fs::create_dir_all(dir.join(format!("{PLANT_SIDE}.2"))).unwrap();
        assert_eq!(earlier_run(&dir).as_deref(), Some("plant"));
        for f in ["summary.json", "xy.png", "solve_us.hist.txt", "solve_us.hgrm", "notes.txt"] {
            fs::write(dir.join(f), "x").unwrap();
        }
        fs::create_dir(dir.join("mine.png")).unwrap();
        assert_eq!(earlier_run(&dir).as_deref(), Some("summary.json"));
        remove_run(&dir);
        assert_eq!(earlier_run(&dir), None);
        let mut left: Vec<String> = fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
        left.sort();
        assert_eq!(left, ["mine.png", "notes.txt"]);
    }
}
