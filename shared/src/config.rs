//! The one configuration file type (TOML) shared by `controller`, `plant` and `rehearse`.
//!
//! Every section and key is optional; missing ones take the paper's values (Section 4).
//! Unknown keys are rejected. [`Config::validate`] checks every value up front and names the
//! field, the value and the bound in its error.

use serde::{Deserialize, Serialize};


use crate::choice::named_choice;
use crate::model::{RobotParams, State};
use crate::reference::Reference;

/// Most `[[simulation.cases]]` a configuration may hold.
pub const MAX_CASES: usize = 1000;

/// The plausible range of a true plant's mass and inertia scales (`simulation.cases`, and the
/// `--mass-scale` / `--inertia-scale` options of every binary).
pub const PLANT_SCALE_RANGE: [f64; 2] = [1e-3, 1e3];

/// A true plant's scale given as `field` (a key or an option) must lie in [`PLANT_SCALE_RANGE`].
pub fn check_plant_scale(field: &str, v: f64) -> Result<(), ConfigError> {
    within(field, v, PLANT_SCALE_RANGE[0], PLANT_SCALE_RANGE[1])
}

pub use crate::config_error::ConfigError;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub robot: RobotConfig,
    pub uncertainty: UncertaintyConfig,
    pub reference: ReferenceConfig,
    pub weights: WeightsConfig,
    pub limits: LimitsConfig,
    pub simulation: SimulationConfig,
    pub controller: ControllerConfig,
    pub safety: SafetyConfig,
    pub rt: RtConfig,
    pub ipc: IpcSection,
    pub assurance: crate::assurance::AssuranceConfig,
}

/// Nominal physical parameters (what the controller believes).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    pub mass_kg: f64,
    pub inertia_kgm2: f64,
    pub wheel_radius_m: f64,
    pub half_axle_m: f64,
}

impl Default for RobotConfig {
    fn default() -> Self {
        let p = RobotParams::LABMATE;
        RobotConfig {
            mass_kg: p.mass_kg,
            inertia_kgm2: p.inertia_kgm2,
            wheel_radius_m: p.wheel_radius_m,
            half_axle_m: p.half_axle_m,
        }
    }
}

impl RobotConfig {
    pub fn params(&self) -> RobotParams {
        RobotParams {
            mass_kg: self.mass_kg,
            inertia_kgm2: self.inertia_kgm2,
            wheel_radius_m: self.wheel_radius_m,
            half_axle_m: self.half_axle_m,
        }
    }
}

/// Bounded parameter uncertainty, as [min, max] multiples of the nominal value.
/// The controller's polytope is built from the alpha and beta intervals these produce.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct UncertaintyConfig {
    #[serde(deserialize_with = "exact::array")]
    pub mass_scale: [f64; 2],
    #[serde(deserialize_with = "exact::array")]
    pub inertia_scale: [f64; 2],
    #[serde(deserialize_with = "exact::array")]
    pub wheel_radius_scale: [f64; 2],
    #[serde(deserialize_with = "exact::array")]
    pub half_axle_scale: [f64; 2],
}

impl Default for UncertaintyConfig {
    fn default() -> Self {
        // The paper's cases: m and I at 1, 1.25 and 1.5 times nominal.
        UncertaintyConfig {
            mass_scale: [1.0, 1.5],
            inertia_scale: [1.0, 1.5],
            wheel_radius_scale: [1.0, 1.0],
            half_axle_scale: [1.0, 1.0],
        }
    }
}

/// The interval [min, max] of a model gain.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interval {
    pub min: f64,
    pub max: f64,
}

impl UncertaintyConfig {
    /// beta = 1/(r m): smallest with the largest r and m.
    pub fn beta_interval(&self, nominal: &RobotParams) -> Interval {
        let b = |r: f64, m: f64| 1.0 / (nominal.wheel_radius_m * r * nominal.mass_kg * m);
        Interval {
            min: b(self.wheel_radius_scale[1], self.mass_scale[1]),
            max: b(self.wheel_radius_scale[0], self.mass_scale[0]),
        }
    }

    /// alpha = l/(r I): smallest with the smallest l and the largest r and I.
    pub fn alpha_interval(&self, nominal: &RobotParams) -> Interval {
        let a = |l: f64, r: f64, i: f64| {
            nominal.half_axle_m * l / (nominal.wheel_radius_m * r * nominal.inertia_kgm2 * i)
        };
        Interval {
            min: a(self.half_axle_scale[0], self.wheel_radius_scale[1], self.inertia_scale[1]),
            max: a(self.half_axle_scale[1], self.wheel_radius_scale[0], self.inertia_scale[0]),
        }
    }
}

