//! The pendulum of gymnasium's Pendulum-v1 (docs/design.md §3), so results compare with that ecosystem.
//!
//! θ = 0 is upright. One control step of dt with torque u clipped to ±u_max:
//! θ̇' = clip(θ̇ + (3g/(2l) sin θ + 3/(m l²) u) dt, ±θ̇_max), θ' = θ + θ̇' dt.
//! The state is x = [θ (unwrapped), θ̇]; success is |wrap(θ_T)| < 0.1π. The load torque
//! m g l / 2 = 5 exceeds u_max = 2, so the pendulum must swing to get up.

use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

use crate::env::{Dims, Environment, SimError, check_action, check_condition, check_state_len};
use crate::params::{ParamError, non_negative, positive};

/// Every physical and task parameter of the pendulum.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PendulumParams {
    /// Gravitational acceleration g (m/s²).
    pub gravity: f64,
    /// Mass m (kg).
    pub mass: f64,
    /// Length l (m).
    pub length: f64,
    /// Control step dt (s).
    pub dt: f64,
    /// Torque limit u_max (N·m); actions are clipped to ±u_max.
    pub max_torque: f64,
    /// Speed limit θ̇_max (rad/s); the velocity is clipped to ±θ̇_max after each step.
    pub max_speed: f64,
    /// Horizon T: states per trajectory.
    pub horizon: usize,
    /// Success threshold on |wrap(θ_T)|, in units of π.
    pub success_angle_over_pi: f64,
    /// Task conditions, each [θ0 / π, θ̇0 (rad/s)] (Table I: 0.55, 0.7, 0.85, 1.0 with θ̇0 = 0).
    pub conditions: Vec<[f64; 2]>,
}

impl Default for PendulumParams {
    fn default() -> Self {
        Self {
            gravity: 10.0,
            mass: 1.0,
            length: 1.0,
            dt: 0.05,
            max_torque: 2.0,
            max_speed: 8.0,
            horizon: 100,
            success_angle_over_pi: 0.1,
            conditions: vec![[0.55, 0.0], [0.7, 0.0], [0.85, 0.0], [1.0, 0.0]],
        }
    }
}

impl PendulumParams {
    /// Checks every value's range; the error names the key.
    pub fn validate(&self) -> Result<(), ParamError> {
        non_negative("gravity", self.gravity)?;
        positive("mass", self.mass)?;
        positive("length", self.length)?;
        positive("dt", self.dt)?;
        positive("max_torque", self.max_torque)?;
        positive("max_speed", self.max_speed)?;
        if self.horizon < 2 {
            return Err(ParamError::new("horizon", self.horizon, "must be >= 2"));
        }
        let s = self.success_angle_over_pi;
        if !(s.is_finite() && s > 0.0 && s <= 1.0) {
            return Err(ParamError::new(
                "success_angle_over_pi",
                s,
                "must be in (0, 1]",
            ));
        }
        if self.conditions.is_empty() {
            return Err(ParamError::new(
                "conditions",
                "[]",
                "needs at least one condition",
            ));
        }
        for (i, c) in self.conditions.iter().enumerate() {
            for (j, v) in c.iter().enumerate() {
                if !v.is_finite() {
                    return Err(ParamError::new(
                        format!("conditions[{i}][{j}]"),
                        v,
                        "must be a finite number",
                    ));
                }
            }
        }
        Ok(())
    }

    /// The conditions as environment condition vectors [θ0 (rad), θ̇0 (rad/s)].
    pub fn condition_vectors(&self) -> Vec<Vec<f64>> {
        self.conditions
            .iter()
            .map(|&c| Self::condition_vector(c))
            .collect()
    }

    /// One condition as the environment takes it: [θ0 / π, θ̇0] → [θ0, θ̇0].
    pub fn condition_vector(c: [f64; 2]) -> Vec<f64> {
        vec![c[0] * PI, c[1]]
    }
}

/// Wraps an angle to [-π, π).
pub fn wrap_angle(theta: f64) -> f64 {
    (theta + PI).rem_euclid(2.0 * PI) - PI
}

/// Gymnasium's Pendulum-v1 cost of one episode: Σ wrap(θ)² + 0.1 θ̇² + 0.001 u², u clipped to
/// ±`max_torque` (no ½; the negated per-episode reward gymnasium users quote). `xs` is (T × 2),
/// `us` (T × 1), row-major; every step's state and action count.
pub fn gymnasium_cost(xs: &[f64], us: &[f64], max_torque: f64) -> f64 {
    xs.chunks_exact(2)
        .zip(us)
        .map(|(x, &u)| {
            let th = wrap_angle(x[0]);
            let u = u.clamp(-max_torque, max_torque);
            th * th + 0.1 * x[1] * x[1] + 0.001 * u * u
        })
        .sum()
}

