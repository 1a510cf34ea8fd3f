//! The safe-state input: what the plant's watchdog applies, and what the controller sends
//! instead of a feedback law once it has rejected `safety.watchdog_periods` states in a row.
//! One function of plain data, so both processes (and a rig driver) compute the same input.

use crate::config::{Config, SafeState};
use crate::model::{Input, InputGains, State, IOMEGA, IV};

/// The safe state the watchdog switches to, with what it needs to compute its input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafeInput {
    pub kind: SafeState,
    /// Largest input gains the robot may have (see [`SafeInput::from_config`]).
    pub gains: InputGains,
    pub period_s: f64,
    pub u_max: f64,
}

impl SafeInput {
    /// The configured safe state. The brake divides by the *largest* gains the robot may
    /// have: the upper ends of the configured beta and alpha intervals, or the true gains of
    /// the simulated robot if they are larger (a plant outside the configured box). With
    /// v' = beta u1 exact under zero-order hold, u1 = -v / (beta_hi T) changes v by
    /// -v beta / beta_hi, so v ends the period between 0 and its old value: it never overshoots
    /// through zero; likewise omega.
    pub fn from_config(config: &Config, true_gains: InputGains) -> SafeInput {
        let nominal = config.nominal();
        let beta = config.uncertainty.beta_interval(&nominal).max.max(true_gains.beta);
        let alpha = config.uncertainty.alpha_interval(&nominal).max.max(true_gains.alpha);
        SafeInput {
            kind: config.safety.safe_state,
            gains: InputGains { beta, alpha },
            period_s: config.simulation.period_s,
            u_max: config.limits.u_max,
        }
    }

    /// The input for one period in the safe state at state `z`:
    /// * `zero`: u = 0 (the robot coasts: v and omega stay as they are, the model has no
    ///   friction);
    /// * `brake`: u1 = -v / (beta_hi T), u2 = -omega / (alpha_hi T), scaled down together so
    ///   ||u|| <= u_max. Scaling keeps each component's sign and shrinks it, so it still never
    ///   overshoots; over successive periods v and omega go to zero.
    #[inline]
    pub fn input(&self, z: &State) -> Input {
        self.command(z).0
    }

    /// [`SafeInput::input`], and whether it was scaled down to the input bound (a command
    /// sent with it carries SATURATED).
    pub fn command(&self, z: &State) -> (Input, bool) {
        match self.kind {
            SafeState::Zero => (Input::zeros(), false),
            SafeState::Brake => {
                let u = Input::new(
                    -z[IV] / (self.gains.beta * self.period_s),
                    -z[IOMEGA] / (self.gains.alpha * self.period_s),
                );
                let n = u.norm();
                if n.is_finite() && n > self.u_max {
                    (u * (self.u_max / n), true)
                } else if n.is_finite() {
                    (u, false)
                } else {
                    (Input::zeros(), false)
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::integrate_zoh;

    #[test]
    fn brake_stays_in_the_bound_never_overshoots_and_stops_the_robot() {
        let mut config = Config::default();
        config.safety.safe_state = SafeState::Brake;
        for (ms, is) in [(1.0, 1.0), (1.25, 1.5), (1.5, 1.0), (0.5, 0.5)] {
            let truth = config.nominal().with_scales(ms, is).gains();
            let safe = SafeInput::from_config(&config, truth);
            let mut z = State::new(1.0, 2.0, 0.3, 2.5, -1.7);
            let mut stopped_at = None;
            for k in 0..400 {
                let u = safe.input(&z);
                assert!(u.norm() <= config.limits.u_max * (1.0 + 1e-12), "||u|| = {}", u.norm());
                let next = integrate_zoh(&truth, &z, &u, config.simulation.period_s, config.simulation.rk4_substeps);
                for i in [IV, IOMEGA] {
                    // same sign or zero, never larger: no overshoot through zero
                    assert!(next[i] * z[i] >= -1e-15 && next[i].abs() <= z[i].abs() + 1e-15, "k {k} i {i}: {} -> {}", z[i], next[i]);
                }
                z = next;
                if stopped_at.is_none() && z[IV].abs() < 1e-3 && z[IOMEGA].abs() < 1e-3 {
                    stopped_at = Some(k);
                }
            }
            assert!(stopped_at.is_some(), "mass x{ms}: not stopped: {z:?}");
        }
    }

    #[test]
    fn zero_safe_state_is_zero_torque_and_bad_states_give_zero() {
        let mut config = Config::default();
        config.safety.safe_state = SafeState::Zero;
        let g = config.nominal().gains();
        let z = State::new(0.0, 0.0, 0.0, 1.0, 1.0);
        assert_eq!(SafeInput::from_config(&config, g).input(&z), Input::zeros());
        config.safety.safe_state = SafeState::Brake;
        let nan = State::new(0.0, 0.0, 0.0, f64::NAN, 1.0);
        assert_eq!(SafeInput::from_config(&config, g).input(&nan), Input::zeros());
    }
}
