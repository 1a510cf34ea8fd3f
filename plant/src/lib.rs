//! The plant process: integrates the full dynamic model with the true parameters.
//!
//! * [`model`]: the robot as a read / write / advance hardware interface (pure).
//! * [`torque`]: validation of received torque and the hold policy (pure).
//! * [`schedule`]: the realtime period schedule and absolute sleep.
//! * [`run`]: the lockstep and realtime loops around them.
//! * [`log`], [`summary`]: `plant.csv` (row by row), `summary.json`, histograms.
// eprintln!/eprint! that never panic on a closed or hung-up standard error (runtime docs)
#[macro_use]
extern crate runtime;

pub mod counts;
pub mod log;
pub mod model;
pub mod run;
pub mod schedule;
pub mod summary;
pub mod torque;
