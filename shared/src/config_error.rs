//! The error of a configuration value, on its own so that the sections defined beside their
//! users (`assurance`) validate with it without importing the whole configuration.

use std::fmt;

/// A configuration error: which field, what was wrong, and the bound it broke.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    pub field: String,
    pub message: String,
}

impl ConfigError {
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        ConfigError { field: field.into(), message: message.into() }
    }
}

impl fmt::Display for ConfigError {
    /// A command-line option is named as given (`--mass-scale: ...`), a configuration key as
    /// one (`invalid configuration: robot.mass_kg: ...`).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.field.starts_with("--") {
            true => write!(f, "{}: {}", self.field, self.message),
            false => write!(f, "invalid configuration: {}: {}", self.field, self.message),
        }
    }
}

impl std::error::Error for ConfigError {}
