//! Where a rehearsal writes: `--out DIR` (refused when it holds an earlier run, unless
//! `--replace`), else a new folder per run under `--out-root` (default `out/rehearse`).

use std::fs;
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
    let Some(dir) = &cli.out else {
        let root = cli.runs.out_root.clone().unwrap_or_else(|| DEFAULT_OUT_ROOT.into());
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
    if let Some(record) = &cli.record {
        if let Err(e) = check_record_path(dir, record) {
            claim.abandon();
            return Err(bad(e));
        }
    }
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

/// A `--record` file inside the run's folder must sit directly in it and end in `.mcap`:
/// anywhere else there it could be one of the run's own files (`plant/plant.csv`,
/// `summary.json`, a figure), which the run and the recorder would write over each other.
pub(crate) fn check_record_path(out: &Path, record: &Path) -> Result<(), String> {
    let Some(rel) = inside(out, record) else { return Ok(()) };
    let direct = rel.components().count() == 1;
    let name = rel.to_str().unwrap_or("");
    if direct && name.ends_with(".mcap") && !RUN_FILES.contains(&name) {
        return Ok(());
    }
    Err(format!(
        "--record {}: inside the run's folder {} where the run writes its own files; give a FILE.mcap directly in it or outside it",
        record.display(),
        out.display()
    ))
}

/// `path` relative to the folder `dir` when it lies inside it: compared on canonical paths as
/// far as `path` exists, the rest taken lexically (a `..` after a folder the run creates later
/// is resolved as the kernel will then resolve it).
fn inside(dir: &Path, path: &Path) -> Option<std::path::PathBuf> {
    use std::path::{Component, PathBuf};
    let dir = fs::canonicalize(dir).ok()?;
    let abs = std::path::absolute(path).ok()?;
    let parts: Vec<Component> = abs.components().collect();
    let (mut full, known) = (1..=parts.len()).rev().find_map(|k| fs::canonicalize(parts[..k].iter().collect::<PathBuf>()).ok().map(|c| (c, k)))?;
    for part in &parts[known..] {
        match part {
            Component::ParentDir => {
                full.pop();
            }
            Component::CurDir => {}
            other => full.push(other),
        }
    }
    full.strip_prefix(&dir).ok().filter(|r| !r.as_os_str().is_empty()).map(|r| r.to_path_buf())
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
        std::os::unix::fs::symlink(&dir, t.join("alias")).unwrap();
        for ok in [t.join("loop.mcap"), dir.join("loop.mcap"), t.join("alias/x.mcap"), t.join("run/../other/plant/plant.csv")] {
            assert_eq!(check_record_path(&dir, &ok), Ok(()), "{}", ok.display());
        }
        // (controller/ does not exist yet: the run makes it later)
        let later = dir.join("controller/../trajectory.csv");
        for refused in [dir.join("plant/plant.csv"), dir.join("trajectory.csv"), dir.join("summary.json"), dir.join("new/x.mcap"), t.join("alias/plant/plant.csv"), later, dir.join("xy.png")] {
            let e = check_record_path(&dir, &refused).unwrap_err();
            assert!(e.starts_with("--record ") && e.contains("inside the run's folder"), "{e}");
        }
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
