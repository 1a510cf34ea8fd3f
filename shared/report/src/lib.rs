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
