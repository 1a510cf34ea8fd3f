//! Figures of the runs, for the controller's offline simulation and the launcher's report:
//! PNG line charts, latency percentile plots and histograms (plotters, bitmap backend, no system font lookup beyond
//! fontconfig); and the live status line of long work.
pub mod latency;
pub mod plots;
pub mod progress;
pub mod scatter;
pub mod style;
