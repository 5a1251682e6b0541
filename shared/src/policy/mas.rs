//! Memory Aware Synapses (Aljundi et al. 2018), an importance measure Ω in place of the Fisher:
//! how much the network's output moves when a weight moves, whatever the targets.
//!
//! Ω_k = mean over the task's points o of |∂‖μθ(o)‖² / ∂θ_k|. Per point, the gradient of
//! ‖μ‖² is the backward pass of the output gradient 2μ; for a weight W_l[i][j] it is the outer
//! product δ[i] a[j] (δ the backpropagated error, a the layer's input), so its absolute value is
//! |δ[i]| |a[j]| and the sum over a batch is the matmul |δ|ᵀ |a|: one batched backward pass.
//! Unlike the Fisher it does not read the targets' precision, and it is not squared, so a
//! weight that matters to a few points is not drowned by those that matter to many.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use crate::policy::mlp::{MlpLayout, Workspace};

/// Points per batched pass.
const CHUNK: usize = 256;

/// Ω at `theta` over the points `obs` (normalised, N × dO). Every entry is ≥ 0; same order as θ.
pub fn mas_importance(layout: &MlpLayout, theta: &[f64], obs: &[f64]) -> Vec<f64> {
    let d_in = layout.n_inputs();
    let n = obs.len() / d_in;
    let mut importance = vec![0.0; layout.n_params()];
    if n == 0 {
        return importance;
    }
    let cap = n.min(CHUNK);
    let mut ws = Workspace::new(layout, cap);
    let width = layout.max_width();
    let mut abs_delta = vec![0.0; cap * width];
    let mut abs_act = vec![0.0; cap * width];
    let mut start = 0;
    while start < n {
        let rows = (n - start).min(cap);
        ws.input_mut(rows)
            .copy_from_slice(&obs[start * d_in..(start + rows) * d_in]);
        layout.forward(theta, &mut ws, rows);
        let (out, d_out) = ws.output_and_grad_mut(rows);
        for (d, mu) in d_out.iter_mut().zip(out) {
            *d = 2.0 * mu;
        }
        for l in (0..layout.n_layers()).rev() {
            let (n_in, n_out) = (layout.sizes()[l], layout.sizes()[l + 1]);
            for (s, d) in abs_delta[..rows * n_out]
                .iter_mut()
                .zip(&ws.delta[..rows * n_out])
            {
                *s = d.abs();
            }
            for (s, a) in abs_act[..rows * n_in]
                .iter_mut()
                .zip(&ws.acts[l][..rows * n_in])
            {
                *s = a.abs();
            }
            matmul(
                MatMut::from_row_major_slice_mut(
                    &mut importance[layout.weight_range(l)],
                    n_out,
                    n_in,
                ),
                Accum::Add,
                MatRef::from_row_major_slice(&abs_delta[..rows * n_out], rows, n_out).transpose(),
                MatRef::from_row_major_slice(&abs_act[..rows * n_in], rows, n_in),
                1.0,
                Par::Seq,
            );
            let ib = &mut importance[layout.bias_range(l)];
            for row in abs_delta[..rows * n_out].chunks_exact(n_out) {
                for (i, s) in ib.iter_mut().zip(row) {
                    *i += s;
                }
            }
            if l > 0 {
                layout.backprop_layer(theta, &mut ws, rows, l);
            }
        }
        start += rows;
    }
    let inv = 1.0 / n as f64;
    importance.iter_mut().for_each(|v| *v *= inv);
    importance
}
