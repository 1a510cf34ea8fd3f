//! What every binary's command line shares: the value parser of a named choice (its names
//! listed by `--help`, anything else refused by clap with exit 2 naming the option) and the
//! exit-code list each `--help` ends with, and the configuration options (`--config`,
//! `--formulation`, ...) that the controller's commands and `rehearse` share.

use std::ffi::OsString;
use std::path::PathBuf;

use clap::builder::{PossibleValuesParser, TypedValueParser};
use clap::error::ErrorKind;
use clap::{Args, Parser};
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

/// The time scales a realtime run accepts (`--time-scale` of `plant`, `rehearse` and
/// `controller offline`): at most 1000 wall-clock periods per plant period, so a period's
/// schedule and every timeout derived from it stay far inside their integer and timeout ranges.
pub const TIME_SCALE_MIN: f64 = 1e-3;
pub const TIME_SCALE_MAX: f64 = 1000.0;

/// `option`'s time scale must be finite and in [[`TIME_SCALE_MIN`], [`TIME_SCALE_MAX`]].
pub fn check_time_scale(option: &'static str, v: f64) -> Result<(), BadOption> {
    if v.is_finite() && (TIME_SCALE_MIN..=TIME_SCALE_MAX).contains(&v) {
        Ok(())
    } else {
        Err(BadOption { option, message: format!("{v:?} must be in [{TIME_SCALE_MIN}, {TIME_SCALE_MAX}] (plant time per wall-clock time)") })
    }
}

/// This process's command line parsed as `C`, exiting as clap does on bad usage (exit 2;
/// `--help` and `--version` exit 0). clap's own message for a text option given bytes that
/// are not UTF-8 names no option; this one names it.
pub fn parse_command_line<C: Parser>() -> C {
    let args: Vec<OsString> = std::env::args_os().collect();
    match try_parse::<C>(&args) {
        Ok(cli) => cli,
        Err(e) if e.kind() == ErrorKind::InvalidUtf8 => {
            let why = not_utf8_argument::<C>(&args).unwrap_or_else(|| "an argument is not UTF-8".into());
            eprintln!("error: {why}\n\nFor more information, try '--help'.");
            std::process::exit(2);
        }
        Err(e) => e.exit(),
    }
}

/// `args` parsed as `C`, with a value that looks like a negative number taken as a value in every
/// (sub)command: `--spin-us -1` is then refused by the option's own parser, naming the option,
/// instead of as an "unexpected argument '-1'" that names none.
pub fn try_parse<C: Parser>(args: &[OsString]) -> Result<C, clap::Error> {
    fn negative_numbers_are_values(cmd: clap::Command) -> clap::Command {
        let names: Vec<String> = cmd.get_subcommands().map(|s| s.get_name().to_string()).collect();
        names.iter().fold(cmd.allow_negative_numbers(true), |cmd, name| cmd.mut_subcommand(name, negative_numbers_are_values))
    }
    let mut matches = negative_numbers_are_values(C::command()).try_get_matches_from(args)?;
    C::from_arg_matches_mut(&mut matches).map_err(|e| e.format(&mut C::command()))
}

/// Which argument of `args` clap refuses for not being UTF-8, named by its option: the first
/// non-UTF-8 argument whose parse still fails so with every other one made UTF-8 (path
/// options take any bytes, so the first such argument need not be the one refused).
fn not_utf8_argument<C: Parser>(args: &[OsString]) -> Option<String> {
    let lossy = |a: &OsString| OsString::from(a.to_string_lossy().into_owned());
    let culprit = (1..args.len()).filter(|&i| args[i].to_str().is_none()).find(|&i| {
        let others_utf8: Vec<OsString> = args.iter().enumerate().map(|(j, a)| if j == i { a.clone() } else { lossy(a) }).collect();
        try_parse::<C>(&others_utf8).is_err_and(|e| e.kind() == ErrorKind::InvalidUtf8)
    })?;
    let text = args[culprit].to_string_lossy();
    let previous = args[culprit - 1].to_str().filter(|p| p.starts_with('-') && culprit > 1);
    Some(match (text.split_once('='), previous) {
        (Some((option, value)), _) if option.starts_with("--") && option.is_ascii() => format!("{option}: {value:?} is not UTF-8; give it in UTF-8"),
        (_, Some(option)) => format!("{option}: {text:?} is not UTF-8; give it in UTF-8"),
        _ => format!("argument {culprit} ({text:?}) is not UTF-8; give it in UTF-8"),
    })
}

/// The end of every binary's `--help` (`after_help`): what each exit code means, the same in
/// every binary (README, *Exit codes*; docs/faults.md per binary).
pub const EXIT_CODES: &str = "\
Exit codes (the same in every labmate binary):
  0        completed (also after faults it handled); the bridge: stopped by a signal
           (SIGINT, SIGTERM, SIGHUP) or --max-runtime-s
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
  128 + n  stopped by signal n (130 SIGINT, 143 SIGTERM, 129 SIGHUP unless ignored as by
           nohup), outputs written";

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

    #[derive(Parser)]
    struct Paths {
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        prefix: Option<String>,
        #[arg(long)]
        meta: Option<String>,
    }

    fn os(args: &[&[u8]]) -> Vec<OsString> {
        use std::os::unix::ffi::OsStringExt;
        args.iter().map(|a| OsString::from_vec(a.to_vec())).collect()
    }

    #[test]
    fn a_text_option_given_bytes_that_are_not_utf8_is_named_not_a_path_option_before_it() {
        let args = os(&[b"t", b"--out", b"/tmp/\xff", b"--prefix", b"ab\xfe", b"--meta", b"ok"]);
        assert_eq!(Paths::try_parse_from(&args).err().map(|e| e.kind()), Some(ErrorKind::InvalidUtf8));
        let why = not_utf8_argument::<Paths>(&args).unwrap();
        assert!(why.starts_with("--prefix: ") && why.contains("not UTF-8"), "{why}");
        let args = os(&[b"t", b"--meta=\xffx"]);
        let why = not_utf8_argument::<Paths>(&args).unwrap();
        assert!(why.starts_with("--meta: ") && why.contains("not UTF-8"), "{why}");
        // a path option takes any bytes: nothing to name
        assert!(Paths::try_parse_from(os(&[b"t", b"--out", b"\xff"])).is_ok());
        assert_eq!(not_utf8_argument::<Paths>(&os(&[b"t", b"--out", b"\xff"])), None);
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
