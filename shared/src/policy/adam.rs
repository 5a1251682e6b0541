//! Adam (Kingma & Ba) with bias correction, over the flat θ.

use crate::multiversion::multiversion;

/// Adam's hyperparameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamParams {
    /// Learning rate (1e-3).
    pub lr: f64,
    /// First-moment decay β1 (0.9).
    pub beta1: f64,
    /// Second-moment decay β2 (0.999).
    pub beta2: f64,
    /// ε added to √v̂ (1e-8).
    pub eps: f64,
}

impl Default for AdamParams {
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Adam's state: the moments m, v (same order as θ) and the step count.
#[derive(Debug, Clone, PartialEq)]
pub struct Adam {
    /// Hyperparameters.
    pub params: AdamParams,
    /// First moment m.
    pub m: Vec<f64>,
    /// Second moment v.
    pub v: Vec<f64>,
    /// Steps taken so far.
    pub step: u64,
}

impl Adam {
    /// Zero moments for `n` parameters.
    pub fn new(params: AdamParams, n: usize) -> Self {
        Self {
            params,
            m: vec![0.0; n],
            v: vec![0.0; n],
            step: 0,
        }
    }

    /// One step: m ← β1 m + (1−β1) g, v ← β2 v + (1−β2) g², θ ← θ − lr m̂ / (√v̂ + ε) with
    /// m̂ = m / (1 − β1^t), v̂ = v / (1 − β2^t).
    ///
    /// On x86-64 CPUs with AVX-512 or AVX2 the same per-element arithmetic runs in wider
    /// registers. Each element's operations and their order are the same (IEEE-exact: no
    /// contraction into fused multiply-adds), so θ is bit-identical on every path.
    pub fn update(&mut self, theta: &mut [f64], grad: &[f64]) {
        self.step += 1;
        let t = self.step.min(i32::MAX as u64) as i32;
        let p = self.params;
        let c = Corrections {
            c1: 1.0 / (1.0 - p.beta1.powi(t)),
            c2: 1.0 / (1.0 - p.beta2.powi(t)),
        };
        update_all(p, c, theta, grad, &mut self.m, &mut self.v);
    }
}

/// The bias corrections 1 / (1 − β1^t) and 1 / (1 − β2^t) of one step.
#[derive(Debug, Clone, Copy)]
struct Corrections {
    c1: f64,
    c2: f64,
}

multiversion!(
    /// One step over every element, in the widest registers the CPU has.
    fn update_all(
        p: AdamParams,
        c: Corrections,
        theta: &mut [f64],
        grad: &[f64],
        m: &mut [f64],
        v: &mut [f64],
    ) => update_elements, ["avx512f" => update_avx512, "avx2" => update_avx2]
);

/// The per-element update, inlined into each instruction-set variant of [`update_all`].
#[inline(always)]
fn update_elements(
    p: AdamParams,
    c: Corrections,
    theta: &mut [f64],
    grad: &[f64],
    m: &mut [f64],
    v: &mut [f64],
) {
    let AdamParams {
        lr,
        beta1,
        beta2,
        eps,
    } = p;
    for (((th, g), m), v) in theta.iter_mut().zip(grad).zip(m).zip(v) {
        *m = beta1 * *m + (1.0 - beta1) * g;
        *v = beta2 * *v + (1.0 - beta2) * g * g;
        *th -= lr * (*m * c.c1) / ((*v * c.c2).sqrt() + eps);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_step_moves_each_parameter_by_lr_against_the_gradient_sign() {
        let mut a = Adam::new(AdamParams::default(), 2);
        let mut theta = [1.0, 1.0];
        a.update(&mut theta, &[3.0, -0.5]);
        assert!((theta[0] - (1.0 - 1e-3)).abs() < 1e-9);
        assert!((theta[1] - (1.0 + 1e-3)).abs() < 1e-9);
    }

    #[test]
    fn every_instruction_set_path_gives_the_generic_bits() {
        let n = 1037;
        let grad: Vec<f64> = (0..n)
            .map(|i| ((i * 7919) % 1000) as f64 / 97.0 - 5.0)
            .collect();
        let mut a = Adam::new(AdamParams::default(), n);
        let mut theta: Vec<f64> = (0..n).map(|i| (i as f64).sin()).collect();
        let (mut m, mut v, mut generic) = (vec![0.0; n], vec![0.0; n], theta.clone());
        for step in 1..=5 {
            a.update(&mut theta, &grad);
            let p = AdamParams::default();
            let c = Corrections {
                c1: 1.0 / (1.0 - p.beta1.powi(step)),
                c2: 1.0 / (1.0 - p.beta2.powi(step)),
            };
            update_elements(p, c, &mut generic, &grad, &mut m, &mut v);
        }
        let bits = |x: &[f64]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&theta), bits(&generic));
        assert_eq!((bits(&a.m), bits(&a.v)), (bits(&m), bits(&v)));
    }

    #[test]
    fn minimises_a_quadratic() {
        let mut a = Adam::new(
            AdamParams {
                lr: 0.05,
                ..Default::default()
            },
            1,
        );
        let mut theta = [3.0];
        for _ in 0..2000 {
            let g = [2.0 * (theta[0] - 1.0)];
            a.update(&mut theta, &g);
        }
        assert!((theta[0] - 1.0).abs() < 1e-3, "{theta:?}");
    }
}