named_choice! {
    /// Which reference trajectory the robot tracks.
    pub enum ReferenceKind {
        Circle = "circle",
        FigureEight = "figure-eight",
        Line = "line",
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ReferenceConfig {
    pub kind: ReferenceKind,
    pub circle: CircleConfig,
    pub figure_eight: FigureEightConfig,
    pub line: LineConfig,
}

impl Default for ReferenceConfig {
    fn default() -> Self {
        ReferenceConfig {
            kind: ReferenceKind::Circle,
            circle: CircleConfig::default(),
            figure_eight: FigureEightConfig::default(),
            line: LineConfig::default(),
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CircleConfig {
    pub radius_m: f64,
    pub angular_rate_rad_s: f64,
}

impl Default for CircleConfig {
    fn default() -> Self {
        CircleConfig { radius_m: 2.0, angular_rate_rad_s: 1.0 }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct FigureEightConfig {
    pub x_amplitude_m: f64,
    pub y_amplitude_m: f64,
    pub rate_rad_s: f64,
}

impl Default for FigureEightConfig {
    fn default() -> Self {
        FigureEightConfig { x_amplitude_m: 2.0, y_amplitude_m: 1.0, rate_rad_s: 0.5 }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LineConfig {
    pub heading_rad: f64,
    pub speed_m_s: f64,
    pub speed_variation_m_s: f64,
    pub variation_rate_rad_s: f64,
}

impl Default for LineConfig {
    fn default() -> Self {
        LineConfig { heading_rad: 0.0, speed_m_s: 1.0, speed_variation_m_s: 0.5, variation_rate_rad_s: 0.5 }
    }
}

impl ReferenceConfig {
    pub fn reference(&self) -> Reference {
        match self.kind {
            ReferenceKind::Circle => Reference::Circle {
                radius_m: self.circle.radius_m,
                angular_rate_rad_s: self.circle.angular_rate_rad_s,
            },
            ReferenceKind::FigureEight => Reference::FigureEight {
                x_amplitude_m: self.figure_eight.x_amplitude_m,
                y_amplitude_m: self.figure_eight.y_amplitude_m,
                rate_rad_s: self.figure_eight.rate_rad_s,
            },
            ReferenceKind::Line => Reference::Line {
                heading_rad: self.line.heading_rad,
                speed_m_s: self.line.speed_m_s,
                speed_variation_m_s: self.line.speed_variation_m_s,
                variation_rate_rad_s: self.line.variation_rate_rad_s,
            },
        }
    }
}

/// Weights of the performance index (9): Q1 (5x5) on e, R (2x2) on u_e. Rows of the matrix.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct WeightsConfig {
    #[serde(deserialize_with = "exact::matrix")]
    pub q1: [[f64; 5]; 5],
    #[serde(deserialize_with = "exact::matrix")]
    pub r: [[f64; 2]; 2],
}

impl Default for WeightsConfig {
    fn default() -> Self {
        let mut q1 = [[0.0; 5]; 5];
        for (i, row) in q1.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        WeightsConfig { q1, r: [[2e-5, 0.0], [0.0, 2e-5]] }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LimitsConfig {
    /// Bound on ||u||_2 = ||(u1, u2)||_2 in N m.
    pub u_max: f64,
}

impl Default for LimitsConfig {
    fn default() -> Self {
        LimitsConfig { u_max: 4.0 }
    }
}

/// One plant case: the true mass and inertia as multiples of nominal.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PlantCase {
    pub mass_scale: f64,
    pub inertia_scale: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SimulationConfig {
    /// Sampling period T in seconds.
    pub period_s: f64,
    pub duration_s: f64,
    /// RK4 substeps per sampling period in the plant.
    pub rk4_substeps: u32,
    /// z(0) = [x, y, phi, v, omega].
    #[serde(deserialize_with = "exact::array")]
    pub initial_state: [f64; 5],
    /// True-parameter cases simulated by `controller offline`.
    pub cases: Vec<PlantCase>,
}

impl Default for SimulationConfig {
    fn default() -> Self {
        SimulationConfig {
            period_s: 0.1,
            duration_s: 20.0,
            rk4_substeps: 10,
            initial_state: [4.0, 2.0, -std::f64::consts::FRAC_PI_3, 0.0, 0.0],
            cases: vec![
                PlantCase { mass_scale: 1.0, inertia_scale: 1.0 },
                PlantCase { mass_scale: 1.25, inertia_scale: 1.25 },
                PlantCase { mass_scale: 1.5, inertia_scale: 1.5 },
            ],
        }
    }
}

impl SimulationConfig {
    pub fn initial_state(&self) -> State {
        State::from_column_slice(&self.initial_state)
    }

    /// Number of control steps: samples at t = 0, T, ..., strictly before duration.
    pub fn steps(&self) -> usize {
        ((self.duration_s / self.period_s) - 1e-9).ceil().max(0.0) as usize
    }
}

named_choice! {
    /// Which error model builds the polytope.
    pub enum Formulation {
        /// Eq. (7)-(8) exactly as printed: infeasible (see README).
        Printed = "printed",
        /// Eq. (7) with cos/sin(phi_d + e3) taken at the measured heading.
        FrozenHeading = "frozen-heading",
        /// Position error in the reference's frame, linearised at (v_d, omega_d).
        ReferenceFrame = "reference-frame",
    }
}

named_choice! {
    /// How the alpha/beta intervals become polytope vertices.
    pub enum VertexSet {
        /// The paper's (min, min) and (max, max).
        Paired = "paired",
        /// All four corners of the (beta, alpha) box.
        Independent = "independent",
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerConfig {
    pub formulation: Formulation,
    pub vertices: VertexSet,
    /// Solve budget as a fraction of T (passed to the solver as its time limit).
    pub solve_budget_fraction: f64,
    /// Accept a solution when every LMI block's smallest eigenvalue, divided by
    /// max(1, largest |entry| of the block), is at least -verify_tolerance.
    pub verify_tolerance: f64,
    /// Gain update `ahead`: the predicted error is scaled by 1 + ahead_margin in the problem
    /// solved ahead, so that a measured error up to that factor off the prediction (model
    /// mismatch) still passes the verification on the measured state.
    pub ahead_margin: f64,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        ControllerConfig {
            formulation: Formulation::ReferenceFrame,
            vertices: VertexSet::Independent,
            solve_budget_fraction: 0.9,
            verify_tolerance: 1e-7,
            ahead_margin: 0.0,
        }
    }
}

impl ControllerConfig {
    /// The default solve budget of a law with this gain update, as a fraction of T:
    /// `solve_budget_fraction`, and for `ahead` 0.7 more: its solve starts right after an
    /// answer, so it may use the rest of that period and then the next state's own budget;
    /// 0.3 T of the period is left for the answer's round trip and the wake-ups around it.
    pub fn budget_fraction(&self, gain_update: crate::choice::GainUpdate) -> f64 {
        match gain_update {
            crate::choice::GainUpdate::Ahead => self.solve_budget_fraction + 0.7,
            crate::choice::GainUpdate::Sync | crate::choice::GainUpdate::Async => self.solve_budget_fraction,
        }
    }
}

/// Real-time placement of one process; command-line options override these keys.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct RtProcessConfig {
    /// Pin the main thread to this CPU.
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority, 1..=99.
    pub fifo_priority: Option<u8>,
    /// mlockall(MCL_CURRENT | MCL_FUTURE).
    pub mlockall: bool,
    /// Exit non-zero if any of the above is refused.
    pub strict: bool,
}

/// `[rt.plant]` and `[rt.controller]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct RtConfig {
    pub plant: RtProcessConfig,
    pub controller: RtProcessConfig,
}

/// `[ipc]`: where the processes meet.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct IpcSection {
    /// iceoryx2's root directory (`--iceoryx2-root` wins); absent: `/tmp/iceoryx2-u<uid>`.
    /// Both processes of a loop must use the same one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub root_dir: Option<String>,
}

named_choice! {
    /// What the plant does when its watchdog trips.
    pub enum SafeState {
        /// Zero torque: the robot coasts.
        Zero = "zero",
        /// Braking torque that drives v and omega to zero within the input bound.
        Brake = "brake",
    }
}

/// Physical bounds for sample checks and the watchdogs of both processes.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyConfig {
    /// |x|, |y| above this are rejected as out of range (m).
    pub max_position_m: f64,
    /// |v| above this is out of range (m/s).
    pub max_speed_m_s: f64,
    /// |omega| above this is out of range (rad/s).
    pub max_turn_rate_rad_s: f64,
    /// A state sample older than this when received is stale (ms, same-host monotonic clock).
    pub stale_after_ms: f64,
    /// Plant: no valid torque for this many periods -> safe state.
    pub watchdog_periods: u32,
    pub safe_state: SafeState,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        SafetyConfig {
            max_position_m: 100.0,
            max_speed_m_s: 10.0,
            max_turn_rate_rad_s: 50.0,
            stale_after_ms: 1000.0,
            watchdog_periods: 3,
            safe_state: SafeState::Brake,
        }
    }
}

impl Config {
    /// Parses and validates TOML text.
    pub fn from_toml(text: &str) -> Result<Config, ConfigError> {
        // serde takes a struct from a sequence by position (robot = [1, 2] would set the mass
        // to 1 and the inertia to 2): every section must be written as a table
        if let Ok(given) = text.parse::<toml::Table>() {
            let shape = toml::Table::try_from(Config::default()).expect("the default configuration serialises to a table");
            check_tables(&given, &shape, "")?;
        }
        let config: Config = toml::from_str(text).map_err(|e| {
            let field = e.span().map(|s| locate_key(text, s.start)).unwrap_or_else(|| "config".into());
            ConfigError::new(field, e.message().trim().to_string())
        })?;
        config.validate()?;
        Ok(config)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("configuration serialises")
    }

    /// Checks every value, naming field, value and bound. Beyond sign and finiteness every
    /// physical value must lie in a plausible range (documented in `docs/`): a mass of
    /// 1e-308 kg or a period of 1e-300 s is accepted by the arithmetic but makes the gains
    /// infinite and the run meaningless. Derived quantities (beta, alpha and their intervals,
    /// the watchdog's time, the bound left for u_e) are checked too, under the key the user
    /// wrote. One piece: it is the list of checks, one per key, in the file's order.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let r = &self.robot;
        within("robot.mass_kg", r.mass_kg, 1e-3, 1e6)?;
        within("robot.inertia_kgm2", r.inertia_kgm2, 1e-6, 1e6)?;
        within("robot.wheel_radius_m", r.wheel_radius_m, 1e-3, 10.0)?;
        within("robot.half_axle_m", r.half_axle_m, 1e-3, 100.0)?;

        let u = &self.uncertainty;
        for (name, r) in [
            ("uncertainty.mass_scale", u.mass_scale),
            ("uncertainty.inertia_scale", u.inertia_scale),
            ("uncertainty.wheel_radius_scale", u.wheel_radius_scale),
            ("uncertainty.half_axle_scale", u.half_axle_scale),
        ] {
            range(name, r)?;
            within(&format!("{name}[0]"), r[0], 1e-3, 1e3)?;
            within(&format!("{name}[1]"), r[1], 1e-3, 1e3)?;
        }
        let nominal = self.nominal();
        for (name, i) in [("uncertainty (beta = 1/(r m))", u.beta_interval(&nominal)), ("uncertainty (alpha = l/(r I))", u.alpha_interval(&nominal))] {
            within(name, i.min, 1e-9, 1e9)?;
            within(name, i.max, 1e-9, 1e9)?;
        }

        let rf = &self.reference;
        within("reference.circle.radius_m", rf.circle.radius_m, 1e-3, 1e4)?;
        nonzero("reference.circle.angular_rate_rad_s", rf.circle.angular_rate_rad_s)?;
        within("reference.circle.angular_rate_rad_s", rf.circle.angular_rate_rad_s.abs(), 1e-6, 1e2)?;
        within("reference.figure_eight.x_amplitude_m", rf.figure_eight.x_amplitude_m, 1e-3, 1e4)?;
        within("reference.figure_eight.y_amplitude_m", rf.figure_eight.y_amplitude_m, 1e-3, 1e4)?;
        within("reference.figure_eight.rate_rad_s", rf.figure_eight.rate_rad_s, 1e-6, 1e2)?;
        within("reference.line.heading_rad", rf.line.heading_rad, -1e3, 1e3)?;
        within("reference.line.speed_m_s", rf.line.speed_m_s, 1e-6, 1e3)?;
        finite("reference.line.speed_variation_m_s", rf.line.speed_variation_m_s)?;
        within("reference.line.variation_rate_rad_s", rf.line.variation_rate_rad_s, -1e2, 1e2)?;
        if rf.line.speed_variation_m_s.abs() >= rf.line.speed_m_s {
            return Err(ConfigError::new(
                "reference.line.speed_variation_m_s",
                format!(
                    "|{}| must be < reference.line.speed_m_s = {} (the reference must keep moving forward)",
                    rf.line.speed_variation_m_s, rf.line.speed_m_s
                ),
            ));
        }

        positive_definite_5("weights.q1", &self.weights.q1)?;
        positive_definite_2("weights.r", &self.weights.r)?;
        for (name, m) in [("weights.q1", self.weights.q1.iter().flatten().copied().collect::<Vec<f64>>()), ("weights.r", self.weights.r.iter().flatten().copied().collect())] {
            if let Some(v) = m.iter().find(|v| v.abs() > 1e9) {
                return Err(ConfigError::new(name, format!("an entry {v} is outside the plausible range [-1e9, 1e9]")));
            }
        }

        within("limits.u_max", self.limits.u_max, 1e-6, 1e6)?;

        let s = &self.simulation;
        within("simulation.period_s", s.period_s, 1e-4, 10.0)?;
        positive("simulation.duration_s", s.duration_s)?;
        if s.steps() == 0 {
            // (5e-324 passes `positive` and would be a run of no step that reads as completed)
            return Err(ConfigError::new(
                "simulation.duration_s",
                format!("{:?} s gives no control step of period {:?} s (--duration sets it too)", s.duration_s, s.period_s),
            ));
        }
        if s.duration_s / s.period_s > 1e7 {
            return Err(ConfigError::new(
                "simulation.duration_s",
                format!("{} s gives more than 1e7 steps of period {} s (--duration sets it too)", s.duration_s, s.period_s),
            ));
        }
        if s.rk4_substeps == 0 || s.rk4_substeps > 10_000 {
            return Err(ConfigError::new(
                "simulation.rk4_substeps",
                format!("{} must be in 1..=10000", s.rk4_substeps),
            ));
        }
        for (i, v) in s.initial_state.iter().enumerate() {
            finite(&format!("simulation.initial_state[{i}]"), *v)?;
        }
        if s.cases.is_empty() {
            return Err(ConfigError::new("simulation.cases", "must hold at least one case"));
        }
        if s.cases.len() > MAX_CASES {
            return Err(ConfigError::new("simulation.cases", format!("{} cases, at most {MAX_CASES} are accepted", s.cases.len())));
        }
        for (i, c) in s.cases.iter().enumerate() {
            check_plant_scale(&format!("simulation.cases[{i}].mass_scale"), c.mass_scale)?;
            check_plant_scale(&format!("simulation.cases[{i}].inertia_scale"), c.inertia_scale)?;
        }

        let c = &self.controller;
        if !(c.solve_budget_fraction > 0.0 && c.solve_budget_fraction <= 10.0) {
            return Err(ConfigError::new(
                "controller.solve_budget_fraction",
                format!("{} must be in (0, 10]", c.solve_budget_fraction),
            ));
        }
        if !(c.verify_tolerance > 0.0 && c.verify_tolerance < 1e-2) {
            return Err(ConfigError::new(
                "controller.verify_tolerance",
                format!("{} must be in (0, 1e-2)", c.verify_tolerance),
            ));
        }
        if !(c.ahead_margin >= 0.0 && c.ahead_margin <= 1.0) {
            return Err(ConfigError::new("controller.ahead_margin", format!("{} must be in [0, 1]", c.ahead_margin)));
        }

        let sf = &self.safety;
        within("safety.max_position_m", sf.max_position_m, 1e-3, 1e7)?;
        within("safety.max_speed_m_s", sf.max_speed_m_s, 1e-3, 1e3)?;
        within("safety.max_turn_rate_rad_s", sf.max_turn_rate_rad_s, 1e-3, 1e3)?;
        within("safety.stale_after_ms", sf.stale_after_ms, 1e-2, 1e7)?;
        if sf.watchdog_periods == 0 || sf.watchdog_periods > 10_000 {
            return Err(ConfigError::new(
                "safety.watchdog_periods",
                format!("{} must be in 1..=10000", sf.watchdog_periods),
            ));
        }
        let watchdog_s = sf.watchdog_periods as f64 * s.period_s;
        if watchdog_s > 3600.0 {
            return Err(ConfigError::new(
                "safety.watchdog_periods",
                format!("{} periods of {} s is {watchdog_s} s without a valid torque before the safe state; at most 3600 s", sf.watchdog_periods, s.period_s),
            ));
        }
        let z0 = &s.initial_state;
        if z0[0].abs() > sf.max_position_m || z0[1].abs() > sf.max_position_m {
            return Err(ConfigError::new(
                "simulation.initial_state",
                format!("position ({}, {}) exceeds safety.max_position_m = {}", z0[0], z0[1], sf.max_position_m),
            ));
        }
        if z0[3].abs() > sf.max_speed_m_s {
            return Err(ConfigError::new("simulation.initial_state[3]", format!("v = {} exceeds safety.max_speed_m_s = {}", z0[3], sf.max_speed_m_s)));
        }
        if z0[4].abs() > sf.max_turn_rate_rad_s {
            return Err(ConfigError::new("simulation.initial_state[4]", format!("omega = {} exceeds safety.max_turn_rate_rad_s = {}", z0[4], sf.max_turn_rate_rad_s)));
        }
        within("simulation.initial_state[2]", z0[2], -1e3, 1e3)?;

        for (name, r) in [("rt.plant", &self.rt.plant), ("rt.controller", &self.rt.controller)] {
            if let Some(p) = r.fifo_priority {
                if !(1..=99).contains(&p) {
                    return Err(ConfigError::new(format!("{name}.fifo_priority"), format!("{p} must be in 1..=99")));
                }
            }
            if let Some(cpu) = r.cpu {
                // the CPUs this process may run on (its affinity mask), as --cpu checks them
                let n = std::thread::available_parallelism().map_or(1, |n| n.get());
                if cpu >= n {
                    return Err(ConfigError::new(format!("{name}.cpu"), format!("{cpu} must be < {n} (CPUs available to this process)")));
                }
            }
        }

        if let Some(r) = &self.ipc.root_dir {
            if !r.starts_with('/') {
                return Err(ConfigError::new("ipc.root_dir", format!("{r:?} must be an absolute path")));
            }
        }
        self.assurance.validate()?;

        self.validate_input_bound()
    }

    /// u_max must exceed ||u_d(t)|| along the whole reference, or u~max = u_max - ||u_d|| <= 0.
    fn validate_input_bound(&self) -> Result<(), ConfigError> {
        let nominal = self.robot.params().gains();
        let reference = self.reference.reference();
        let steps = self.simulation.steps();
        let mut worst = (0.0f64, 0.0f64);
        for k in 0..=steps {
            let t = k as f64 * self.simulation.period_s;
            let ud = reference.at(t).feed_forward(&nominal).norm();
            if !ud.is_finite() {
                return Err(ConfigError::new("reference", format!("feed-forward input is not finite at t = {t} s")));
            }
            if ud > worst.0 {
                worst = (ud, t);
            }
        }
        if self.limits.u_max <= worst.0 {
            return Err(ConfigError::new(
                "limits.u_max",
                format!(
                    "{} must be > max ||u_d|| = {:.6} (reached at t = {} s on the {} reference)",
                    self.limits.u_max,
                    worst.0,
                    worst.1,
                    self.reference.kind.name()
                ),
            ));
        }
        Ok(())
    }

    /// Applies the command line's named choices (None: keep the file's or the default).
    pub fn apply_choices(&mut self, formulation: Option<Formulation>, vertices: Option<VertexSet>, reference: Option<ReferenceKind>) {
        if let Some(f) = formulation {
            self.controller.formulation = f;
        }
        if let Some(v) = vertices {
            self.controller.vertices = v;
        }
        if let Some(r) = reference {
            self.reference.kind = r;
        }
    }

    /// Overrides applied from the command line are re-validated by the caller.
    pub fn nominal(&self) -> RobotParams {
        self.robot.params()
    }
}

/// `lo <= v <= hi`, finite: the plausible range of a physical value (see [`Config::validate`]).
fn within(field: &str, v: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(ConfigError::new(field, format!("{v:?} is outside the plausible range [{lo:e}, {hi:e}]")))
    }
}

fn finite(field: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(ConfigError::new(field, format!("{v} must be a finite number")))
    }
}

fn positive(field: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::new(field, format!("{v} must be > 0 and finite")))
    }
}

fn nonzero(field: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v != 0.0 {
        Ok(())
    } else {
        Err(ConfigError::new(field, format!("{v} must be finite and != 0")))
    }
}

fn range(field: &str, r: [f64; 2]) -> Result<(), ConfigError> {
    positive(&format!("{field}[0]"), r[0])?;
    positive(&format!("{field}[1]"), r[1])?;
    if r[0] > r[1] {
        return Err(ConfigError::new(field, format!("[{}, {}] is empty: min must be <= max", r[0], r[1])));
    }
    Ok(())
}

fn symmetric_check<const N: usize>(field: &str, m: &[[f64; N]; N]) -> Result<(), ConfigError> {
    for (i, row) in m.iter().enumerate() {
        for (j, v) in row.iter().enumerate() {
            finite(&format!("{field}[{i}][{j}]"), *v)?;
            let t = m[j][i];
            if (v - t).abs() > 1e-12 * (1.0 + v.abs().max(t.abs())) {
                return Err(ConfigError::new(field, format!("must be symmetric: [{i}][{j}] = {v} but [{j}][{i}] = {t}")));
            }
        }
    }
    Ok(())
}

fn positive_definite_5(field: &str, m: &[[f64; 5]; 5]) -> Result<(), ConfigError> {
    symmetric_check(field, m)?;
    let mat = nalgebra::Matrix5::from_fn(|i, j| m[i][j]);
    pd_eig(field, mat.symmetric_eigenvalues().min())
}

fn positive_definite_2(field: &str, m: &[[f64; 2]; 2]) -> Result<(), ConfigError> {
    symmetric_check(field, m)?;
    let mat = nalgebra::Matrix2::from_fn(|i, j| m[i][j]);
    pd_eig(field, mat.symmetric_eigenvalues().min())
}

fn pd_eig(field: &str, min_eig: f64) -> Result<(), ConfigError> {
    if min_eig > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::new(field, format!("must be positive definite: smallest eigenvalue {min_eig:e} is not > 0")))
    }
}

