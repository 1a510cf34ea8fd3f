//! What every binary's command line shares: the value parser of a named choice (its names
//! listed by `--help`, anything else refused by clap with exit 2 naming the option) and the
//! exit-code list each `--help` ends with, and the configuration options (`--config`,
//! `--formulation`, ...) that the controller's commands and `rehearse` share.

use std::path::PathBuf;

use clap::builder::{PossibleValuesParser, TypedValueParser};
use clap::Args;
use shared::choice::Choice;
use shared::config::{Config, ConfigError, Formulation, ReferenceKind, VertexSet};

/// clap's parser for `T`: `--help` lists [`Choice::ALL`]'s names, any other value is refused
/// (exit 2, the message names the option and the possible values).
pub fn choice<T: Choice>() -> impl TypedValueParser<Value = T> {
    PossibleValuesParser::new(T::ALL.iter().map(|c| c.name())).map(|s| T::parse(&s).expect("clap passes only listed names"))
}

/// An option whose value is refused (bad input, exit 2), naming the option.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{option}: {message}")]
pub struct BadOption {
    pub option: &'static str,
    pub message: String,
}

/// `option`'s value `v` must be finite, > `lo_excl` and <= `hi_incl`.
pub fn check_range(option: &'static str, v: f64, lo_excl: f64, hi_incl: f64) -> Result<(), BadOption> {
    if v.is_finite() && v > lo_excl && v <= hi_incl {
        Ok(())
    } else {
        Err(BadOption { option, message: format!("{v} must be > {lo_excl} and <= {hi_incl}") })
    }
}

/// The end of every binary's `--help` (`after_help`): what each exit code means, the same in
/// every binary (README, *Exit codes*; docs/faults.md per binary).
pub const EXIT_CODES: &str = "\
Exit codes (the same in every labmate binary):
  0        completed (also after faults it handled); the bridge: stopped by SIGINT/SIGTERM
           or --max-runtime-s
  1        failure: I/O, IPC, a failed process, a refused real-time request with --strict-rt
           (the message names the file or cause)
  2        bad input: an option, the configuration, a file, a prefix or folder in use (the
           message names the option or field)
  3        no peer appeared in time
  4        the peer was lost mid-run and did not return, or the plant aborted its run
  5        a check the run was asked to enforce failed, after every output was written:
           controller run --on-outside-design exit (the rig left the design polytope),
           rehearse --criteria (a bound failed or names a figure the run lacks)
  6        bridge: the other bridge speaks another sample contract (refused peer)
  9        an injected --fault exit (tests)
  128 + n  stopped by signal n (130 SIGINT, 143 SIGTERM), outputs written";

/// The configuration file and the choices the command line overrides in it.
#[derive(Args, Clone, Debug)]
pub struct ConfigArgs {
    /// TOML configuration file (defaults: the paper's scenario).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Error model of the polytope.
    #[arg(long, value_parser = choice::<Formulation>())]
    pub formulation: Option<Formulation>,
    /// How alpha/beta intervals become vertices (ignored by `printed`).
    #[arg(long, value_parser = choice::<VertexSet>())]
    pub vertices: Option<VertexSet>,
    /// Reference trajectory.
    #[arg(long, value_parser = choice::<ReferenceKind>())]
    pub reference: Option<ReferenceKind>,
    /// Simulated duration in seconds.
    #[arg(long, allow_hyphen_values = true)]
    pub duration: Option<f64>,
}

impl ConfigArgs {
    /// The configuration file (or the defaults) with the overrides applied; the caller applies
    /// its own and validates.
    pub fn load(&self) -> Result<Config, ConfigError> {
        let mut config = match &self.config {
            Some(path) => crate::files::load_config(path)?,
            None => Config::default(),
        };
        config.apply_choices(self.formulation, self.vertices, self.reference);
        if let Some(d) = self.duration {
            if !(d.is_finite() && d > 0.0) {
                return Err(ConfigError::new("--duration", format!("{d} must be > 0 and finite")));
            }
            config.simulation.duration_s = d;
        }
        Ok(config)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;
    use shared::choice::SolverKind;

    #[derive(Parser)]
    struct Cli {
        #[arg(long, value_parser = choice::<SolverKind>(), default_value_t = SolverKind::Clarabel)]
        solver: SolverKind,
    }

    #[test]
    fn a_choice_takes_its_names_and_refuses_others_naming_the_option() {
        assert_eq!(Cli::try_parse_from(["t", "--solver", "ipm"]).unwrap().solver, SolverKind::Ipm);
        assert_eq!(Cli::try_parse_from(["t"]).unwrap().solver, SolverKind::Clarabel);
        let e = Cli::try_parse_from(["t", "--solver", "IPM"]).err().unwrap();
        assert_eq!(e.exit_code(), 2);
        let text = e.to_string();
        assert!(text.contains("--solver") && text.contains("clarabel-rebuild") && text.contains("ipm"), "{text}");
    }
}
