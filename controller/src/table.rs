//! The off-line ellipsoid table of Wan & Kothare (2003, Automatica 39, "An efficient
//! off-line formulation of robust model predictive control using linear matrix
//! inequalities"): a second control law that needs no solver on line.
//!
//! # Off line ([`EllipsoidTable::build`])
//!
//! Level i = 1..N has a scale s_i (geometric, `largest_scale` down to `smallest_scale`) and the
//! states x_i^m = s_i d_m for every direction d_m of [`TableOptions::directions`] (by default
//! one ray: the paper's initial error e(0) = [4, 0, -pi/3, -2, 1] in the reference-frame
//! coordinates). For each level the Kothare problem of Theorem 1 is solved, with the same
//! blocks as [`lmi::problem`]: (16) for every x_i^m, (13) and (12) at every vertex, plus for
//! i >= 2 the nesting block Q_{i-1} - Q_i - eps_i I >= 0 with
//! eps_i = `nest_margin` * lambda_min(Q_{i-1}), so the ellipsoids
//! E_i = {x : x' Q_i^-1 x <= 1} are strictly nested (E_i inside E_{i-1}).
//!
//! The problem is solved in scaled variables (Q, Y, gamma) = s_i^2 (Q~, Y~, gamma~): every
//! block is homogeneous in (Q, Y, gamma) except the constants of (16) and (13), so this is the
//! same problem with x = d_m and u~max / s_i (a congruence of each block), and it keeps the
//! numbers of order one at small scales, where clarabel's absolute tolerances would otherwise
//! dominate. F_i = Y_i Q_i^-1 = Y~ Q~^-1.
//!
//! Every entry is verified ([`lmi::problem::verify`]) in both the scaled and the original
//! variables, for every x_i^m, plus the nesting block; Q_{i-1} - Q_i must also be strictly
//! positive definite (so e' Q_i^-1 e is increasing in i and the on-line search may bisect).
//! The same checks run again on [`EllipsoidTable::load`].
//!
//! Per entry i < N, Wan-Kothare's condition (positive definite at every vertex j, P = Q^-1)
//! P_i - (A_j + B_j F_{i+1})' P_i (A_j + B_j F_{i+1}) is checked and recorded; interpolation
//! between i and i+1 is used only where it holds (their theorem: then the interpolated law is
//! stabilising).
//!
//! # On line ([`EllipsoidTable::lookup`], allocation-free)
//!
//! i = the largest index with e' P_i e <= 1 (the smallest ellipsoid containing e), found by
//! bisection (valid because the table is strictly nested). The gain is F_i; with
//! interpolation, the Wan-Kothare law F = lambda F_i + (1 - lambda) F_{i+1} with lambda from
//! e' (lambda P_i + (1 - lambda) P_{i+1}) e = 1. That equation is linear in lambda, so it is
//! solved in closed form: lambda = (b - 1) / (b - a), a = e' P_i e <= 1 < b = e' P_{i+1} e.
//! The input bound needs no extra condition: LMI (13) gives ||F_i e||^2 <= u~max^2 e' P_i e,
//! so ||F e|| <= u~max (lambda sqrt(a) + (1 - lambda) sqrt(b)) <= u~max sqrt(lambda a +
//! (1 - lambda) b) = u~max (concavity of sqrt). Outside E_1 the law applies F_1 and says so
//! (`inside = false`).
//!
//! # Default levels ([`TableOptions::from_config`])
//!
//! One ray through the paper's e(0), 32 levels, s_1 = 1.5 down to s_32 = 1e-3 (ratio 0.79).
//! s_1 = 1.5 rather than 1: with s_1 = 1, e(0) is on the boundary of E_1 and the nonlinear
//! plant takes e(k) outside E_1 for the first 1.5-2.4 s of the paper's scenario; with 1.5 the
//! run stays inside (max e' P_1 e about 0.56). Below s of about 5e-3 LMI (13) is inactive and
//! the levels are scaled copies of one ellipsoid with the same gain.
//!
//! # Scope
//!
//! Only the `reference-frame` formulation: its A and B are constant for a reference of
//! constant (v_d, omega_d) (the paper's circle, or a straight line at constant speed), where
//! also u_d = 0 and u~max = u_max. `frozen-heading` (A depends on the measured heading) and
//! `printed` (infeasible) are refused with [`TableError::UnsupportedFormulation`].

// `!(x <= bound)` is deliberate throughout: it is true for NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use std::fmt;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::time::{Duration, Instant};

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use heapless::Vec as HVec;
use nalgebra::{Matrix2, Matrix2x5, Matrix5, Vector5};
use serde::{Deserialize, Serialize};
use shared::config::{Config, Formulation, VertexSet};
use shared::model::{InputGains, State};
use shared::reference::{Reference, ReferencePoint};

use lmi::clarabel_solver::svec_index;
use lmi::formulation::{empty_problem, fill_problem, model_error, world_error, ModelSpec};
use crate::law::{bound_input, ControlLaw, ControlOutput, GainSource};
use lmi::problem::{q_index, verify, BlockLmi, LmiSolution, ProblemData, Vertex, MAX_VERTICES, N, N_VARS};
use lmi::solver::SolveStatus;
use runtime::signals::Stopped;

