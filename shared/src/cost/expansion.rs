//! The per-step quadratic expansion of a cost, the form the LQR consumes.

use crate::codec::{CodecError, Reader, Writer};
use crate::cost::{Cost, CostDerivatives};
use crate::shape::Shape;

/// ℓ(x, u) ≈ ½ [x;u]ᵀ C_t [x;u] + c_tᵀ [x;u] + cc_t per step (the reference code's `Cm`, `cv`,
/// `cc`), averaged over samples.
///
/// Layout (row-major): `cm` (T, n, n), `cv` (T, n), `cc` (T), n = dX + dU.
#[derive(Debug, Clone, PartialEq)]
pub struct CostExpansion {
    /// T, dX, dU.
    pub shape: Shape,
    /// C_t, (T, n, n).
    pub cm: Vec<f64>,
    /// c_t, (T, n).
    pub cv: Vec<f64>,
    /// Constant term, (T).
    pub cc: Vec<f64>,
}

impl CostExpansion {
    /// All-zero expansion.
    pub fn zeros(shape: Shape) -> Self {
        let (t, n) = (shape.t, shape.n());
        Self {
            shape,
            cm: vec![0.0; t * n * n],
            cv: vec![0.0; t * n],
            cc: vec![0.0; t],
        }
    }

    /// Its arrays into a state file ([`crate::codec`]), in field order.
    pub fn encode(&self, w: &mut Writer) {
        for v in [&self.cm, &self.cv, &self.cc] {
            w.vec(v);
        }
    }

    /// An expansion of `shape` from [`Self::encode`]'s bytes: every length is `shape`'s, every
    /// value finite.
    pub fn decode(r: &mut Reader<'_>, shape: Shape) -> Result<Self, CodecError> {
        let (t, n) = (shape.t, shape.n());
        Ok(Self {
            shape,
            cm: r.finite_vec("cost expansion C", t * n * n)?,
            cv: r.finite_vec("cost expansion c", t * n)?,
            cc: r.finite_vec("cost expansion constant", t)?,
        })
    }
}

