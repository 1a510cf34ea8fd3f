//! The command line of `controller campaign` and the thin command around [`super::run_campaign`].

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use shared::config::Config;

use super::aggregate::Criteria;
use super::sample::{self, DelaySpan, Sampling, Space, Span, MAX_RUNS, SCALE_BOUNDS};
use super::{run_campaign, CampaignError, Plan, Progress, MAX_THREADS};
use crate::offline::{GainUpdate, LawChoice, LawKind, SolverKind};
use runtime::cli::ConfigArgs;

fn scale_span(s: &str) -> Result<Span, sample::SpanError> {
    let span = Span::parse(s)?;
    span.check_within(SCALE_BOUNDS.0, SCALE_BOUNDS.1)?;
    Ok(span)
}

fn five_non_negative(s: &str) -> Result<[f64; 5], String> {
    let parts: Vec<&str> = s.split(',').collect();
    if parts.len() != 5 {
        return Err(format!("'{s}' must be five comma-separated values for x, y, phi, v, omega"));
    }
    let mut v = [0.0; 5];
    for (slot, p) in v.iter_mut().zip(parts) {
        let x: f64 = p.trim().parse().map_err(|_| format!("'{p}' is not a number"))?;
        if !(x.is_finite() && (0.0..=1e3).contains(&x)) {
            return Err(format!("{x} must be in [0, 1e3]"));
        }
        *slot = x;
    }
    Ok(v)
}

fn run_count(s: &str) -> Result<usize, String> {
    let n: usize = s.parse().map_err(|_| format!("'{s}' is not a whole number"))?;
    if (1..=MAX_RUNS).contains(&n) { Ok(n) } else { Err(format!("{n} must be in 1..={MAX_RUNS}")) }
}

fn thread_count(s: &str) -> Result<usize, String> {
    let n: usize = s.parse().map_err(|_| format!("'{s}' is not a whole number"))?;
    if (1..=MAX_THREADS).contains(&n) { Ok(n) } else { Err(format!("{n} must be in 1..={MAX_THREADS}")) }
}

