//! `[assurance]`: the thresholds of the run-time check that the rig is inside the design
//! polytope (the controller's `assurance` module applies them; docs/assurance.md explains
//! each and how its default was chosen).

use serde::{Deserialize, Serialize};

use crate::config_error::ConfigError;

/// Longest decrease window (the N-of-M window is a 64-bit mask).
pub const MAX_WINDOW: u32 = 64;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct AssuranceConfig {
    /// Run the monitor and the estimator (columns and summary keys are written either way,
    /// empty when off).
    pub enabled: bool,
    /// A step violates the decrease when its margin exceeds this fraction of the required
    /// decrease e' Q1 e + u' R u (0: any excess; the linearisation error is measured in
    /// docs/assurance.md).
    pub decrease_tolerance: f64,
    /// Steps whose required decrease is below this are not judged (the noise floor: near
    /// the reference, measurement noise dominates the error).
    pub min_decrease: f64,
    /// Steps farther from the reference than this (position error, m; heading error, rad) are
    /// not judged: there the linearised model the certificate is for is far from the robot
    /// (docs/assurance.md measures the margin against the error).
    pub judge_within_m: f64,
    pub judge_within_rad: f64,
    /// `outside_design` by decrease: `violations` judged violations among the last `window`
    /// samples.
    pub window: u32,
    pub violations: u32,
    /// Forgetting factor of the recursive least-squares estimates (0 < lambda <= 1; the
    /// effective window is 1 / (1 - lambda) steps).
    pub forgetting: f64,
    /// `outside_design` by estimate: the estimate lies beyond the design interval by more
    /// than `estimate_sigmas` standard errors plus `estimate_margin` x the interval's bound.
    pub estimate_sigmas: f64,
    pub estimate_margin: f64,
    /// Effective samples an estimate needs before it is judged.
    pub min_samples: f64,
    /// The event clears after this many steps in a row with neither cause.
    pub clear_steps: u32,
}

impl Default for AssuranceConfig {
    fn default() -> Self {
        AssuranceConfig {
            enabled: true,
            decrease_tolerance: 0.2,
            min_decrease: 1e-3,
            judge_within_m: 0.5,
            judge_within_rad: 0.5,
            window: 20,
            violations: 10,
            forgetting: 0.98,
            estimate_sigmas: 4.0,
            estimate_margin: 0.02,
            min_samples: 10.0,
            clear_steps: 50,
        }
    }
}

impl AssuranceConfig {
    /// Checks every key, naming it.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let num = |field: &str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err(ConfigError::new(format!("assurance.{field}"), format!("{v} must be in [{lo}, {hi}]")))
            }
        };
        num("decrease_tolerance", self.decrease_tolerance, 0.0, 1e6)?;
        num("min_decrease", self.min_decrease, 0.0, 1e12)?;
        num("judge_within_m", self.judge_within_m, 0.0, 1e6)?;
        num("judge_within_rad", self.judge_within_rad, 0.0, 10.0)?;
        num("estimate_sigmas", self.estimate_sigmas, 0.0, 1e3)?;
        num("estimate_margin", self.estimate_margin, 0.0, 10.0)?;
        num("min_samples", self.min_samples, 2.0, 1e9)?;
        if !(self.forgetting.is_finite() && self.forgetting > 0.0 && self.forgetting <= 1.0) {
            return Err(ConfigError::new("assurance.forgetting", format!("{} must be in (0, 1]", self.forgetting)));
        }
        if self.forgetting < 1.0 && self.min_samples >= 1.0 / (1.0 - self.forgetting) {
            return Err(ConfigError::new(
                "assurance.min_samples",
                format!("{} can never be reached with forgetting {} (at most {:.1} effective samples)", self.min_samples, self.forgetting, 1.0 / (1.0 - self.forgetting)),
            ));
        }
        if self.window == 0 || self.window > MAX_WINDOW {
            return Err(ConfigError::new("assurance.window", format!("{} must be in 1..={MAX_WINDOW}", self.window)));
        }
        if self.violations == 0 || self.violations > self.window {
            return Err(ConfigError::new("assurance.violations", format!("{} must be in 1..=assurance.window ({})", self.violations, self.window)));
        }
        if self.clear_steps == 0 || self.clear_steps > 1_000_000 {
            return Err(ConfigError::new("assurance.clear_steps", format!("{} must be in 1..=1000000", self.clear_steps)));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    #[test]
    fn defaults_are_valid_and_every_bad_key_is_named() {
        AssuranceConfig::default().validate().unwrap();
        let bad = [
            ("forgetting = 0.0", "assurance.forgetting"),
            ("forgetting = 1.5", "assurance.forgetting"),
            ("window = 65", "assurance.window"),
            ("window = 0", "assurance.window"),
            ("violations = 30", "assurance.violations"),
            ("decrease_tolerance = -1.0", "assurance.decrease_tolerance"),
            ("estimate_sigmas = nan", "assurance.estimate_sigmas"),
            ("min_samples = 60.0", "assurance.min_samples"),
            ("clear_steps = 0", "assurance.clear_steps"),
            ("colour = 1", "assurance.colour"),
        ];
        for (line, field) in bad {
            let err = Config::from_toml(&format!("[assurance]\n{line}\n")).unwrap_err();
            assert_eq!(err.field, field, "{line}: {err}");
        }
        let c = Config::from_toml("[assurance]\nenabled = false\nwindow = 64\nviolations = 64\n").unwrap();
        assert!(!c.assurance.enabled && c.assurance.window == 64);
    }
}
