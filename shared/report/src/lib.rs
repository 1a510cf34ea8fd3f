//! Figures of the runs, for the controller's offline simulation and the launcher's report:
//! PNG line charts, latency percentile plots and histograms (plotters, bitmap backend, no system font lookup beyond
//! fontconfig); and the live status line of long work.
pub mod latency;
pub mod plots;
pub mod progress;
pub mod scatter;
pub mod style;

use std::path::{Path, PathBuf};

/// A figure that could not be drawn or written: the file and the drawing library's reason.
#[derive(Debug, thiserror::Error)]
#[error("{}: {detail}", path.display())]
pub struct PlotError {
    pub path: PathBuf,
    pub detail: String,
}

impl PlotError {
    pub(crate) fn new(path: &Path, detail: &dyn std::fmt::Display) -> PlotError {
        PlotError { path: path.to_path_buf(), detail: detail.to_string() }
    }
}

/// Draws a figure with `draw` into a new file in a private folder beside `path`, then renames
/// it over `path`: whatever is at `path` (an earlier figure, a symbolic or hard link to someone
/// else's file) is replaced, never written through, and a failed drawing leaves no partial
/// figure. Errors name `path`.
pub(crate) fn placed(path: &Path, draw: impl FnOnce(&Path) -> Result<(), PlotError>) -> Result<(), PlotError> {
    static FOLDERS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let parent = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().ok_or_else(|| PlotError::new(path, &"not a file name"))?;
    let n = FOLDERS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let dir = parent.join(format!(".figure-{}-{n}", std::process::id()));
    // a new folder (create_dir refuses anything already there, links included): the file
    // drawn into it is a new file of ours
    std::fs::create_dir(&dir).map_err(|e| PlotError::new(path, &e))?;
    let tmp = dir.join(name);
    let drawn = draw(&tmp)
        .map_err(|e| PlotError { path: path.to_path_buf(), detail: e.detail })
        .and_then(|()| std::fs::rename(&tmp, path).map_err(|e| PlotError::new(path, &e)));
    let _ = std::fs::remove_file(&tmp);
    let _ = std::fs::remove_dir(&dir);
    drawn
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_figure_replaces_a_link_at_its_path_and_leaves_the_linked_files_alone() {
        let dir = std::env::temp_dir().join(format!("report-placed-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let precious = dir.join("precious.txt");
        std::fs::write(&precious, "keep\n").unwrap();
        std::os::unix::fs::symlink(&precious, dir.join("sym.png")).unwrap();
        std::fs::hard_link(&precious, dir.join("hard.png")).unwrap();
        let series = [plots::Series { label: "a".into(), points: vec![(0.0, 0.0), (1.0, 1.0)], dashed: false, color: &plots::PALETTE[0] }];
        for name in ["sym.png", "hard.png", "new.png"] {
            plots::line_chart(&dir.join(name), "t", "x", "y", &series, false, false).unwrap();
            let md = std::fs::symlink_metadata(dir.join(name)).unwrap();
            assert!(md.file_type().is_file() && md.len() > 1000, "{name}: a figure of its own");
        }
        assert_eq!(std::fs::read_to_string(&precious).unwrap(), "keep\n");
        let mut left: Vec<String> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
        left.sort();
        assert_eq!(left, ["hard.png", "new.png", "precious.txt", "sym.png"], "no drawing folder left behind");
        // a failed drawing names the figure's path and leaves nothing
        let e = placed(&dir.join("fail.png"), |_| Err(PlotError::new(Path::new("elsewhere"), &"broken"))).unwrap_err();
        assert_eq!(e.path, dir.join("fail.png"));
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 4);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