/// Best-effort dotted key path at a byte offset of TOML text, for error messages.
/// Every key of `given` that is a table in `shape` (the default configuration) must be a table
/// too, and the items of an array of tables (`[[simulation.cases]]`) tables.
fn check_tables(given: &toml::Table, shape: &toml::Table, path: &str) -> Result<(), ConfigError> {
    for (key, value) in given {
        let field = if path.is_empty() { key.clone() } else { format!("{path}.{key}") };
        match (shape.get(key), value) {
            (Some(toml::Value::Table(inner)), toml::Value::Table(v)) => check_tables(v, inner, &field)?,
            (Some(toml::Value::Table(_)), other) => {
                return Err(ConfigError::new(field.clone(), format!("must be a table ([{field}] or {field} = {{ ... }}), not {} {other}", a_type(other))));
            }
            (Some(toml::Value::Array(items)), toml::Value::Array(v)) if items.first().is_some_and(toml::Value::is_table) => {
                for (i, item) in v.iter().enumerate() {
                    match item {
                        toml::Value::Table(t) => check_tables(t, items[0].as_table().expect("checked above"), &format!("{field}[{i}]"))?,
                        other => return Err(ConfigError::new(format!("{field}[{i}]"), format!("must be a table ([[{field}]] or {{ ... }}), not {} {other}", a_type(other)))),
                    }
                }
            }
            _ => {}
        }
    }
    Ok(())
}

