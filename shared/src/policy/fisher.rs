//! The diagonal Fisher information F_i of a task at its trained θ_i.
//!
//! For the Gaussian policy N(μθ(o), Σ) with Σ fixed, the Fisher is E[Jᵀ Σ⁻¹ J] with
//! J = ∂μθ/∂θ; with the target precision P in place of Σ⁻¹ and its diagonal only,
//! diag F = mean over the task's points of Σ_k (∂μ_k/∂θ)² P_kk (docs/design.md §6).
//!
//! Per point and output k, `∂μ_k/∂W_l[i][j] = δ_k[i] a[j]` (δ_k the backpropagated unit vector of
//! output k, a the layer's input), so `Σ_points P_kk (δ_k[i] a[j])²` is the matmul
//! (δ_k ⊙ δ_k)ᵀ (P_kk · a ⊙ a) over a batch: one batched backward pass per output.

use crate::policy::backward_sums::mean_backward_products;
use crate::policy::mlp::{MlpLayout, Workspace};

/// diag F at `theta` over the points `obs` (normalised, N × dO) with precisions `precision`
/// (N × dU × dU; only the diagonal is read). Every entry is ≥ 0; same order as θ.
pub fn fisher_diagonal(
    layout: &MlpLayout,
    theta: &[f64],
    obs: &[f64],
    precision: &[f64],
) -> Vec<f64> {
    let du = layout.n_outputs();
    // Pass k backpropagates the unit vector of output k, each point weighted by its P_kk.
    let seed = |k: usize, start: usize, ws: &mut Workspace, weight: &mut [f64]| {
        let rows = weight.len();
        for (r, w) in weight.iter_mut().enumerate() {
            *w = precision[(start + r) * du * du + k * du + k];
        }
        let d_out = ws.output_grad_mut(rows);
        d_out.fill(0.0);
        for r in 0..rows {
            d_out[r * du + k] = 1.0;
        }
    };
    mean_backward_products(layout, theta, obs, du, seed, |d| d * d, |a, w| w * a * a)
}