/// Capacity of the table (levels).
pub const MAX_ENTRIES: usize = 64;
/// Capacity of the direction set.
pub const MAX_DIRECTIONS: usize = 8;
/// File format tag and version written by [`EllipsoidTable::save`].
pub const FILE_FORMAT: &str = "labmate-ellipsoid-table";
pub const FILE_VERSION: u32 = 1;

// ---------------------------------------------------------------------------------------
// Errors
// ---------------------------------------------------------------------------------------

#[derive(Debug, Clone, PartialEq)]
pub enum TableError {
    /// Only the reference-frame formulation has constant A, B.
    UnsupportedFormulation(Formulation),
    /// The reference does not have constant (v_d, omega_d), or differs from the table's.
    Reference(String),
    InvalidOptions(String),
    /// The level's SDP was not solved (clarabel's status, or a contained panic).
    SolveFailed { level: usize, status: String },
    /// An entry failed verification (at build or at load).
    VerificationFailed { level: usize, detail: String },
    /// A loaded table was built for a different model spec.
    SpecMismatch { field: &'static str, table: String, spec: String },
    Io(String),
    Format(String),
    /// The build was stopped by its caller (`on_level`) after `levels` levels.
    Stopped { levels: usize },
}

impl fmt::Display for TableError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TableError::UnsupportedFormulation(form) => write!(
                f,
                "the ellipsoid table supports only the reference-frame formulation (constant A, B for a constant-velocity reference); got {}",
                form.name()
            ),
            TableError::Reference(m) => write!(f, "ellipsoid table reference: {m}"),
            TableError::InvalidOptions(m) => write!(f, "ellipsoid table options: {m}"),
            TableError::SolveFailed { level, status } => write!(
                f,
                "ellipsoid table level {level}: SDP not solved ({status}); the configuration's limits.u_max, [uncertainty] intervals and initial error set its LMIs: one of them leaves no solution the solver finds"
            ),
            TableError::VerificationFailed { level, detail } => {
                write!(f, "ellipsoid table level {level}: verification failed: {detail}")
            }
            TableError::SpecMismatch { field, table, spec } => write!(
                f,
                "ellipsoid table was built for a different model: {field} is {table} in the table but {spec} in the configuration"
            ),
            TableError::Io(m) => write!(f, "ellipsoid table file: {m}"),
            TableError::Format(m) => write!(f, "ellipsoid table file format: {m}"),
            TableError::Stopped { levels } => write!(f, "ellipsoid table: stopped after {levels} level(s), nothing written"),
        }
    }
}

impl std::error::Error for TableError {}

impl TableError {
    /// 2 (bad input: the configuration or the file), or the stop signal's code when a signal
    /// ended the build.
    pub fn exit_code(&self) -> u8 {
        match self {
            TableError::Stopped { .. } => runtime::signals::exit_code(),
            _ => 2,
        }
    }
}

// ---------------------------------------------------------------------------------------
// Build inputs
// ---------------------------------------------------------------------------------------

/// The reference the table is valid for: constant v_d and omega_d (so u_d = 0).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TableReference {
    pub v_d: f64,
    pub omega_d: f64,
}

impl TableReference {
    /// The paper's circle: v_d = 2 m/s, omega_d = -1 rad/s.
    pub const PAPER: TableReference = TableReference { v_d: 2.0, omega_d: -1.0 };

    /// (v_d, omega_d) of a reference whose velocities are constant; None otherwise.
    pub fn of(reference: &Reference) -> Option<TableReference> {
        match *reference {
            Reference::Circle { radius_m, angular_rate_rad_s } => {
                Some(TableReference { v_d: radius_m * angular_rate_rad_s, omega_d: -angular_rate_rad_s })
            }
            Reference::Line { speed_m_s, speed_variation_m_s, variation_rate_rad_s, .. } => {
                (speed_variation_m_s == 0.0 || variation_rate_rad_s == 0.0)
                    .then_some(TableReference { v_d: speed_m_s, omega_d: 0.0 })
            }
            Reference::FigureEight { .. } => None,
        }
    }
}

/// How the levels are chosen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TableOptions {
    /// Directions d_m in the formulation's coordinates; level i's ellipsoid contains s_i d_m
    /// for every m. The first is the paper's e(0) by default.
    pub directions: Vec<[f64; 5]>,
    /// Number of levels N (at most [`MAX_ENTRIES`]).
    pub levels: usize,
    /// s_1 (> 1 leaves room around e(0) for what the linear model does not predict).
    pub largest_scale: f64,
    /// s_N; the s_i are geometric from s_1 down to s_N.
    pub smallest_scale: f64,
    /// eps_i = nest_margin * lambda_min(Q_{i-1}) in Q_{i-1} - Q_i >= eps_i I.
    pub nest_margin: f64,
    /// Scaled-eigenvalue tolerance of the verification (as `controller.verify_tolerance`).
    pub verify_tolerance: f64,
}

impl TableOptions {
    /// One ray through the configuration's initial error (the paper's
    /// e(0) = [4, 0, -pi/3, -2, 1] by default), 32 levels from 1.5 e(0) down to e(0) / 1000.
    /// (An initial state equal to the reference gives a zero direction, refused by build.)
    pub fn from_config(config: &Config, formulation: Formulation) -> TableOptions {
        let reference = config.reference.reference().at(0.0);
        let e_world = world_error(&config.simulation.initial_state(), &reference.z);
        let e = model_error(formulation, &e_world, reference.z[2]);
        TableOptions {
            directions: vec![[e[0], e[1], e[2], e[3], e[4]]],
            levels: 32,
            largest_scale: 1.5,
            smallest_scale: 1e-3,
            nest_margin: 1e-3,
            verify_tolerance: config.controller.verify_tolerance,
        }
    }