/// The pendulum environment.
#[derive(Debug, Clone)]
pub struct Pendulum {
    params: PendulumParams,
    theta: f64,
    theta_dot: f64,
    ready: bool,
}

impl Pendulum {
    /// Creates a pendulum after validating the parameters.
    pub fn new(params: PendulumParams) -> Result<Self, ParamError> {
        params.validate()?;
        Ok(Self {
            params,
            theta: 0.0,
            theta_dot: 0.0,
            ready: false,
        })
    }

    /// The parameters.
    pub fn params(&self) -> &PendulumParams {
        &self.params
    }

    /// One step of the Pendulum-v1 update from (θ, θ̇) with torque u; returns (θ', θ̇').
    pub fn next_state(p: &PendulumParams, theta: f64, theta_dot: f64, u: f64) -> (f64, f64) {
        let u = u.clamp(-p.max_torque, p.max_torque);
        let acc = 3.0 * p.gravity / (2.0 * p.length) * theta.sin()
            + 3.0 / (p.mass * p.length * p.length) * u;
        let theta_dot = (theta_dot + acc * p.dt).clamp(-p.max_speed, p.max_speed);
        (theta + theta_dot * p.dt, theta_dot)
    }
}

impl Environment for Pendulum {
    fn dims(&self) -> Dims {
        Dims {
            dx: 2,
            du: 1,
            horizon: self.params.horizon,
            dt: self.params.dt,
        }
    }

    fn condition_len(&self) -> usize {
        2
    }

    fn reset(&mut self, condition: &[f64]) -> Result<(), SimError> {
        check_condition(condition, 2, "[θ0 (rad), θ̇0 (rad/s)]")?;
        self.theta = condition[0];
        self.theta_dot = condition[1];
        self.ready = true;
        Ok(())
    }

    fn step(&mut self, u: &[f64]) -> Result<(), SimError> {
        check_action(u, 1)?;
        if !self.ready {
            return Err(SimError::NotReset);
        }
        let (theta, theta_dot) = Self::next_state(&self.params, self.theta, self.theta_dot, u[0]);
        self.theta = theta;
        self.theta_dot = theta_dot;
        crate::counter::count_step();
        Ok(())
    }

    fn observe(&self, x: &mut [f64]) -> Result<(), SimError> {
        check_state_len(x, 2)?;
        x[0] = self.theta;
        x[1] = self.theta_dot;
        Ok(())
    }

    fn is_success(&self, x: &[f64]) -> bool {
        self.goal_error(x) < self.params.success_angle_over_pi * PI
    }

    fn goal_error(&self, x: &[f64]) -> f64 {
        x.first().map_or(f64::INFINITY, |&t| wrap_angle(t).abs())
    }