fn a_type(v: &toml::Value) -> &'static str {
    match v {
        toml::Value::Array(_) => "the array",
        toml::Value::String(_) => "the string",
        toml::Value::Table(_) => "the table",
        _ => "the value",
    }
}

/// The dotted key of the TOML line holding byte `offset` of `text` (for a serde error's span),
/// with the index of an array of tables: `simulation.mass_kg`, `case[2].duration`.
pub fn locate_key(text: &str, offset: usize) -> String {
    let mut table = String::new();
    let mut key = String::new();
    let mut pos = 0;
    let mut arrays: std::collections::HashMap<String, usize> = std::collections::HashMap::new();
    for line in text.split_inclusive('\n') {
        let trimmed = line.trim();
        if trimmed.starts_with("[[") {
            let name = trimmed.trim_matches(|c| c == '[' || c == ']').trim().to_string();
            let n = arrays.entry(name.clone()).and_modify(|n| *n += 1).or_insert(0);
            table = format!("{name}[{n}]");
            key.clear();
        } else if trimmed.starts_with('[') {
            table = trimmed.trim_matches(|c| c == '[' || c == ']').trim().to_string();
            key.clear();
        } else if let Some((k, _)) = trimmed.split_once('=') {
            key = k.trim().to_string();
        }
        pos += line.len();
        if pos > offset {
            break;
        }
    }
    match (table.is_empty(), key.is_empty()) {
        (true, true) => "config".into(),
        (true, false) => key,
        (false, true) => table,
        (false, false) => format!("{table}.{key}"),
    }
}