    /// s_i for i = 0..levels (0-based).
    pub fn scale(&self, i: usize) -> f64 {
        if self.levels <= 1 {
            self.largest_scale
        } else {
            let ratio = self.smallest_scale / self.largest_scale;
            self.largest_scale * ratio.powf(i as f64 / (self.levels - 1) as f64)
        }
    }

    fn validate(&self) -> Result<(), TableError> {
        let bad = |m: String| Err(TableError::InvalidOptions(m));
        if self.directions.is_empty() || self.directions.len() > MAX_DIRECTIONS {
            return bad(format!("directions: need 1..={MAX_DIRECTIONS}, got {}", self.directions.len()));
        }
        for (m, d) in self.directions.iter().enumerate() {
            let norm = d.iter().map(|v| v * v).sum::<f64>().sqrt();
            if !(norm.is_finite() && norm > 0.0) {
                return bad(format!("directions[{m}] must be finite and non-zero, got {d:?}"));
            }
        }
        if self.levels == 0 || self.levels > MAX_ENTRIES {
            return bad(format!("levels: need 1..={MAX_ENTRIES}, got {}", self.levels));
        }
        if !(self.largest_scale.is_finite() && self.largest_scale > 0.0) {
            return bad(format!("largest_scale must be finite and > 0, got {}", self.largest_scale));
        }
        if !(self.smallest_scale > 0.0 && self.smallest_scale <= self.largest_scale) {
            return bad(format!("smallest_scale must be in (0, largest_scale], got {}", self.smallest_scale));
        }
        if self.levels > 1 && self.smallest_scale == self.largest_scale {
            return bad("smallest_scale must be < largest_scale with more than one level (the states must decrease)".into());
        }
        if !(self.nest_margin > 0.0 && self.nest_margin < 1.0) {
            return bad(format!("nest_margin must be in (0, 1), got {}", self.nest_margin));
        }
        // Bounded so that a table file cannot loosen its own re-verification.
        if !(self.verify_tolerance >= 0.0 && self.verify_tolerance <= 1e-5) {
            return bad(format!("verify_tolerance must be in [0, 1e-5], got {}", self.verify_tolerance));
        }
        Ok(())
    }
}

/// The numbers of the model spec a table depends on (stored in the file, compared on load).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpecKey {
    pub formulation: Formulation,
    pub vertices: VertexSet,
    pub period_s: f64,
    pub beta_min: f64,
    pub beta_max: f64,
    pub alpha_min: f64,
    pub alpha_max: f64,
    /// Q1^1/2 and R^1/2, rows.
    pub q1_sqrt: [[f64; 5]; 5],
    pub r_sqrt: [[f64; 2]; 2],
    pub u_max: f64,
    /// u~max = u_max - ||u_d|| with u_d = 0 for a constant-velocity reference.
    pub u_tilde_max: f64,
}

impl SpecKey {
    pub fn of(spec: &ModelSpec) -> SpecKey {
        SpecKey {
            formulation: spec.formulation,
            vertices: spec.vertices,
            period_s: spec.period_s,
            beta_min: spec.beta.min,
            beta_max: spec.beta.max,
            alpha_min: spec.alpha.min,
            alpha_max: spec.alpha.max,
            q1_sqrt: rows5(&spec.q1_sqrt),
            r_sqrt: [[spec.r_sqrt[(0, 0)], spec.r_sqrt[(0, 1)]], [spec.r_sqrt[(1, 0)], spec.r_sqrt[(1, 1)]]],
            u_max: spec.u_max,
            u_tilde_max: spec.u_max,
        }
    }

    /// The first field in which `self` (the table's) differs from `other` (the spec's).
    fn mismatch(&self, other: &SpecKey) -> Option<TableError> {
        let err = |field: &'static str, a: String, b: String| Some(TableError::SpecMismatch { field, table: a, spec: b });
        if self.formulation != other.formulation {
            return err("formulation", self.formulation.name().into(), other.formulation.name().into());
        }
        if self.vertices != other.vertices {
            return err("vertices", self.vertices.name().into(), other.vertices.name().into());
        }
        let scalars = [
            ("period_s", self.period_s, other.period_s),
            ("beta.min", self.beta_min, other.beta_min),
            ("beta.max", self.beta_max, other.beta_max),
            ("alpha.min", self.alpha_min, other.alpha_min),
            ("alpha.max", self.alpha_max, other.alpha_max),
            ("u_max", self.u_max, other.u_max),
            ("u_tilde_max", self.u_tilde_max, other.u_tilde_max),
        ];
        for (field, a, b) in scalars {
            if !close(a, b) {
                return err(field, format!("{a}"), format!("{b}"));
            }
        }
        let a: Vec<f64> = self.q1_sqrt.iter().flatten().copied().collect();
        let b: Vec<f64> = other.q1_sqrt.iter().flatten().copied().collect();
        if a.iter().zip(&b).any(|(x, y)| !close(*x, *y)) {
            return err("weights.q1 (as Q1^1/2)", format!("{:?}", self.q1_sqrt), format!("{:?}", other.q1_sqrt));
        }
        let a: Vec<f64> = self.r_sqrt.iter().flatten().copied().collect();
        let b: Vec<f64> = other.r_sqrt.iter().flatten().copied().collect();
        if a.iter().zip(&b).any(|(x, y)| !close(*x, *y)) {
            return err("weights.r (as R^1/2)", format!("{:?}", self.r_sqrt), format!("{:?}", other.r_sqrt));
        }
        None
    }
}

