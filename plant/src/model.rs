//! The simulated robot as the loop sees it: a `read` / `write` / `advance` hardware interface
//! (as in ros2_control), with the *true* mass and inertia.
//!
//! The loop around it is thin: `read()` the measurement of sample k, `write()` the input that
//! holds over the period, `advance()` one period. The integration is
//! [`shared::model::integrate_zoh`], exactly as `controller offline` calls it, so a lockstep run
//! reproduces the single-process simulation bit for bit.

use shared::config::Config;
use shared::contract::StateSample;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use shared::model::{integrate_zoh, Input, InputGains, State};

/// Gaussian measurement noise on the published state (never on the integrated one): one
/// standard deviation per state component, from a seeded generator (runs repeat exactly).
#[derive(Debug, Clone)]
pub struct StateNoise {
    sigma: [f64; 5],
    rng: ChaCha8Rng,
}

impl StateNoise {
    pub fn new(sigma: [f64; 5], seed: u64) -> StateNoise {
        StateNoise { sigma, rng: ChaCha8Rng::seed_from_u64(seed) }
    }

    /// A standard normal draw (Box-Muller; no allocation).
    fn normal(&mut self) -> f64 {
        let u1: f64 = 1.0 - self.rng.gen::<f64>();
        let u2: f64 = self.rng.gen::<f64>();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    fn apply(&mut self, z: &mut [f64; 5]) {
        for (i, v) in z.iter_mut().enumerate() {
            if self.sigma[i] > 0.0 {
                *v += self.sigma[i] * self.normal();
            }
        }
    }
}

/// The plant: true input gains, state, the input currently held, and the sampling grid.
#[derive(Debug, Clone)]
pub struct Plant {
    gains: InputGains,
    z: State,
    u: Input,
    period_s: f64,
    substeps: u32,
    run_id: u64,
    noise: Option<StateNoise>,
}

impl Plant {
    /// The configured robot with mass and inertia scaled (the plant case), at the configured
    /// initial state, input zero. `run_id` goes into every published sample.
    pub fn new(config: &Config, mass_scale: f64, inertia_scale: f64, run_id: u64) -> Plant {
        let sim = &config.simulation;
        Plant {
            gains: config.nominal().with_scales(mass_scale, inertia_scale).gains(),
            z: sim.initial_state(),
            u: Input::zeros(),
            period_s: sim.period_s,
            substeps: sim.rk4_substeps,
            run_id,
            noise: None,
        }
    }

    /// Publishes measurements with this noise from now on (the integration is unaffected).
    pub fn set_noise(&mut self, noise: StateNoise) {
        self.noise = Some(noise);
    }

    /// The measurement of sample `seq`: plant time `seq * T` (computed, not accumulated, as in
    /// the offline loop), the current state, the given flags. `send_mono_ns` is stamped at
    /// publish. With [`StateNoise`], the measurement is the state plus noise.
    #[inline]
    pub fn read(&mut self, seq: u64, flags: u32) -> StateSample {
        let mut z = self.state_array();
        if let Some(noise) = &mut self.noise {
            noise.apply(&mut z);
        }
        StateSample::new(self.run_id, seq, self.time_of(seq), z, flags)
    }

    /// The true (integrated) state, as plant.csv logs it.
    #[inline]
    pub fn state_array(&self) -> [f64; 5] {
        [self.z[0], self.z[1], self.z[2], self.z[3], self.z[4]]
    }

    /// Plant time of sample `seq`, seconds.
    #[inline]
    pub fn time_of(&self, seq: u64) -> f64 {
        shared::contract::plant_time_of(seq, self.period_s)
    }

    /// Sets the input applied (held constant) over the next period.
    #[inline]
    pub fn write(&mut self, u: Input) {
        self.u = u;
    }

    /// Integrates one sampling period under zero-order hold of the written input.
    #[inline]
    pub fn advance(&mut self) {
        self.z = integrate_zoh(&self.gains, &self.z, &self.u, self.period_s, self.substeps);
    }

    /// Continues from `z` (a restarted plant resuming its predecessor's last logged state).
    pub fn set_state(&mut self, z: State) {
        self.z = z;
    }

    pub fn state(&self) -> &State {
        &self.z
    }

    pub fn input(&self) -> Input {
        self.u
    }

    pub fn gains(&self) -> InputGains {
        self.gains
    }

    pub fn substeps(&self) -> u32 {
        self.substeps
    }

    pub fn period_s(&self) -> f64 {
        self.period_s
    }

    pub fn run_id(&self) -> u64 {
        self.run_id
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn read_write_advance_is_the_offline_integration() {
        let config = Config::default();
        let mut plant = Plant::new(&config, 1.25, 1.5, 7);
        let truth = config.nominal().with_scales(1.25, 1.5).gains();
        let mut z = config.simulation.initial_state();
        for k in 0..50u64 {
            let s = plant.read(k, 0);
            assert_eq!(s.seq, k);
            assert_eq!(s.plant_run_id, 7);
            assert_eq!(s.plant_time_s.to_bits(), (k as f64 * 0.1).to_bits());
            assert_eq!(s.z.map(f64::to_bits), [z[0], z[1], z[2], z[3], z[4]].map(f64::to_bits));
            let u = Input::new((k as f64 * 0.3).sin() * 3.0, (k as f64 * 0.7).cos() * 2.0);
            plant.write(u);
            plant.advance();
            z = integrate_zoh(&truth, &z, &u, 0.1, config.simulation.rk4_substeps);
        }
        assert_eq!(plant.state(), &z);
    }

    #[test]
    fn noise_is_on_the_measurement_only_seeded_and_of_the_given_size() {
        let config = Config::default();
        let mut clean = Plant::new(&config, 1.0, 1.0, 1);
        let mut noisy = Plant::new(&config, 1.0, 1.0, 1);
        let sigma = [0.01, 0.0, 0.002, 0.05, 0.0];
        noisy.set_noise(StateNoise::new(sigma, 42));
        let mut again = Plant::new(&config, 1.0, 1.0, 1);
        again.set_noise(StateNoise::new(sigma, 42));
        let n = 4000;
        let mut sq = [0.0; 5];
        for k in 0..n {
            let (c, s, a) = (clean.read(k, 0), noisy.read(k, 0), again.read(k, 0));
            assert_eq!(s.z, a.z, "same seed, same noise");
            for (i, acc) in sq.iter_mut().enumerate() {
                *acc += (s.z[i] - c.z[i]).powi(2);
            }
            for p in [&mut clean, &mut noisy, &mut again] {
                p.write(Input::new(1.0, 0.5));
                p.advance();
            }
            assert_eq!(clean.state(), noisy.state(), "the integration never sees the noise");
        }
        for i in 0..5 {
            let measured = (sq[i] / n as f64).sqrt();
            assert!((measured - sigma[i]).abs() <= 0.05 * sigma[i], "component {i}: {measured} vs {}", sigma[i]);
        }
    }

    #[test]
    fn true_gains_follow_the_scales() {
        let config = Config::default();
        let p = Plant::new(&config, 1.5, 1.25, 1);
        let g = config.nominal().gains();
        assert!((p.gains().beta - g.beta / 1.5).abs() < 1e-15);
        assert!((p.gains().alpha - g.alpha / 1.25).abs() < 1e-15);
    }
}
