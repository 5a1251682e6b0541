//! Costs ℓ(x, u) with analytic first and second derivatives (docs/design.md §5).
//!
//! A [`Cost`] evaluates one time step; `to_go` counts the steps after it (0 at the last state
//! x_T, the paper's 1-based T; index T − 1 of a trajectory), where the final-step multiplier or
//! the final-only terms apply. Costs are positive (lower is better); the paper's tables print their
//! negation, which the reports show beside ours.

pub mod derivatives;
pub mod expansion;
pub mod peg;
pub mod pendulum;

#[cfg(test)]
mod fd_check;

pub use derivatives::CostDerivatives;
pub use peg::{PegCost, PegCostParams};
pub use pendulum::{AngleTerm, PendulumCost, PendulumCostParams, gymnasium_cost, wrap_angle};

/// One step's cost and its derivatives in x and u.
pub trait Cost: Send + Sync {
    /// (dX, dU) this cost expects.
    fn dims(&self) -> (usize, usize);

    /// ℓ(x, u) at one step.
    fn value(&self, x: &[f64], u: &[f64], to_go: usize) -> f64;

    /// ℓ and its derivatives ℓx, ℓu, ℓxx, ℓuu, ℓux at one step, written into `out`.
    fn derivatives(&self, x: &[f64], u: &[f64], to_go: usize, out: &mut CostDerivatives);