/// Equal up to a relative 1e-12 (JSON round trips of f64 may differ in the last bit).
fn close(a: f64, b: f64) -> bool {
    a == b || (a - b).abs() <= 1e-12 * a.abs().max(b.abs())
}

fn rows5(m: &Matrix5<f64>) -> [[f64; 5]; 5] {
    let mut out = [[0.0; 5]; 5];
    for (r, row) in out.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = m[(r, c)];
        }
    }
    out
}

fn rows2x5(m: &Matrix2x5<f64>) -> [[f64; 5]; 2] {
    let mut out = [[0.0; 5]; 2];
    for (r, row) in out.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = m[(r, c)];
        }
    }
    out
}

// ---------------------------------------------------------------------------------------
// The table
// ---------------------------------------------------------------------------------------

/// One level of the table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TableEntry {
    /// s_i: the level's states are s_i d_m.
    pub scale: f64,
    pub q: Matrix5<f64>,
    /// P_i = Q_i^-1.
    pub p: Matrix5<f64>,
    pub y: Matrix2x5<f64>,
    /// F_i = Y_i Q_i^-1.
    pub f: Matrix2x5<f64>,
    pub gamma: f64,
    /// Worst scaled eigenvalue over all verified blocks of this entry (>= -tolerance).
    pub min_scaled_eigenvalue: f64,
    /// lambda_min(Q_{i-1} - Q_i) / lambda_max(Q_{i-1}) (> 0; +inf for the first entry).
    pub nesting_margin: f64,
    /// min_j lambda_min(P_i - (A_j + B_j F_{i+1})' P_i (A_j + B_j F_{i+1})) / lambda_max(P_i)
    /// (Wan-Kothare's condition holds when > 0; NaN for the last entry).
    pub wk_margin: f64,
    /// Wan-Kothare's condition holds: interpolation between this entry and the next is used.
    pub interpolation_ok: bool,
}

/// What [`EllipsoidTable::lookup`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TableLookup {
    /// The gain to apply: u_e = gain * e.
    pub gain: Matrix2x5<f64>,
    /// 0-based index of the smallest ellipsoid containing e (0 when outside all).
    pub index: usize,
    /// e is inside E_1 (otherwise F_1 is applied without a guarantee).
    pub inside: bool,
    /// Weight of F_index in the interpolated gain (1 when not interpolating).
    pub lambda: f64,
    /// gamma of entry `index`.
    pub gamma: f64,
}

/// The nested ellipsoids with their gains, valid for one model spec and one reference.
#[derive(Debug, Clone)]
pub struct EllipsoidTable {
    key: SpecKey,
    reference: TableReference,
    options: TableOptions,
    entries: HVec<TableEntry, MAX_ENTRIES>,
    build_time: Duration,
}

/// The SDP data shared by every level.
struct Model {
    vertices: HVec<Vertex, MAX_VERTICES>,
    q1_sqrt: Matrix5<f64>,
    r_sqrt: Matrix2<f64>,
    u_tilde: f64,
    directions: Vec<Vector5<f64>>,
}

impl Model {
    fn new(spec: &ModelSpec, reference: &TableReference, options: &TableOptions) -> Result<Model, TableError> {
        if spec.formulation != Formulation::ReferenceFrame {
            return Err(TableError::UnsupportedFormulation(spec.formulation));
        }
        if !(reference.v_d.is_finite() && reference.omega_d.is_finite()) {
            return Err(TableError::Reference(format!("v_d and omega_d must be finite, got {reference:?}")));
        }
        options.validate()?;
        // The vertices exactly as the online law builds them (fill_problem), at a reference
        // point with the table's velocities; for reference-frame they depend on nothing else.
        let point = ReferencePoint { z: State::new(0.0, 0.0, 0.0, reference.v_d, reference.omega_d), v_dot: 0.0, omega_dot: 0.0 };
        let mut data = empty_problem(spec);
        fill_problem(spec, &point.z, &point, 0.0, &mut data);
        Ok(Model {
            vertices: data.vertices,
            q1_sqrt: spec.q1_sqrt,
            r_sqrt: spec.r_sqrt,
            u_tilde: spec.u_max,
            directions: options.directions.iter().map(|d| Vector5::from_column_slice(d)).collect(),
        })
    }

    fn data(&self, e: Vector5<f64>, u_tilde: f64) -> ProblemData {
        ProblemData { e, u_tilde_max: u_tilde, vertices: self.vertices.clone(), q1_sqrt: self.q1_sqrt, r_sqrt: self.r_sqrt }
    }
}

/// Smallest eigenvalue of a symmetric matrix divided by max(1, largest |entry|), as verify().
fn scaled_min_eigenvalue(m: &Matrix5<f64>) -> f64 {
    let scale = m.iter().fold(1.0f64, |a, v| a.max(v.abs()));
    m.symmetric_eigenvalues().min() / scale
}

fn symmetrize(m: &Matrix5<f64>) -> Matrix5<f64> {
    (m + m.transpose()) * 0.5
}