    fn benchmark_cost(&self, xs: &[f64], us: &[f64]) -> Option<f64> {
        Some(gymnasium_cost(xs, us, self.params.max_torque))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pend() -> Pendulum {
        Pendulum::new(PendulumParams::default()).expect("default params are valid")
    }

    /// Hand-computed Pendulum-v1 steps (g = 10, m = l = 1, dt = 0.05):
    /// acc = 15 sin θ + 3 u, θ̇' = clip(θ̇ + 0.05 acc, ±8), θ' = θ + 0.05 θ̇'.
    #[test]
    fn step_matches_hand_computed_values() {
        let mut p = pend();
        // θ = π/2, θ̇ = 0, u = 1: acc = 15 + 3 = 18; θ̇' = 0.9; θ' = π/2 + 0.045.
        p.reset(&[PI / 2.0, 0.0]).unwrap();
        p.step(&[1.0]).unwrap();
        let mut x = [0.0; 2];
        p.observe(&mut x).unwrap();
        assert!((x[1] - 0.9).abs() < 1e-15, "{x:?}");
        assert!((x[0] - (PI / 2.0 + 0.045)).abs() < 1e-15, "{x:?}");

        // Torque clipping: u = 10 acts as 2. θ = 0, θ̇ = 1: acc = 6; θ̇' = 1.3; θ' = 0.065.
        p.reset(&[0.0, 1.0]).unwrap();
        p.step(&[10.0]).unwrap();
        p.observe(&mut x).unwrap();
        assert!(
            (x[1] - 1.3).abs() < 1e-15 && (x[0] - 0.065).abs() < 1e-15,
            "{x:?}"
        );

        // Negative clipping: u = -7 acts as -2. θ = -π/6, θ̇ = 0: acc = -7.5 - 6 = -13.5.
        p.reset(&[-PI / 6.0, 0.0]).unwrap();
        p.step(&[-7.0]).unwrap();
        p.observe(&mut x).unwrap();
        assert!((x[1] + 0.675).abs() < 1e-15, "{x:?}");
        assert!((x[0] - (-PI / 6.0 - 0.03375)).abs() < 1e-15, "{x:?}");

        // Speed clipping: θ̇ = 7.9, θ = π/2, u = 2: 7.9 + 0.05·21 = 8.95 → 8; θ' = π/2 + 0.4.
        p.reset(&[PI / 2.0, 7.9]).unwrap();
        p.step(&[2.0]).unwrap();
        p.observe(&mut x).unwrap();
        assert_eq!(x[1], 8.0);
        assert!((x[0] - (PI / 2.0 + 0.4)).abs() < 1e-15, "{x:?}");

        // And the negative speed limit.
        p.reset(&[-PI / 2.0, -7.9]).unwrap();
        p.step(&[-2.0]).unwrap();
        p.observe(&mut x).unwrap();
        assert_eq!(x[1], -8.0);
    }

    #[test]
    fn theta_stays_unwrapped_and_success_wraps() {
        let mut p = pend();
        p.reset(&[2.0 * PI - 0.01, 8.0]).unwrap();
        p.step(&[0.0]).unwrap();
        let mut x = [0.0; 2];
        p.observe(&mut x).unwrap();
        assert!(x[0] > 2.0 * PI, "θ must not be wrapped in the state: {x:?}");
        assert!(p.is_success(&[2.0 * PI + 0.05, 0.0]));
        assert!(p.is_success(&[-0.09 * PI, 0.0]));
        assert!(!p.is_success(&[0.11 * PI, 0.0]));
        assert!(!p.is_success(&[PI, 0.0]));
        assert!((p.goal_error(&[-2.0 * PI - 0.2, 0.0]) - 0.2).abs() < 1e-12);
    }

    #[test]
    fn bad_actions_are_errors_and_leave_the_state() {
        let mut p = pend();
        assert_eq!(p.step(&[0.0]), Err(SimError::NotReset));
        p.reset(&[1.0, 0.5]).unwrap();
        assert_eq!(
            p.step(&[0.0, 1.0]),
            Err(SimError::ActionLength {
                expected: 1,
                got: 2
            })
        );
        assert!(matches!(
            p.step(&[f64::NAN]),
            Err(SimError::NonFiniteAction { index: 0, .. })
        ));
        assert!(matches!(
            p.step(&[f64::INFINITY]),
            Err(SimError::NonFiniteAction { .. })
        ));
        let mut x = [0.0; 2];
        p.observe(&mut x).unwrap();
        assert_eq!(x, [1.0, 0.5]);
        assert!(p.reset(&[1.0]).is_err());
        assert!(p.reset(&[f64::NAN, 0.0]).is_err());
    }

    #[test]
    fn deterministic() {
        let run = || {
            let mut p = pend();
            let us: Vec<f64> = (0..99)
                .map(|t| ((t * 7919) % 13) as f64 / 3.0 - 2.0)
                .collect();
            crate::env::rollout_open_loop(&mut p, &[PI, 0.0], &us).unwrap()
        };
        let a = run();
        let b = run();
        assert_eq!(
            a.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            b.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    }

    #[test]
    fn validation_names_the_key() {
        let p = PendulumParams {
            dt: -0.1,
            ..Default::default()
        };
        assert_eq!(p.validate().unwrap_err().key, "dt");
        let p = PendulumParams {
            conditions: vec![[0.5, f64::NAN]],
            ..Default::default()
        };
        assert_eq!(p.validate().unwrap_err().key, "conditions[0][1]");
        let p = PendulumParams {
            horizon: 1,
            ..Default::default()
        };
        assert_eq!(p.validate().unwrap_err().key, "horizon");
    }

    #[test]
    fn default_conditions_are_table_one() {
        let c = PendulumParams::default().condition_vectors();
        let want = [0.55, 0.7, 0.85, 1.0];
        assert_eq!(c.len(), 4);
        for (ci, w) in c.iter().zip(want) {
            assert!((ci[0] - w * PI).abs() < 1e-15 && ci[1] == 0.0);
        }
    }
}
