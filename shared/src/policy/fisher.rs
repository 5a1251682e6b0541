//! The diagonal Fisher information F_i of a task at its trained θ_i.
//!
//! For the Gaussian policy N(μθ(o), Σ) with Σ fixed, the Fisher is E[Jᵀ Σ⁻¹ J] with
//! J = ∂μθ/∂θ; with the target precision P in place of Σ⁻¹ and its diagonal only,
//! diag F = mean over the task's points of Σ_k (∂μ_k/∂θ)² P_kk (docs/design.md §6).
//!
//! Per point and output k, `∂μ_k/∂W_l[i][j] = δ_k[i] a[j]` (δ_k the backpropagated unit vector of
//! output k, a the layer's input), so `Σ_points P_kk (δ_k[i] a[j])²` is the matmul
//! (δ_k ⊙ δ_k)ᵀ (P_kk · a ⊙ a) over a batch: one batched backward pass per output.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use crate::policy::mlp::{MlpLayout, Workspace};

/// Points per batched pass.
const CHUNK: usize = 256;

/// diag F at `theta` over the points `obs` (normalised, N × dO) with precisions `precision`
/// (N × dU × dU; only the diagonal is read). Every entry is ≥ 0; same order as θ.
pub fn fisher_diagonal(
    layout: &MlpLayout,
    theta: &[f64],
    obs: &[f64],
    precision: &[f64],
) -> Vec<f64> {
    let (d_in, du) = (layout.n_inputs(), layout.n_outputs());
    let n = obs.len() / d_in;
    let mut fisher = vec![0.0; layout.n_params()];
    if n == 0 {
        return fisher;
    }
    let cap = n.min(CHUNK);
    let mut ws = Workspace::new(layout, cap);
    let width = layout.max_width();
    let mut sq_delta = vec![0.0; cap * width];
    let mut sq_act = vec![0.0; cap * width];
    let mut weight = vec![0.0; cap];
    let mut start = 0;
    while start < n {
        let rows = (n - start).min(cap);
        ws.input_mut(rows)
            .copy_from_slice(&obs[start * d_in..(start + rows) * d_in]);
        layout.forward(theta, &mut ws, rows);
        for k in 0..du {
            for (r, w) in weight[..rows].iter_mut().enumerate() {
                *w = precision[(start + r) * du * du + k * du + k];
            }
            let d_out = ws.output_grad_mut(rows);
            d_out.fill(0.0);
            for r in 0..rows {
                d_out[r * du + k] = 1.0;
            }
            for l in (0..layout.n_layers()).rev() {
                let (n_in, n_out) = (layout.sizes()[l], layout.sizes()[l + 1]);
                for (s, d) in sq_delta[..rows * n_out]
                    .iter_mut()
                    .zip(&ws.delta[..rows * n_out])
                {
                    *s = d * d;
                }
                for r in 0..rows {
                    let w = weight[r];
                    for (s, a) in sq_act[r * n_in..(r + 1) * n_in]
                        .iter_mut()
                        .zip(&ws.acts[l][r * n_in..(r + 1) * n_in])
                    {
                        *s = w * a * a;
                    }
                }
                matmul(
                    MatMut::from_row_major_slice_mut(
                        &mut fisher[layout.weight_range(l)],
                        n_out,
                        n_in,
                    ),
                    Accum::Add,
                    MatRef::from_row_major_slice(&sq_delta[..rows * n_out], rows, n_out)
                        .transpose(),
                    MatRef::from_row_major_slice(&sq_act[..rows * n_in], rows, n_in),
                    1.0,
                    Par::Seq,
                );
                let fb = &mut fisher[layout.bias_range(l)];
                for r in 0..rows {
                    let w = weight[r];
                    for (f, s) in fb.iter_mut().zip(&sq_delta[r * n_out..(r + 1) * n_out]) {
                        *f += w * s;
                    }
                }
                if l > 0 {
                    layout.backprop_layer(theta, &mut ws, rows, l);
                }
            }
        }
        start += rows;
    }
    let inv = 1.0 / n as f64;
    fisher.iter_mut().for_each(|f| *f *= inv);
    fisher
}