impl EllipsoidTable {
    /// Solves the N level SDPs in order and verifies every entry.
    pub fn build(spec: &ModelSpec, reference: &TableReference, options: &TableOptions) -> Result<EllipsoidTable, TableError> {
        Self::build_reporting(spec, reference, options, &mut |_, _| Ok(()))
    }

    /// [`Self::build`], telling `on_level(solved, levels)` after each level (live status);
    /// `on_level` returning `Stopped` ends the build with [`TableError::Stopped`] (a stop
    /// signal: the build takes seconds, a stop should not).
    pub fn build_reporting(
        spec: &ModelSpec,
        reference: &TableReference,
        options: &TableOptions,
        on_level: &mut dyn FnMut(usize, usize) -> Result<(), Stopped>,
    ) -> Result<EllipsoidTable, TableError> {
        let start = Instant::now();
        let model = Model::new(spec, reference, options)?;
        let mut solutions: Vec<(f64, LmiSolution)> = Vec::with_capacity(options.levels);
        for level in 0..options.levels {
            let s = options.scale(level);
            let prev = solutions.last().map(|(_, sol)| sol.q);
            let scaled = solve_level(&model, s, prev.as_ref(), options.nest_margin)
                .map_err(|status| TableError::SolveFailed { level: level + 1, status })?;
            let s2 = s * s;
            let sol = LmiSolution { q: symmetrize(&(scaled.q * s2)), y: scaled.y * s2, gamma: scaled.gamma * s2 };
            solutions.push((s, sol));
            if on_level(level + 1, options.levels).is_err() {
                return Err(TableError::Stopped { levels: level + 1 });
            }
        }
        let entries = check_entries(&model, options, &solutions)?;
        Ok(EllipsoidTable { key: SpecKey::of(spec), reference: *reference, options: options.clone(), entries, build_time: start.elapsed() })
    }

    /// The table for a configuration: its reference (must have constant velocities) and
    /// [`TableOptions::from_config`]. What `controller table --out FILE` builds.
    pub fn build_for_config(config: &Config, spec: &ModelSpec) -> Result<EllipsoidTable, TableError> {
        Self::build_for_config_reporting(config, spec, &mut |_, _| Ok(()))
    }

    /// [`Self::build_for_config`] with [`Self::build_reporting`]'s `on_level`.
    pub fn build_for_config_reporting(config: &Config, spec: &ModelSpec, on_level: &mut dyn FnMut(usize, usize) -> Result<(), Stopped>) -> Result<EllipsoidTable, TableError> {
        let reference = config_reference(config)?;
        EllipsoidTable::build_reporting(spec, &reference, &TableOptions::from_config(config, spec.formulation), on_level)
    }

    /// [`load`](Self::load) against a configuration's spec and reference.
    pub fn load_for_config(path: &Path, config: &Config, spec: &ModelSpec) -> Result<EllipsoidTable, TableError> {
        let reference = config_reference(config)?;
        EllipsoidTable::load(path, spec, &reference)
    }