/// Fixed-size arrays of the configuration read at exactly their length: the `toml` crate
/// hands serde's array impls the first N elements and drops the rest, so
/// `mass_scale = [1.0, 1.2, 1.5]` would silently design for [1.0, 1.2].
mod exact {
    use serde::de::{Deserialize, Deserializer, Error};

    fn sized<'de, D: Deserializer<'de>, T, const N: usize>(v: Vec<T>, what: &str) -> Result<[T; N], D::Error> {
        let n = v.len();
        v.try_into().map_err(|_| D::Error::invalid_length(n, &format!("{N} {what}").as_str()))
    }

    pub(super) fn array<'de, D: Deserializer<'de>, const N: usize>(d: D) -> Result<[f64; N], D::Error> {
        sized::<D, f64, N>(Vec::<f64>::deserialize(d)?, "numbers")
    }

    pub(super) fn matrix<'de, D: Deserializer<'de>, const N: usize>(d: D) -> Result<[[f64; N]; N], D::Error> {
        let rows = Vec::<Vec<f64>>::deserialize(d)?
            .into_iter()
            .map(|r| sized::<D, f64, N>(r, "numbers in each row"))
            .collect::<Result<Vec<[f64; N]>, D::Error>>()?;
        sized::<D, [f64; N], N>(rows, "rows")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_paper_and_valid() {
        let c = Config::default();
        c.validate().unwrap();
        assert_eq!(c.simulation.steps(), 200);
        assert_eq!(c.robot.params(), RobotParams::LABMATE);
        let b = c.uncertainty.beta_interval(&c.nominal());
        assert!((b.max - 1.0 / 6.0).abs() < 1e-15 && (b.min - 1.0 / 9.0).abs() < 1e-15);
        let a = c.uncertainty.alpha_interval(&c.nominal());
        assert!((a.max - 0.325 / 0.15).abs() < 1e-12 && (a.min - a.max / 1.5).abs() < 1e-12);
    }

    #[test]
    fn empty_text_is_default_and_round_trips() {
        assert_eq!(Config::from_toml("").unwrap(), Config::default());
        let text = Config::default().to_toml();
        assert_eq!(Config::from_toml(&text).unwrap(), Config::default());
    }

    fn err(text: &str) -> ConfigError {
        Config::from_toml(text).unwrap_err()
    }

    #[test]
    fn a_section_given_as_an_array_is_refused_not_read_by_position() {
        for (text, field) in [
            ("robot = [1, 2]", "robot"),
            ("limits = [4.0]", "limits"),
            ("uncertainty = [[1, 1.5], [1, 1.5]]", "uncertainty"),
            ("robot = 80.0", "robot"),
            ("[simulation]\ncases = [[2.0, 2.0]]", "simulation.cases[0]"),
            ("[simulation]\ncases = [{ mass_scale = 1.0, inertia_scale = 1.0 }, [2.0, 2.0]]", "simulation.cases[1]"),
        ] {
            let e = err(text);
            assert_eq!(e.field, field, "{text}: {e}");
            assert!(e.message.contains("must be a table"), "{text}: {e}");
        }
        // tables, inline or not, and arrays of tables stay as they were
        let c = Config::from_toml("robot = { mass_kg = 90.0 }\n[[simulation.cases]]\nmass_scale = 1.25\ninertia_scale = 1.0\n").unwrap();
        assert_eq!(c.robot.mass_kg, 90.0);
        assert_eq!(c.simulation.cases.len(), 1);
    }

    #[test]
    fn bad_values_name_the_field() {
        assert_eq!(err("[simulation]\nperiod_s = 0.0").field, "simulation.period_s");
        assert_eq!(err("[simulation]\nperiod_s = -1.0").field, "simulation.period_s");
        assert_eq!(err("[robot]\nmass_kg = -80.0").field, "robot.mass_kg");
        assert_eq!(err("[limits]\nu_max = 0.0").field, "limits.u_max");
        assert_eq!(err("[uncertainty]\nmass_scale = [1.5, 1.0]").field, "uncertainty.mass_scale");
        assert_eq!(err("[weights]\nr = [[-1.0, 0.0], [0.0, 1.0]]").field, "weights.r");
        let q1 = "[weights]\nq1 = [[1,0,0,0,0],[0,1,0,0,0],[0,0,0,0,0],[0,0,0,1,0],[0,0,0,0,1]]";
        assert_eq!(err(q1).field, "weights.q1");
        let q1_asym = "[weights]\nq1 = [[1,0.5,0,0,0],[0,1,0,0,0],[0,0,1,0,0],[0,0,0,1,0],[0,0,0,0,1]]";
        assert_eq!(err(q1_asym).field, "weights.q1");
        assert!(err("[simulation]\ncases = []").field.starts_with("simulation.cases"));
        for margin in ["-0.01", "1.5", "nan"] {
            assert_eq!(err(&format!("[controller]\nahead_margin = {margin}")).field, "controller.ahead_margin", "{margin}");
        }
        // positive, but not one step long: no run at all
        for tiny in ["5e-324", "1e-12"] {
            let e = err(&format!("[simulation]\nduration_s = {tiny}"));
            assert_eq!(e.field, "simulation.duration_s", "{e}");
            assert!(e.to_string().contains("no control step"), "{e}");
        }
        // too many steps: the message names the option that usually sets it
        let e = err("[simulation]\nduration_s = 1e8");
        assert_eq!(e.field, "simulation.duration_s", "{e}");
        assert!(e.to_string().contains("more than 1e7 steps") && e.to_string().contains("--duration"), "{e}");
    }

    /// A fixed-size array with more (or fewer) elements than it has is refused, naming the
    /// key, never cut to its first elements (the polytope would be smaller than written).
    #[test]
    fn arrays_of_the_wrong_length_are_refused_naming_the_key() {
        for (text, field) in [
            ("[uncertainty]\nmass_scale = [1.0, 1.2, 1.5]", "uncertainty.mass_scale"),
            ("[uncertainty]\ninertia_scale = [1.0, 1.2, \"x\"]", "uncertainty.inertia_scale"),
            ("[uncertainty]\nhalf_axle_scale = [1.0]", "uncertainty.half_axle_scale"),
            ("[simulation]\ninitial_state = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]", "simulation.initial_state"),
            ("[weights]\nr = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]", "weights.r"),
            ("[weights]\nr = [[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]", "weights.r"),
        ] {
            let e = err(text);
            assert_eq!(e.field, field, "{text}: {e:?}");
            assert!(e.message.contains("invalid length") || e.message.contains("invalid type"), "{text}: {}", e.message);
        }
        let ok = Config::from_toml("[uncertainty]\nmass_scale = [1.0, 1.25]").unwrap();
        assert_eq!(ok.uncertainty.mass_scale, [1.0, 1.25]);
    }

    #[test]
    fn input_bound_must_exceed_feed_forward() {
        // The figure-eight needs a non-zero feed-forward; a tiny u_max cannot cover it.
        let e = err("[reference]\nkind = \"figure-eight\"\n[limits]\nu_max = 0.01");
        assert_eq!(e.field, "limits.u_max");
        assert!(e.message.contains("max ||u_d||"), "{}", e.message);
    }

    #[test]
    fn unknown_keys_and_types_are_rejected_with_location() {
        let e = err("[robot]\nmass = 80.0");
        assert!(e.message.contains("unknown field"), "{e}");
        assert!(e.field.starts_with("robot"), "{e:?}");
        let e = err("[simulation]\nperiod_s = \"fast\"");
        assert_eq!(e.field, "simulation.period_s");
        assert!(err("not toml at all [[[").to_string().contains("invalid configuration"));
    }
}

#[cfg(test)]
mod deploy_example {
    #[test]
    fn deploy_paper_toml_is_the_default_scenario() {
        let text = include_str!("../../deploy/paper.toml");
        assert_eq!(super::Config::from_toml(text).unwrap(), super::Config::default());
    }
}
