//! The recording format of the loop's sample streams (MCAP, JSON with `jsonschema`, optional
//! raw payloads), its writer and its reader. The `recorder` binary writes it; `controller
//! replay` reads it; when a polling recorder looks for samples ([`rhythm`]). See
//! docs/recording.md.

pub mod file;
pub mod format;
pub mod rhythm;

pub use file::{Recording, RecordingFile, RecordingSpec, ReadError, Stamped, WriteError};