    pub fn entries(&self) -> &[TableEntry] {
        &self.entries
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    pub fn spec_key(&self) -> &SpecKey {
        &self.key
    }

    pub fn reference(&self) -> &TableReference {
        &self.reference
    }

    pub fn options(&self) -> &TableOptions {
        &self.options
    }

    /// Wall time of build (solves and verification) or of load (parse and re-verification).
    pub fn build_time(&self) -> Duration {
        self.build_time
    }

    /// e' P_i e.
    #[inline]
    pub fn level_value(&self, i: usize, e: &Vector5<f64>) -> f64 {
        e.dot(&(self.entries[i].p * e))
    }

    /// The gain for e (model coordinates). Allocation-free; O(log N) quadratic forms.
    pub fn lookup(&self, e: &Vector5<f64>, interpolate: bool) -> TableLookup {
        let n = self.entries.len();
        let first = &self.entries[0];
        // NaN compares false: a non-finite e is "outside" (and the output stage zeroes it).
        if !(self.level_value(0, e) <= 1.0) {
            return TableLookup { gain: first.f, index: 0, inside: false, lambda: 1.0, gamma: first.gamma };
        }
        // Largest i with e' P_i e <= 1; e' P_i e increases with i (strict nesting, verified).
        let (mut lo, mut hi) = (0usize, n);
        while hi - lo > 1 {
            let mid = lo + (hi - lo) / 2;
            if self.level_value(mid, e) <= 1.0 {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let entry = &self.entries[lo];
        let mut out = TableLookup { gain: entry.f, index: lo, inside: true, lambda: 1.0, gamma: entry.gamma };
        if interpolate && lo + 1 < n && entry.interpolation_ok {
            let a = self.level_value(lo, e);
            let b = self.level_value(lo + 1, e);
            // a <= 1 < b: e' (lambda P_i + (1 - lambda) P_{i+1}) e = 1.
            let lambda = if b > a { ((b - 1.0) / (b - a)).clamp(0.0, 1.0) } else { 1.0 };
            out.gain = entry.f * lambda + self.entries[lo + 1].f * (1.0 - lambda);
            out.lambda = lambda;
        }
        out
    }

    /// Writes the table as JSON (via a temporary file and a rename).
    pub fn save(&self, path: &Path) -> Result<(), TableError> {
        let file = TableFile {
            format: FILE_FORMAT.into(),
            version: FILE_VERSION,
            spec: self.key,
            reference: self.reference,
            options: self.options.clone(),
            entries: self
                .entries
                .iter()
                .map(|e| EntryFile { scale: e.scale, q: rows5(&e.q), y: rows2x5(&e.y), gamma: e.gamma })
                .collect(),
        };
        let text = serde_json::to_string_pretty(&file).map_err(|e| TableError::Format(e.to_string()))?;
        runtime::files::write_atomic(path, &(text + "\n")).map_err(|e| TableError::Io(format!("{}: {e}", path.display())))
    }

    /// Reads a table written by [`save`](Self::save), refuses it if it was built for a
    /// different spec or reference, and re-verifies every entry against `spec`.
    pub fn load(path: &Path, spec: &ModelSpec, reference: &TableReference) -> Result<EllipsoidTable, TableError> {
        let start = Instant::now();
        let text = runtime::files::read_bounded("--table", path, runtime::files::MAX_TABLE_BYTES).map_err(|e| TableError::Io(e.to_string()))?;
        let file: TableFile = serde_json::from_str(&text).map_err(|e| TableError::Format(format!("{}: {e}", path.display())))?;
        if file.format != FILE_FORMAT || file.version != FILE_VERSION {
            return Err(TableError::Format(format!(
                "{}: expected {FILE_FORMAT} version {FILE_VERSION}, got {} version {}",
                path.display(),
                file.format,
                file.version
            )));
        }
        if let Some(err) = file.spec.mismatch(&SpecKey::of(spec)) {
            return Err(err);
        }
        if !(close(file.reference.v_d, reference.v_d) && close(file.reference.omega_d, reference.omega_d)) {
            return Err(TableError::Reference(format!(
                "table built for v_d = {}, omega_d = {}; the configuration's reference has v_d = {}, omega_d = {}",
                file.reference.v_d, file.reference.omega_d, reference.v_d, reference.omega_d
            )));
        }
        let model = Model::new(spec, reference, &file.options)?;
        if file.entries.len() != file.options.levels {
            return Err(TableError::Format(format!("{} entries for {} levels", file.entries.len(), file.options.levels)));
        }
        let mut solutions = Vec::with_capacity(file.entries.len());
        for (i, e) in file.entries.iter().enumerate() {
            let expected = file.options.scale(i);
            if !close(e.scale, expected) {
                return Err(TableError::Format(format!("entry {}: scale {} but the options give {expected}", i + 1, e.scale)));
            }
            let q = Matrix5::from_fn(|r, c| e.q[r][c]);
            let y = Matrix2x5::from_fn(|r, c| e.y[r][c]);
            solutions.push((expected, LmiSolution { q, y, gamma: e.gamma }));
        }
        let entries = check_entries(&model, &file.options, &solutions)?;
        Ok(EllipsoidTable { key: file.spec, reference: file.reference, options: file.options, entries, build_time: start.elapsed() })
    }
}

/// The constant (v_d, omega_d) of a configuration's reference, or why there is none.
pub fn config_reference(config: &Config) -> Result<TableReference, TableError> {
    let reference = config.reference.reference();
    TableReference::of(&reference).ok_or_else(|| {
        TableError::Reference(format!("the {} reference does not have constant (v_d, omega_d); the table needs one", reference.name()))
    })
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TableFile {
    format: String,
    version: u32,
    spec: SpecKey,
    reference: TableReference,
    options: TableOptions,
    entries: Vec<EntryFile>,
}

/// Q, Y (rows) and gamma in the original (unscaled) variables.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct EntryFile {
    scale: f64,
    q: [[f64; 5]; 5],
    y: [[f64; 5]; 2],
    gamma: f64,
}

/// Verifies every solution and derives P, F and the interpolation conditions.
fn check_entries(model: &Model, options: &TableOptions, solutions: &[(f64, LmiSolution)]) -> Result<HVec<TableEntry, MAX_ENTRIES>, TableError> {
    let tol = options.verify_tolerance;
    let mut entries: HVec<TableEntry, MAX_ENTRIES> = HVec::new();
    for (i, (s, sol)) in solutions.iter().enumerate() {
        let level = i + 1;
        let fail = |detail: String| TableError::VerificationFailed { level, detail };
        let (s, s2) = (*s, s * s);
        let scaled = LmiSolution { q: sol.q / s2, y: sol.y / s2, gamma: sol.gamma / s2 };
        let mut worst = f64::INFINITY;
        for (m, d) in model.directions.iter().enumerate() {
            // The scaled problem (what was solved, well conditioned) and the original one.
            for (what, data, cand) in [
                ("scaled", model.data(*d, model.u_tilde / s), &scaled),
                ("original", model.data(d * s, model.u_tilde), sol),
            ] {
                let v = verify(&data, cand, tol);
                if !v.accepted {
                    return Err(fail(format!(
                        "{what} problem, direction {m}: block {} has scaled eigenvalue {:.3e} (tolerance {tol:.1e}), lambda_min(Q) = {:.3e}",
                        v.worst_block, v.min_scaled_eigenvalue, v.q_min_eigenvalue
                    )));
                }
                worst = worst.min(v.min_scaled_eigenvalue);
            }
        }
        let q = symmetrize(&sol.q);
        let f = sol.gain().ok_or_else(|| fail("Q is not positive definite".into()))?;
        let p = q.cholesky().ok_or_else(|| fail("Q is not positive definite".into()))?.inverse();
        let p = symmetrize(&p);
        let mut nesting_margin = f64::INFINITY;
        if let Some(prev) = entries.last() {
            let eps = options.nest_margin * prev.q.symmetric_eigenvalues().min();
            // The nesting block, in the scaled variables as solved.
            let block = (prev.q - q - Matrix5::identity() * eps) / s2;
            let lam = scaled_min_eigenvalue(&block);
            if !(lam >= -tol) {
                return Err(fail(format!("nesting block Q_{{i-1}} - Q_i - eps I has scaled eigenvalue {lam:.3e}")));
            }
            let diff = symmetrize(&(prev.q - q));
            nesting_margin = diff.symmetric_eigenvalues().min() / prev.q.symmetric_eigenvalues().max();
            if !(nesting_margin > 0.0) {
                return Err(fail(format!("Q_{{i-1}} - Q_i is not positive definite (margin {nesting_margin:.3e})")));
            }
        }
        let entry = TableEntry {
            scale: s,
            q,
            p,
            y: sol.y,
            f,
            gamma: sol.gamma,
            min_scaled_eigenvalue: worst,
            nesting_margin,
            wk_margin: f64::NAN,
            interpolation_ok: false,
        };
        entries.push(entry).map_err(|_| fail(format!("more than {MAX_ENTRIES} entries")))?;
    }
    // Wan-Kothare's interpolation condition between neighbours.
    for i in 0..entries.len().saturating_sub(1) {
        let next_f = entries[i + 1].f;
        let p = entries[i].p;
        let pmax = p.symmetric_eigenvalues().max();
        let mut margin = f64::INFINITY;
        for v in &model.vertices {
            let acl = v.a + v.b * next_f;
            let m = symmetrize(&(p - acl.transpose() * p * acl));
            margin = margin.min(m.symmetric_eigenvalues().min() / pmax);
        }
        entries[i].wk_margin = margin;
        entries[i].interpolation_ok = margin > 0.0;
    }
    Ok(entries)
}

/// Solves level `s` in the scaled variables: min gamma~ s.t. (16) at every direction d_m,
/// (13) with u~max / s, (12) at every vertex, and (for s < 1) the nesting block
/// (Q_prev - eps I) / s^2 - Q~ >= 0.
fn solve_level(model: &Model, s: f64, prev_q: Option<&Matrix5<f64>>, nest_margin: f64) -> Result<LmiSolution, String> {
    // Blocks 0 .. 2 + nv: the standard ones, with e = d_0.
    let lmi = BlockLmi::new(&model.data(model.directions[0], model.u_tilde / s));
    let mut dims: Vec<usize> = lmi.block_dims.iter().copied().collect();
    // (block, var, row, col, value) and (block, row, col, value), row <= col.
    let mut coef: Vec<(usize, usize, usize, usize, f64)> =
        lmi.entries.iter().zip(&lmi.values).map(|(e, v)| (e.block as usize, e.var as usize, e.row as usize, e.col as usize, *v)).collect();
    let mut cons: Vec<(usize, usize, usize, f64)> =
        lmi.const_entries.iter().zip(&lmi.const_values).map(|(e, v)| (e.block as usize, e.row as usize, e.col as usize, *v)).collect();
    // (16) for the further directions: [[1, d'], [d, Q~]].
    for d in model.directions.iter().skip(1) {
        let b = dims.len();
        dims.push(1 + N);
        cons.push((b, 0, 0, 1.0));
        for i in 0..N {
            cons.push((b, 0, 1 + i, d[i]));
        }
        for j in 0..N {
            for i in 0..=j {
                coef.push((b, q_index(i, j), 1 + i, 1 + j, 1.0));
            }
        }
    }
    // Nesting: (Q_prev - eps I) / s^2 - Q~ >= 0.
    if let Some(qp) = prev_q {
        let b = dims.len();
        dims.push(N);
        let eps = nest_margin * qp.symmetric_eigenvalues().min();
        let c = (qp - Matrix5::identity() * eps) / (s * s);
        for j in 0..N {
            for i in 0..=j {
                cons.push((b, i, j, c[(i, j)]));
                coef.push((b, q_index(i, j), i, j, -1.0));
            }
        }
    }
    // Conic form: s_b = svec(M_b(x)) in the PSD triangle cone; b = svec(M_b0), A = -svec(M_bi).
    let mut offsets = Vec::with_capacity(dims.len());
    let mut m = 0;
    for &d in &dims {
        offsets.push(m);
        m += d * (d + 1) / 2;
    }
    let scale = |r: usize, c: usize| if r == c { 1.0 } else { std::f64::consts::SQRT_2 };
    let mut triplets: Vec<(usize, usize, f64)> =
        coef.iter().map(|&(b, var, r, c, v)| (var, offsets[b] + svec_index(r, c), -v * scale(r, c))).collect();
    triplets.sort_by_key(|t| (t.0, t.1));
    let mut colptr = vec![0usize; N_VARS + 1];
    let mut rowval: Vec<usize> = Vec::with_capacity(triplets.len());
    let mut nzval: Vec<f64> = Vec::with_capacity(triplets.len());
    let mut last: Option<(usize, usize)> = None;
    for &(var, row, v) in &triplets {
        if last == Some((var, row)) {
            *nzval.last_mut().unwrap() += v;
        } else {
            rowval.push(row);
            nzval.push(v);
            colptr[var + 1] += 1;
            last = Some((var, row));
        }
    }
    for v in 0..N_VARS {
        colptr[v + 1] += colptr[v];
    }
    let a = CscMatrix::new(m, N_VARS, colptr, rowval, nzval);
    let mut bvec = vec![0.0; m];
    for &(blk, r, c, v) in &cons {
        bvec[offsets[blk] + svec_index(r, c)] += v * scale(r, c);
    }
    let cones: Vec<SupportedConeT<f64>> = dims.iter().map(|&d| SupportedConeT::PSDTriangleConeT(d)).collect();
    let q = lmi.c.to_vec();
    let p = CscMatrix::zeros((N_VARS, N_VARS));
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .chordal_decomposition_enable(false)
        .max_iter(200)
        .build()
        .map_err(|e| format!("settings: {e:?}"))?;
    let run = catch_unwind(AssertUnwindSafe(|| -> Result<(SolverStatus, Vec<f64>), String> {
        let mut solver = DefaultSolver::new(&p, &q, &a, &bvec, &cones, settings).map_err(|e| format!("setup: {e:?}"))?;
        solver.solve();
        Ok((solver.solution.status, solver.solution.x.clone()))
    }));
    match run {
        Ok(Ok((SolverStatus::Solved | SolverStatus::AlmostSolved, x))) if x.len() == N_VARS => Ok(LmiSolution::from_x(&x)),
        Ok(Ok((status, _))) => Err(format!("{status:?}")),
        Ok(Err(e)) => Err(e),
        Err(_) => Err("clarabel panicked".into()),
    }
}

// ---------------------------------------------------------------------------------------
// The control law
// ---------------------------------------------------------------------------------------

/// A control law: one measurement in, one command out (the online RHC or the table).
/// u = u_d + F e with F from the ellipsoid table: no solver on line, allocation-free.
pub struct TableController {
    table: EllipsoidTable,
    spec: ModelSpec,
    reference: Reference,
    nominal: InputGains,
    interpolate: bool,
    outside_steps: u64,
    steps: u64,
    last: Option<TableLookup>,
}

impl TableController {
    /// Refuses a table built for another spec or for a reference with other velocities.
    pub fn new(config: &Config, spec: ModelSpec, table: EllipsoidTable, interpolate: bool) -> Result<TableController, TableError> {
        if let Some(err) = table.spec_key().mismatch(&SpecKey::of(&spec)) {
            return Err(err);
        }
        let reference = config.reference.reference();
        let rv = config_reference(config)?;
        let tv = table.reference();
        if !(close(rv.v_d, tv.v_d) && close(rv.omega_d, tv.omega_d)) {
            return Err(TableError::Reference(format!(
                "table built for v_d = {}, omega_d = {}; the configuration's reference has v_d = {}, omega_d = {}",
                tv.v_d, tv.omega_d, rv.v_d, rv.omega_d
            )));
        }
        Ok(TableController {
            table,
            spec,
            reference,
            nominal: config.nominal().gains(),
            interpolate,
            outside_steps: 0,
            steps: 0,
            last: None,
        })
    }

    pub fn table(&self) -> &EllipsoidTable {
        &self.table
    }

    pub fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    pub fn reference_at(&self, t: f64) -> ReferencePoint {
        self.reference.at(t)
    }

    /// Steps at which e was outside the largest ellipsoid (F_1 applied without guarantee).
    pub fn outside_steps(&self) -> u64 {
        self.outside_steps
    }

    pub fn steps(&self) -> u64 {
        self.steps
    }

    pub fn last_lookup(&self) -> Option<TableLookup> {
        self.last
    }

    /// One control step for the state z measured at time t. Allocation-free.
    pub fn update(&mut self, t: f64, z: &State) -> ControlOutput {
        let reference = self.reference.at(t);
        let u_d = reference.feed_forward(&self.nominal);
        let e_world = world_error(z, &reference.z);
        let e_model = model_error(self.spec.formulation, &e_world, reference.z[2]);
        let start = Instant::now();
        let found = self.table.lookup(&e_model, self.interpolate);
        let u_e = found.gain * e_model;
        let solve_time = start.elapsed();
        self.steps += 1;
        if !found.inside {
            self.outside_steps += 1;
        }
        self.last = Some(found);
        // Inside E_i, ||F_i e|| <= u~max by LMI (13); the output stage is the last line of defence.
        let (u_e, input_clamped) = bound_input(u_e, u_d.norm(), self.spec.u_max);
        ControlOutput {
            u: u_d + u_e,
            u_e,
            u_d,
            e_world,
            gamma: Some(found.gamma),
            status: SolveStatus::Solved,
            gain_source: GainSource::Fresh,
            solve_time,
            iterations: 0,
            input_clamped,
        }
    }
}

impl ControlLaw for TableController {
    fn update(&mut self, t: f64, z: &State) -> ControlOutput {
        TableController::update(self, t, z)
    }

    fn name(&self) -> &'static str {
        "offline-table"
    }

    /// Entry `index`'s Q and gamma (with interpolation the applied gain blends two entries'
    /// gains, so the certificate is the smaller entry's, approximately).
    fn certificate(&self) -> Option<crate::law::Certificate> {
        let found = self.last?;
        let entry = self.table.entries().get(found.index)?;
        found.inside.then_some(crate::law::Certificate { q: entry.q, gamma: entry.gamma })
    }

    fn reference_at(&self, t: f64) -> ReferencePoint {
        self.reference.at(t)
    }
}
