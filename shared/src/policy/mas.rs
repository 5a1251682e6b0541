//! Memory Aware Synapses (Aljundi et al. 2018), an importance measure Ω in place of the Fisher:
//! how much the network's output moves when a weight moves, whatever the targets.
//!
//! Ω_k = mean over the task's points o of |∂‖μθ(o)‖² / ∂θ_k|. Per point, the gradient of
//! ‖μ‖² is the backward pass of the output gradient 2μ; for a weight W_l[i][j] it is the outer
//! product δ[i] a[j] (δ the backpropagated error, a the layer's input), so its absolute value is
//! |δ[i]| |a[j]| and the sum over a batch is the matmul |δ|ᵀ |a|: one batched backward pass.
//! Unlike the Fisher it does not read the targets' precision, and it is not squared, so a
//! weight that matters to a few points is not drowned by those that matter to many.

use crate::policy::backward_sums::mean_backward_products;
use crate::policy::mlp::{MlpLayout, Workspace};

/// Ω at `theta` over the points `obs` (normalised, N × dO). Every entry is ≥ 0; same order as θ.
pub fn mas_importance(layout: &MlpLayout, theta: &[f64], obs: &[f64]) -> Vec<f64> {
    // One pass, backpropagating 2μ; every point weighs 1.
    let seed = |_: usize, _: usize, ws: &mut Workspace, weight: &mut [f64]| {
        weight.fill(1.0);
        let (out, d_out) = ws.output_and_grad_mut(weight.len());
        for (d, mu) in d_out.iter_mut().zip(out) {
            *d = 2.0 * mu;
        }
    };
    mean_backward_products(layout, theta, obs, 1, seed, f64::abs, |a, _| a.abs())
}