#[derive(Args)]
pub struct CampaignArgs {
    /// The configuration (`--config`: its [[simulation.cases]] are replaced by the
    /// campaign's) and the choices overridden in it.
    #[command(flatten)]
    config: ConfigArgs,
    /// online (the paper's law) or offline-table, as `controller offline`.
    #[arg(long, value_parser = runtime::cli::choice::<LawKind>(), default_value_t = LawKind::Online)]
    law: LawKind,
    /// LMI solver of the online law.
    #[arg(long, value_parser = runtime::cli::choice::<SolverKind>(), default_value_t = SolverKind::Ipm)]
    solver: SolverKind,
    /// With --law offline-table: the table written by `controller table`.
    #[arg(long)]
    table: Option<PathBuf>,
    /// With --law offline-table: nearest ellipsoid's gain only.
    #[arg(long)]
    no_interpolate: bool,
    /// Runs of random sampling (at most 100000).
    #[arg(long, value_parser = run_count)]
    runs: Option<usize>,
    /// Seed of the case draws and of every run's noise stream.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// random: independent uniform draws; grid: every combination of --grid-points values
    /// per ranged scale and every delay of the --input-delay range.
    #[arg(long, value_enum, default_value_t = Sampling::Random)]
    sampling: Sampling,
    /// With --sampling grid: points per ranged scale (ends included).
    #[arg(long, default_value_t = 10)]
    grid_points: usize,
    /// True mass as a multiple of nominal: LO..HI, or one value.
    #[arg(long, allow_hyphen_values = true, value_parser = scale_span, default_value = "0.5..2.5", value_name = "LO..HI")]
    mass_scale: Span,
    /// True inertia as a multiple of nominal: LO..HI, or one value.
    #[arg(long, allow_hyphen_values = true, value_parser = scale_span, default_value = "0.5..2.5", value_name = "LO..HI")]
    inertia_scale: Span,
    /// True wheel radius as a multiple of nominal: LO..HI, or one value.
    #[arg(long, allow_hyphen_values = true, value_parser = scale_span, default_value = "1", value_name = "LO..HI")]
    wheel_radius_scale: Span,
    /// True half axle as a multiple of nominal: LO..HI, or one value.
    #[arg(long, allow_hyphen_values = true, value_parser = scale_span, default_value = "1", value_name = "LO..HI")]
    half_axle_scale: Span,
    /// Half-widths of a uniform perturbation of z(0): x,y,phi,v,omega (m, m, rad, m/s, rad/s).
    #[arg(long, allow_hyphen_values = true, value_parser = five_non_negative, default_value = "0,0,0,0,0", value_name = "DX,DY,DPHI,DV,DOMEGA")]
    initial_perturbation: [f64; 5],
    /// Standard deviations of Gaussian measurement noise on x,y,phi,v,omega (seeded per run).
    #[arg(long, allow_hyphen_values = true, value_parser = five_non_negative, default_value = "0,0,0,0,0", value_name = "SX,SY,SPHI,SV,SOMEGA")]
    noise_sigma: [f64; 5],
    /// Input delay in whole periods: D or LO..HI (at most 100).
    #[arg(long, allow_hyphen_values = true, value_parser = DelaySpan::parse, default_value = "0", value_name = "D|LO..HI")]
    input_delay: DelaySpan,
    /// A run counts as settled when its error stays below 5 cm from at most this time (s).
    #[arg(long, allow_hyphen_values = true, default_value_t = 12.0)]
    settle_by_s: f64,
    /// Worker threads (default: every core this process may use; at most 256).
    #[arg(long, value_parser = thread_count)]
    threads: Option<usize>,
    /// Output directory.
    #[arg(long, default_value = "out/campaign")]
    out: PathBuf,
    /// No progress bar or status lines.
    #[arg(long)]
    quiet: bool,
}

impl CampaignArgs {
    fn config(&self) -> Result<Config, CampaignError> {
        // a field of the file is named as inside it; an option as itself
        let named = |e: shared::config::ConfigError| {
            let option = if e.field.starts_with("--") || self.config.config.is_none() { e.field.clone() } else { format!("--config ({})", e.field) };
            CampaignError::bad(option, e.message)
        };
        let config = self.config.load().map_err(named)?;
        config.validate().map_err(named)?;
        Ok(config)
    }

    /// Checks every option and prepares the law.
    pub fn plan(&self) -> Result<Plan, CampaignError> {
        let config = self.config()?;
        if self.law == LawKind::Online && self.table.is_some() {
            return Err(CampaignError::bad("--table", "needs --law offline-table"));
        }
        if !(self.settle_by_s.is_finite() && self.settle_by_s > 0.0) {
            return Err(CampaignError::bad("--settle-by-s", format!("{} must be > 0 and finite", self.settle_by_s)));
        }
        let space = Space {
            mass_scale: self.mass_scale,
            inertia_scale: self.inertia_scale,
            wheel_radius_scale: self.wheel_radius_scale,
            half_axle_scale: self.half_axle_scale,
            input_delay: self.input_delay,
            initial_perturbation: self.initial_perturbation,
        };
        let runs = match self.sampling {
            Sampling::Random => self.runs.unwrap_or(200),
            Sampling::Grid => {
                if self.runs.is_some() {
                    return Err(CampaignError::bad("--runs", "not used with --sampling grid (its size is --grid-points per ranged scale)"));
                }
                if !(2..=1000).contains(&self.grid_points) {
                    return Err(CampaignError::bad("--grid-points", format!("{} must be in 2..=1000", self.grid_points)));
                }
                let n = sample::run_count(&space, Sampling::Grid, 0, self.grid_points);
                if n > MAX_RUNS {
                    return Err(CampaignError::bad("--grid-points", format!("the grid has {n} points, at most {MAX_RUNS} runs are accepted")));
                }
                n
            }
        };
        self.check_cases(&config, &space, runs)?;
        let law = LawChoice::prepare(
            &config,
            self.law,
            config.controller.formulation,
            config.controller.vertices,
            self.solver,
            GainUpdate::Sync,
            !self.no_interpolate,
            self.table.as_deref(),
        )
        .map_err(|e| CampaignError::bad(if self.table.is_some() { "--table" } else { "--law" }, e.to_string()))?;
        let threads = self.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
        Ok(Plan {
            criteria: Criteria { settle_by_s: self.settle_by_s, u_max: config.limits.u_max },
            config,
            law,
            space,
            sampling: self.sampling,
            runs,
            grid_points: self.grid_points,
            seed: self.seed,
            noise_sigma: self.noise_sigma,
            threads,
            out: self.out.clone(),
            progress: if self.quiet { Progress::Quiet } else { Progress::Auto },
        })
    }

