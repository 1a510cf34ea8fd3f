//! The controller's library: the control laws (the online RHC-LMI law, its asynchronous
//! form, the offline ellipsoid table), the deadline monitor, the run-time assurance, the
//! records (trajectory.csv, summaries), the offline closed loop and what is built on it
//! (campaigns, replay). The controller process itself (`controller run`) and `controller
//! bench` are the binary's own modules (`src/run.rs`, `src/bench/`), not part of this face.

// eprintln!/eprint! that never panic on a closed or hung-up standard error (runtime docs)
#[macro_use]
extern crate runtime;

pub mod assurance;
pub mod async_law;
pub mod campaign;
pub mod deadline;
pub mod law;
pub mod offline;
pub mod records;
pub mod replay;
pub mod schedule;
pub mod table;
