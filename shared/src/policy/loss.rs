//! The training loss of eq. 6 and its analytic gradient.
//!
//! ℓ(θ) = (1/B) Σ_j ½ (u*_j − μθ(o_j))ᵀ P_j (u*_j − μθ(o_j))      (the KL term, policy covariance
//!        + wd · ½ ‖θ‖²                                              fixed; biases included)
//!        + Σ_i (λ_i/2) (θ − θ_i)ᵀ diag(F_i) (θ − θ_i)              (EWC, [`ewc_penalty`])
//!
//! The weight decay covers every entry of θ, biases included, as the GPS reference code's
//! solver does (it decays all fully-connected variables).

use crate::policy::ewc::{EwcAnchor, ewc_penalty};
use crate::policy::mlp::{MlpLayout, Workspace};

/// The three parts of the loss.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LossTerms {
    /// Mean over the points of ½ eᵀ P e.
    pub data: f64,
    /// wd · ½ ‖θ‖².
    pub weight_decay: f64,
    /// The EWC penalty.
    pub ewc: f64,
}

impl LossTerms {
    /// data + weight decay + EWC.
    pub fn total(&self) -> f64 {
        self.data + self.weight_decay + self.ewc
    }
}

/// After a forward pass over `rows` points: returns the mean of ½ eᵀ P e with e = u* − μθ(o),
/// and writes ∂/∂μ = −P e / rows into the workspace's output gradient. `targets` (rows × dU),
/// `precision` (rows × dU × dU, symmetric).
pub(crate) fn data_term(
    ws: &mut Workspace,
    rows: usize,
    du: usize,
    targets: &[f64],
    precision: &[f64],
) -> f64 {
    let last = ws.acts.len() - 1;
    let out = &ws.acts[last];
    let grad = &mut ws.delta;
    let e = &mut ws.err[..du];
    let inv = 1.0 / rows as f64;
    let mut value = 0.0;
    for r in 0..rows {
        for k in 0..du {
            e[k] = targets[r * du + k] - out[r * du + k];
        }
        let p = &precision[r * du * du..(r + 1) * du * du];
        for k in 0..du {
            let pe: f64 = p[k * du..(k + 1) * du]
                .iter()
                .zip(&*e)
                .map(|(a, b)| a * b)
                .sum();
            value += 0.5 * e[k] * pe;
            grad[r * du + k] = -pe * inv;
        }
    }
    value * inv
}

/// Partial sums of ‖θ‖² in [`weight_decay_term`].
const LANES: usize = 8;

/// wd · ½ ‖θ‖²; adds wd · θ to `grad` if given, in the same pass.
///
/// ‖θ‖² is summed in eight interleaved partial sums, then those in order, so that the pass
/// vectorises (one running sum waits on each addition; it took a third of the peg learner's
/// own time). The gradient's arithmetic is one product and one sum per entry either way.
pub fn weight_decay_term(theta: &[f64], weight_decay: f64, grad: Option<&mut [f64]>) -> f64 {
    if weight_decay == 0.0 {
        return 0.0;
    }
    let mut lanes = [0.0_f64; LANES];
    let whole = theta.len() - theta.len() % LANES;
    let (body, tail) = theta.split_at(whole);
    match grad {
        Some(g) => {
            let (g_body, g_tail) = g.split_at_mut(whole.min(g.len()));
            for (t, g) in body.chunks_exact(LANES).zip(g_body.chunks_exact_mut(LANES)) {
                for ((lane, t), g) in lanes.iter_mut().zip(t).zip(g) {
                    *g += weight_decay * t;
                    *lane += t * t;
                }
            }
            for (g, t) in g_tail.iter_mut().zip(tail) {
                *g += weight_decay * t;
            }
        }
        None => {
            for t in body.chunks_exact(LANES) {
                for (lane, t) in lanes.iter_mut().zip(t) {
                    *lane += t * t;
                }
            }
        }
    }
    let squares = lanes.iter().sum::<f64>() + tail.iter().map(|t| t * t).sum::<f64>();
    0.5 * weight_decay * squares
}

/// The loss of eq. 6 over a set of points, as a reusable function of θ.
#[derive(Debug, Clone, Copy)]
pub struct Objective<'a> {
    /// The network.
    pub layout: &'a MlpLayout,
    /// The weight decay coefficient wd.
    pub weight_decay: f64,
    /// The anchors of earlier tasks.
    pub anchors: &'a [EwcAnchor],
}

impl Objective<'_> {
    /// The loss over all points (`obs` already normalised, N × dO; `targets` N × dU; `precision`
    /// N × dU × dU symmetric) at `theta`; writes the gradient into `grad` if given. Allocates
    /// its buffers (the training loop does not use this; it is for evaluation and tests).
    pub fn evaluate(
        &self,
        theta: &[f64],
        obs: &[f64],
        targets: &[f64],
        precision: &[f64],
        grad: Option<&mut [f64]>,
    ) -> LossTerms {
        let n = obs.len() / self.layout.n_inputs();
        let du = self.layout.n_outputs();
        let mut ws = Workspace::new(self.layout, n);
        ws.input_mut(n).copy_from_slice(obs);
        self.layout.forward(theta, &mut ws, n);
        let data = data_term(&mut ws, n, du, targets, precision);
        match grad {
            Some(g) => {
                self.layout.backward(theta, &mut ws, n, g);
                LossTerms {
                    data,
                    weight_decay: weight_decay_term(theta, self.weight_decay, Some(g)),
                    ewc: ewc_penalty(theta, self.anchors, Some(g)),
                }
            }
            None => LossTerms {
                data,
                weight_decay: weight_decay_term(theta, self.weight_decay, None),
                ewc: ewc_penalty(theta, self.anchors, None),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weight_decay_matches_its_definition_and_adds_the_same_gradient_bits() {
        let mut rng = crate::rng::Rng::new(5);
        for n in [0, 1, 7, 8, 9, 1003] {
            let mut theta = vec![0.0; n];
            rng.fill_normal(&mut theta);
            let mut grad = vec![0.0; n];
            rng.fill_normal(&mut grad);
            let want_grad: Vec<u64> = grad
                .iter()
                .zip(&theta)
                .map(|(g, t)| (g + 0.3 * t).to_bits())
                .collect();
            let plain = 0.5 * 0.3 * theta.iter().map(|t| t * t).sum::<f64>();
            let value = weight_decay_term(&theta, 0.3, Some(&mut grad));
            assert!(
                (value - plain).abs() <= 1e-13 * plain.max(1.0),
                "{n}: {value} vs {plain}"
            );
            assert_eq!(
                grad.iter().map(|g| g.to_bits()).collect::<Vec<_>>(),
                want_grad
            );
            assert_eq!(
                weight_decay_term(&theta, 0.3, None).to_bits(),
                value.to_bits()
            );
        }
    }
}