    /// Every drawn case must make a valid configuration (z(0) within the safety bounds, the
    /// folded scales in range): refused up front, naming the option that produced it.
    fn check_cases(&self, config: &Config, space: &Space, runs: usize) -> Result<(), CampaignError> {
        for case in sample::draw_cases(space, self.sampling, runs, self.grid_points, self.seed) {
            if let Err(e) = super::case_config(config, &case).validate() {
                let option = if e.field.starts_with("simulation.initial_state") { "--initial-perturbation" } else { "--wheel-radius-scale/--half-axle-scale" };
                return Err(CampaignError::bad(option, format!("run {} gives {e}", case.run)));
            }
        }
        Ok(())
    }
}

/// `controller campaign`.
pub fn command(args: CampaignArgs) -> ExitCode {
    // a stop ends the runs at their next step; the finished ones are written (run_campaign)
    runtime::signals::install();
    let result = args.plan().and_then(|plan| {
        if !args.quiet {
            eprintln!(
                "controller campaign: {} runs ({:?}, seed {}), {}, {} reference, {} thread(s) -> {}",
                plan.runs,
                plan.sampling,
                plan.seed,
                plan.law.label(),
                plan.config.reference.kind.name(),
                plan.threads,
                plan.out.display()
            );
        }
        run_campaign(&plan).map(|r| (plan, r))
    });
    match result {
        Ok((plan, super::CampaignEnd { outcome, timing, stopped_by_signal })) => {
            let share = |s: Option<f64>| s.map_or("-".into(), |v| format!("{:.1} %", 100.0 * v));
            println!(
                "inside the design polytope: {} runs, settled by {} s: {} ({}), ||u|| <= u_max: {}, outside_design raised: {}",
                outcome.inside.runs,
                plan.criteria.settle_by_s,
                outcome.inside.settled,
                share(outcome.inside.share_settled),
                outcome.inside.input_bound_held,
                outcome.inside.outside_design_detected
            );
            println!(
                "outside: {} runs, settled: {} ({}), outside_design raised: {}",
                outcome.outside.runs,
                outcome.outside.settled,
                share(outcome.outside.share_settled),
                outcome.outside.outside_design_detected
            );
            if stopped_by_signal.is_some() {
                println!("stopped by a signal after {} runs in {:.1} s; wrote {}/campaign.csv, campaign.json (the finished runs), no figures", outcome.runs, timing.wall_s, plan.out.display());
            } else {
                println!("{} runs in {:.1} s on {} thread(s); wrote {}/campaign.csv, campaign.json, figures", outcome.runs, timing.wall_s, timing.threads, plan.out.display());
            }
            // a signal during the figures still ends with its code, every output written
            match runtime::signals::stop_requested() {
                true => ExitCode::from(runtime::signals::exit_code()),
                false => ExitCode::SUCCESS,
            }
        }
        Err(e) => {
            eprintln!("controller campaign: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}