    /// The total cost of a trajectory: `xs` (T × dX) and `us` (T × dU), row-major.
    fn trajectory_cost(&self, xs: &[f64], us: &[f64]) -> f64 {
        let (dx, du) = self.dims();
        let t = xs.len() / dx;
        (0..t)
            .map(|s| {
                self.value(
                    &xs[s * dx..(s + 1) * dx],
                    &us[s * du..(s + 1) * du],
                    t - 1 - s,
                )
            })
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::fd_check::max_derivative_error;
    use super::*;
    use crate::rng::Rng;

    fn unwrapped() -> PendulumCostParams {
        PendulumCostParams {
            angle: AngleTerm::Unwrapped,
            final_multiplier: 1000.0,
            ..PendulumCostParams::default()
        }
    }

    #[test]
    fn pendulum_derivatives_match_finite_differences() {
        let cost = PendulumCost::new(unwrapped());
        let mut r = Rng::new(3);
        for _ in 0..50 {
            let x = [r.uniform_in(-7.0, 7.0), r.uniform_in(-8.0, 8.0)];
            let u = [r.uniform_in(-3.0, 3.0)];
            for to_go in [1, 0] {
                let e = max_derivative_error(&cost, &x, &u, to_go);
                assert!(e < 1e-6, "error {e} at {x:?} {u:?}");
            }
        }
    }

    /// The over-limit penalty: its value by hand, zero within the limit, and its derivatives
    /// against finite differences on both sides (away from the kink at |u| = u_max).
    #[test]
    fn the_over_limit_penalty_matches_its_closed_form_and_finite_differences() {
        let p = PendulumCostParams {
            w_limit: 10.0,
            ..unwrapped()
        };
        let cost = PendulumCost::new(p.clone()).with_limit(2.0);
        let plain = PendulumCost::new(PendulumCostParams { w_limit: 0.0, ..p });
        let x = [0.3, -0.7];
        for (u, excess) in [(0.5, 0.0), (-1.9, 0.0), (3.5, 1.5), (-6.0, -4.0)] {
            let extra = cost.value(&x, &[u], 5) - plain.value(&x, &[u], 5);
            assert!(
                (extra - 0.5 * 10.0 * excess * excess).abs() < 1e-12,
                "{u}: {extra}"
            );
        }
        // Without a limit (`new`), the penalty never applies.
        assert_eq!(
            PendulumCost::new(PendulumCostParams {
                w_limit: 10.0,
                ..unwrapped()
            })
            .value(&x, &[50.0], 5),
            plain.value(&x, &[50.0], 5)
        );
        let mut r = Rng::new(11);
        for _ in 0..50 {
            let x = [r.uniform_in(-7.0, 7.0), r.uniform_in(-8.0, 8.0)];
            let u = [r.uniform_in(-6.0, 6.0)];
            if (u[0].abs() - 2.0).abs() < 1e-3 {
                continue;
            }
            for to_go in [1, 0] {
                let e = max_derivative_error(&cost, &x, &u, to_go);
                assert!(e < 1e-6, "error {e} at {x:?} {u:?}");
            }
        }
    }

    #[test]
    fn periodic_angle_terms_match_closed_forms_and_finite_differences() {
        let mut r = Rng::new(5);
        for angle in [AngleTerm::Wrapped, AngleTerm::Chord] {
            let p = PendulumCostParams {
                angle,
                ..PendulumCostParams::default()
            };
            let cost = PendulumCost::new(p.clone());
            let mut d = CostDerivatives::new(2, 1);
            for _ in 0..50 {
                // Away from the wrapped term's kink at the bottom (θ = ±π mod 2π).
                let th = r.uniform_in(-7.0, 7.0);
                if (wrap_angle(th).abs() - std::f64::consts::PI).abs() < 1e-3 {
                    continue;
                }
                let x = [th, r.uniform_in(-8.0, 8.0)];
                let u = [r.uniform_in(-3.0, 3.0)];
                // Periodic: a full turn costs the same.
                let shifted = [th + 2.0 * std::f64::consts::PI, x[1]];
                let v = cost.value(&x, &u, 1);
                assert!((v - cost.value(&shifted, &u, 1)).abs() < 1e-9);
                // Closed forms of the angle term: ½ wrap(θ)² and 1 − cos θ.
                let a2 = match angle {
                    AngleTerm::Wrapped => 0.5 * wrap_angle(th).powi(2),
                    _ => 1.0 - th.cos(),
                };
                let by_hand = 0.5 * p.w_u * u[0] * u[0] + p.w_x * a2 + 0.5 * p.w_v * x[1] * x[1];
                assert!((v - by_hand).abs() < 1e-12 * by_hand.max(1.0), "{angle:?}");
                match angle {
                    AngleTerm::Wrapped => {
                        let e = max_derivative_error(&cost, &x, &u, 0);
                        assert!(e < 1e-6, "error {e} at {x:?}");
                    }
                    _ => {
                        // The gradient is exact (w_x sin θ); the Hessian is Gauss-Newton.
                        cost.derivatives(&x, &u, 1, &mut d);
                        let h = 1e-6;
                        let fd = (cost.value(&[th + h, x[1]], &u, 1)
                            - cost.value(&[th - h, x[1]], &u, 1))
                            / (2.0 * h);
                        assert!((d.lx[0] - fd).abs() < 1e-6 && (d.lx[0] - th.sin()).abs() < 1e-12);
                        assert!((d.lxx[0] - (0.5 * th).cos().powi(2)).abs() < 1e-12);
                    }
                }
            }
        }
    }

    #[test]
    fn the_precision_term_matches_its_closed_form_and_finite_differences() {
        let mut r = Rng::new(11);
        for angle in [AngleTerm::Unwrapped, AngleTerm::Wrapped] {
            let p = PendulumCostParams {
                angle,
                hold_window: 3,
                hold_l1: 2.0,
                l1_alpha: 1e-2,
                ..PendulumCostParams::default()
            };
            let cost = PendulumCost::new(p.clone());
            let plain = PendulumCost::new(PendulumCostParams {
                hold_l1: 0.0,
                ..p.clone()
            });
            for _ in 0..50 {
                let x = [r.uniform_in(-3.0, 3.0), r.uniform_in(-8.0, 8.0)];
                let u = [r.uniform_in(-3.0, 3.0)];
                for to_go in [0, 2, 3] {
                    let extra = if to_go < 3 {
                        2.0 * (1e-2 + wrap_angle(x[0]).powi(2)).sqrt()
                    } else {
                        0.0
                    };
                    let v = cost.value(&x, &u, to_go) - plain.value(&x, &u, to_go);
                    assert!((v - extra).abs() < 1e-12, "{angle:?} to_go {to_go}");
                    // The unwrapped and wrapped a′ = 1, a″ = 0: exact derivatives.
                    let e = max_derivative_error(&cost, &x, &u, to_go);
                    assert!(e < 1e-5, "error {e} at {x:?} {u:?}");
                }
            }
        }
    }

    #[test]
    fn the_hold_window_multiplies_the_last_h_steps_only() {
        let p = PendulumCostParams {
            final_multiplier: 10.0,
            hold_window: 3,
            ..PendulumCostParams::default()
        };
        let cost = PendulumCost::new(p.clone());
        let plain = PendulumCost::new(PendulumCostParams {
            final_multiplier: 1.0,
            ..p
        });
        let (x, u) = ([0.3, -1.0], [0.5]);
        // ½ (0.09 + 0.1) = 0.095 of state terms; ½ 1e-3 · 0.25 of torque.
        let (state, torque) = (0.095, 0.000125);
        for to_go in 0..6 {
            let m = if to_go < 3 { 10.0 } else { 1.0 };
            let v = cost.value(&x, &u, to_go);
            assert!(
                (v - (torque + m * state)).abs() < 1e-12,
                "to_go {to_go}: {v}"
            );
            assert!((plain.value(&x, &u, to_go) - (torque + state)).abs() < 1e-12);
            assert!(max_derivative_error(&cost, &x, &u, to_go) < 1e-6);
        }
        // Over a trajectory of 5 identical steps, 3 are multiplied.
        let xs = [x; 5].concat();
        let us = [u; 5].concat();
        let total = cost.trajectory_cost(&xs, &us);
        assert!((total - (5.0 * torque + (3.0 * 10.0 + 2.0) * state)).abs() < 1e-12);
    }

    #[test]
    fn gymnasium_cost_by_hand() {
        // θ = 2π + 0.5 wraps to 0.5; u = 3 clips to 2: 0.25 + 0.1·4 + 0.001·4 = 0.654.
        let xs = [2.0 * std::f64::consts::PI + 0.5, 2.0, 0.0, 0.0];
        let us = [3.0, 0.0];
        assert!((gymnasium_cost(&xs, &us, 2.0) - 0.654).abs() < 1e-12);
    }

    #[test]
    fn peg_derivatives_match_finite_differences() {
        let env = smtgps_sim::peg::PegParams::default();
        let mut r = Rng::new(11);
        for k in 0..20 {
            let base = [r.uniform_in(-0.12, 0.12), r.uniform_in(-0.12, 0.12)];
            let cost = PegCost::new(PegCostParams::default(), env.clone(), base);
            let mut x = vec![0.0; 26];
            for (i, v) in x.iter_mut().take(14).enumerate() {
                *v = if i < 7 { env.x0_q[i] } else { 0.0 } + r.uniform_in(-0.5, 0.5);
            }
            let u: Vec<f64> = (0..7).map(|_| r.uniform_in(-5.0, 5.0)).collect();
            let e = max_derivative_error(&cost, &x, &u, k % 2);
            assert!(e < 1e-5, "error {e} at {x:?}");
        }
    }

    #[test]
    fn the_peg_hold_window_adds_the_final_term_at_the_last_h_steps_only() {
        let env = smtgps_sim::peg::PegParams::default();
        let p = PegCostParams {
            hold_window: 3,
            ..PegCostParams::default()
        };
        let windowed = PegCost::new(p.clone(), env.clone(), [0.05, -0.02]);
        let plain = PegCost::new(PegCostParams::default(), env.clone(), [0.05, -0.02]);
        let mut x = vec![0.0; 26];
        x[..7].copy_from_slice(&env.x0_q);
        let u = [1.0, -2.0, 0.5, 0.0, 3.0, -1.0, 0.2];
        let (last, every) = (plain.value(&x, &u, 0), plain.value(&x, &u, 1));
        assert!(last > every);
        for to_go in 0..6 {
            let want = if to_go < 3 { last } else { every };
            assert_eq!(windowed.value(&x, &u, to_go), want, "to_go {to_go}");
            assert!(max_derivative_error(&windowed, &x, &u, to_go) < 1e-5);
        }
    }

    #[test]
    fn peg_cost_is_minimal_at_the_target() {
        // l12 of a zero offset is l1·√α per term: with the final term, 0.1√α + 10·1·√α.
        let p = PegCostParams::default();
        let z = [0.0; 6];
        let v = l12_value_for_test(&z, &p);
        assert!((v - (p.l1 + p.final_multiplier * p.final_l1) * p.alpha.sqrt()).abs() < 1e-15);
        let z1 = [0.01, 0.0, 0.0, 0.0, 0.0, 0.0];
        assert!(l12_value_for_test(&z1, &p) > v);
    }

    fn l12_value_for_test(z: &[f64; 6], p: &PegCostParams) -> f64 {
        peg::l12_for_test(z, &p.point_weights, p.l1, p.l2, p.alpha)
            + p.final_multiplier
                * peg::l12_for_test(z, &p.point_weights, p.final_l1, p.final_l2, p.alpha)
    }

    #[test]
    fn pendulum_value_by_hand() {
        let cost = PendulumCost::new(unwrapped());
        // ½·1e-3·4 + ½(1·0.25 + 0.1·4) = 0.002 + 0.325
        assert!((cost.value(&[0.5, 2.0], &[2.0], 1) - 0.327).abs() < 1e-15);
        // final: ½·1e-3·4 + 1000·0.325
        assert!((cost.value(&[0.5, 2.0], &[2.0], 0) - 325.002).abs() < 1e-9);
        let xs = [0.5, 2.0, 0.5, 2.0];
        let us = [2.0, 2.0];
        assert!((cost.trajectory_cost(&xs, &us) - 325.329).abs() < 1e-9);
    }
}