impl CostExpansion {
    /// The expansion of `cost` around each sample, in absolute coordinates y = [x; u], averaged
    /// over the samples (the reference code's `_eval_cost`):
    /// C = ∇²ℓ(ŷ), c = ∇ℓ(ŷ) − C ŷ, cc = ℓ(ŷ) − ∇ℓ(ŷ)ᵀ ŷ + ½ ŷᵀ C ŷ.
    ///
    /// `samples` yields (xs (T × dX), us (T × dU)) row-major per sample; `shape` gives T, dX, dU.
    pub fn around_samples<'a>(
        cost: &dyn Cost,
        shape: Shape,
        samples: impl IntoIterator<Item = (&'a [f64], &'a [f64])>,
    ) -> Self {
        let (t_len, dx, du, n) = (shape.t, shape.dx, shape.du, shape.n());
        let mut out = Self::zeros(shape);
        let mut d = CostDerivatives::new(dx, du);
        let mut y = vec![0.0; n];
        let mut hm = vec![0.0; n * n];
        let mut count = 0usize;
        for (xs, us) in samples {
            count += 1;
            for t in 0..t_len {
                let (x, u) = (&xs[t * dx..(t + 1) * dx], &us[t * du..(t + 1) * du]);
                cost.derivatives(x, u, t_len - 1 - t, &mut d);
                y[..dx].copy_from_slice(x);
                y[dx..].copy_from_slice(u);
                // The Hessian over y = [x; u]: [[ℓxx, ℓuxᵀ], [ℓux, ℓuu]].
                for i in 0..n {
                    for j in 0..n {
                        hm[i * n + j] = match (i < dx, j < dx) {
                            (true, true) => d.lxx[i * dx + j],
                            (false, false) => d.luu[(i - dx) * du + (j - dx)],
                            (false, true) => d.lux[(i - dx) * dx + j],
                            (true, false) => d.lux[(j - dx) * dx + i],
                        };
                    }
                }
                let cm = &mut out.cm[t * n * n..(t + 1) * n * n];
                for (c, h) in cm.iter_mut().zip(&hm) {
                    *c += h;
                }
                let mut gy = 0.0;
                let mut yhy = 0.0;
                for i in 0..n {
                    let hy: f64 = (0..n).map(|j| hm[i * n + j] * y[j]).sum();
                    let g = if i < dx { d.lx[i] } else { d.lu[i - dx] };
                    gy += g * y[i];
                    yhy += y[i] * hy;
                    out.cv[t * n + i] += g - hy;
                }
                out.cc[t] += d.l - gy + 0.5 * yhy;
            }
        }
        if count > 0 {
            let inv = 1.0 / count as f64;
            for v in out.cm.iter_mut().chain(&mut out.cv).chain(&mut out.cc) {
                *v *= inv;
            }
        }
        out
    }

    /// The expansion's value ½ yᵀ C_t y + c_tᵀ y + cc_t at step t.
    pub fn value(&self, t: usize, y: &[f64]) -> f64 {
        let n = self.shape.n();
        let cm = &self.cm[t * n * n..(t + 1) * n * n];
        let cv = &self.cv[t * n..(t + 1) * n];
        let mut v = self.cc[t];
        for i in 0..n {
            v += cv[i] * y[i];
            v += 0.5 * y[i] * (0..n).map(|j| cm[i * n + j] * y[j]).sum::<f64>();
        }
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cost::{AngleTerm, PendulumCost, PendulumCostParams};

    #[test]
    fn quadratic_cost_is_reproduced_exactly() {
        // Eq. 18 on the unwrapped angle is quadratic, so the expansion around any sample is the
        // cost itself.
        let cost = PendulumCost::new(PendulumCostParams {
            angle: AngleTerm::Unwrapped,
            final_multiplier: 1000.0,
            ..PendulumCostParams::default()
        });
        let shape = Shape::new(3, 2, 1);
        let xs = [0.5, 1.0, -0.2, 0.3, 2.0, -1.0];
        let us = [1.5, -0.5, 0.25];
        let e = CostExpansion::around_samples(&cost, shape, [(&xs[..], &us[..])]);
        for (t, y) in [[0.1, -0.4, 0.7], [3.0, 1.0, -2.0], [0.0, 0.0, 0.0]]
            .iter()
            .enumerate()
        {
            let direct = cost.value(&y[..2], &y[2..], 2 - t);
            assert!((e.value(t, y) - direct).abs() < 1e-12, "t {t}");
        }
    }

    #[test]
    fn peg_expansion_matches_second_order_taylor_at_the_sample() {
        let env = smtgps_sim::peg::PegParams::default();
        let cost = crate::cost::PegCost::new(Default::default(), env.clone(), [0.05, -0.02]);
        let shape = Shape::new(2, 26, 7);
        let mut xs = vec![0.0; 2 * 26];
        xs[..7].copy_from_slice(&env.x0_q);
        xs[26..33].copy_from_slice(&env.x0_q);
        xs[26] += 0.3;
        let us = [0.7; 14];
        let e = CostExpansion::around_samples(&cost, shape, [(&xs[..], &us[..])]);
        for t in 0..2 {
            let y: Vec<f64> = xs[t * 26..(t + 1) * 26]
                .iter()
                .chain(&us[t * 7..(t + 1) * 7])
                .copied()
                .collect();
            let direct = cost.value(&y[..26], &y[26..], 1 - t);
            assert!((e.value(t, &y) - direct).abs() < 1e-9 * direct.abs().max(1.0));
            // A small step: the expansion agrees to second order.
            let mut y2 = y.clone();
            y2[1] += 1e-3;
            y2[30] -= 1e-3;
            let d2 = cost.value(&y2[..26], &y2[26..], 1 - t);
            assert!((e.value(t, &y2) - d2).abs() < 1e-6 * d2.abs().max(1.0));
        }
    }
}
