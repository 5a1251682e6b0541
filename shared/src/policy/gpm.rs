//! Gradient Projection Memory (Saha, Garg & Roy 2021): each layer keeps an orthonormal basis M_l
//! of the inputs it saw on the earlier tasks, and every later update of its weights is
//! projected off that span, so the layer's pre-activations on those inputs stay as they were.
//!
//! Layer l computes z = W_l a + b_l = [W_l | b_l] ã with ã = [a; 1]. An update Δ = [ΔW | Δb]
//! changes z on an earlier input by Δ ã; after Δ ← Δ (I − M_l M_lᵀ) that change is zero for
//! every ã in span(M_l). Where the span holds all but a share 1 − threshold of the earlier
//! inputs' energy, the change is bounded by that residual.
//!
//! This is what a diagonal Fisher cannot see: a ReLU unit dead on every point of task i has
//! zero gradient there, so F_i is zero on its weights and EWC lets a later task move them
//! freely, until the unit switches on at task i's states and changes its actions (docs/design.md
//! §6). Under the projection the unit's pre-activation on task i's inputs does not move, so it
//! stays off there. The summary is fixed in size: per layer at most (n_in + 1)² numbers, the
//! top eigenvectors of the earlier inputs' uncentred second moment Σ ã ãᵀ (the A factor of a
//! Kronecker-factored Fisher); no state, sample or condition of an earlier task is kept.
//!
//! The basis grows after each task ([`ProjectionMemory::extend`]): the new task's second moment
//! C, with the part already spanned removed, C_r = (I − MMᵀ) C (I − MMᵀ); its eigenvectors are
//! added, largest first, until the spanned energy tr(MᵀCM) reaches `threshold` · tr(C) (GPM's
//! criterion).

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatMut, MatRef, Par, Side};

use crate::policy::error::PolicyError;
use crate::policy::mlp::{MlpLayout, Workspace};

/// One layer's basis: `cols` orthonormal columns of dimension `dim` = n_in + 1 (the inputs,
/// then the constant 1 of the bias), stored column after column.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerBasis {
    /// n_in + 1.
    pub dim: usize,
    /// The columns, each `dim` long, one after another (`cols()` of them).
    pub columns: Vec<f64>,
}

impl LayerBasis {
    /// The number of basis vectors k.
    pub fn cols(&self) -> usize {
        self.columns.len().checked_div(self.dim).unwrap_or(0)
    }

    fn mat(&self) -> MatRef<'_, f64> {
        MatRef::from_column_major_slice(&self.columns, self.dim, self.cols())
    }
}

/// Every layer's basis (empty before the first task).
#[derive(Debug, Clone, PartialEq)]
pub struct ProjectionMemory {
    /// Per layer l = 0 … L−1.
    pub layers: Vec<LayerBasis>,
}

/// Points per forward pass when the memory reads a task's inputs.
const CHUNK: usize = 256;

impl ProjectionMemory {
    /// No basis in any layer.
    pub fn empty(layout: &MlpLayout) -> Self {
        let layers = (0..layout.n_layers())
            .map(|l| LayerBasis {
                dim: layout.sizes()[l] + 1,
                columns: Vec::new(),
            })
            .collect();
        Self { layers }
    }

    /// A memory read back from a state file: checks each layer's dimension and that its
    /// length is whole columns.
    pub fn from_layers(layout: &MlpLayout, layers: Vec<LayerBasis>) -> Result<Self, PolicyError> {
        if layers.len() != layout.n_layers() {
            return Err(PolicyError::Dimension {
                what: "projection memory layers",
                expected: layout.n_layers(),
                got: layers.len(),
            });
        }
        for (l, b) in layers.iter().enumerate() {
            let dim = layout.sizes()[l] + 1;
            if b.dim != dim || b.columns.len() % dim != 0 || b.cols() > dim {
                return Err(PolicyError::Dimension {
                    what: "projection memory basis (whole columns of n_in + 1, at most n_in + 1)",
                    expected: dim,
                    got: b.columns.len(),
                });
            }
        }
        Ok(Self { layers })
    }

    /// The basis sizes k_l.
    pub fn ranks(&self) -> Vec<usize> {
        self.layers.iter().map(LayerBasis::cols).collect()
    }

    /// Adds the directions of one task's layer inputs at `theta` on `inputs` (normalised,
    /// N × n_0) to the layers `from_layer` … L−1 until each leaves at most 1 − `threshold` of
    /// their spread off its span (see the module documentation); the layers below keep no
    /// basis, so their updates are not projected. Returns how many directions each layer
    /// gained.
    pub fn extend(
        &mut self,
        layout: &MlpLayout,
        theta: &[f64],
        inputs: &[f64],
        threshold: f64,
        from_layer: usize,
    ) -> Result<Vec<usize>, PolicyError> {
        let grams = input_moments(layout, theta, inputs);
        let mut added = Vec::with_capacity(grams.len());
        for (l, (basis, gram)) in self.layers.iter_mut().zip(&grams).enumerate() {
            added.push(if l < from_layer {
                0
            } else {
                grow(basis, gram.as_ref(), threshold)?
            });
        }
        Ok(added)
    }

    /// Projects a change of θ off every layer's basis: each layer's rows [ΔW_l | Δb_l] ←
    /// [ΔW_l | Δb_l] (I − M_l M_lᵀ). `scratch` is resized as needed.
    pub fn project(&self, layout: &MlpLayout, delta: &mut [f64], scratch: &mut Scratch) {
        for (l, basis) in self.layers.iter().enumerate() {
            let k = basis.cols();
            if k == 0 {
                continue;
            }
            let (n_in, n_out) = (layout.sizes()[l], layout.sizes()[l + 1]);
            let dim = n_in + 1;
            scratch.rows.resize(n_out * dim, 0.0);
            scratch.coef.resize(n_out * k, 0.0);
            let w = layout.weight_range(l);
            let b = layout.bias_range(l);
            for r in 0..n_out {
                let row = &mut scratch.rows[r * dim..(r + 1) * dim];
                row[..n_in].copy_from_slice(&delta[w.start + r * n_in..w.start + (r + 1) * n_in]);
                row[n_in] = delta[b.start + r];
            }
            let m = basis.mat();
            // coef = D M (n_out × k), then D ← D − coef Mᵀ.
            matmul(
                MatMut::from_row_major_slice_mut(&mut scratch.coef, n_out, k),
                Accum::Replace,
                MatRef::from_row_major_slice(&scratch.rows, n_out, dim),
                m,
                1.0,
                Par::Seq,
            );
            matmul(
                MatMut::from_row_major_slice_mut(&mut scratch.rows, n_out, dim),
                Accum::Add,
                MatRef::from_row_major_slice(&scratch.coef, n_out, k),
                m.transpose(),
                -1.0,
                Par::Seq,
            );
            for r in 0..n_out {
                let row = &scratch.rows[r * dim..(r + 1) * dim];
                delta[w.start + r * n_in..w.start + (r + 1) * n_in].copy_from_slice(&row[..n_in]);
                delta[b.start + r] = row[n_in];
            }
        }
    }
}

/// Buffers of [`ProjectionMemory::project`].
#[derive(Debug, Clone, Default)]
pub struct Scratch {
    rows: Vec<f64>,
    coef: Vec<f64>,
}

/// Per layer, Σ over the points of ã ãᵀ ((n_in + 1) square) at `theta`.
fn input_moments(layout: &MlpLayout, theta: &[f64], inputs: &[f64]) -> Vec<Mat<f64>> {
    let n0 = layout.n_inputs();
    let n = inputs.len() / n0;
    let mut grams: Vec<Mat<f64>> = (0..layout.n_layers())
        .map(|l| Mat::zeros(layout.sizes()[l] + 1, layout.sizes()[l] + 1))
        .collect();
    let chunk = n.clamp(1, CHUNK);
    let mut ws = Workspace::new(layout, chunk);
    let mut tilde = Vec::new();
    for start in (0..n).step_by(chunk) {
        let rows = chunk.min(n - start);
        ws.input_mut(rows)
            .copy_from_slice(&inputs[start * n0..(start + rows) * n0]);
        layout.forward(theta, &mut ws, rows);
        for (l, gram) in grams.iter_mut().enumerate() {
            let n_in = layout.sizes()[l];
            let dim = n_in + 1;
            tilde.clear();
            for a in ws.acts[l][..rows * n_in].chunks_exact(n_in) {
                tilde.extend_from_slice(a);
                tilde.push(1.0);
            }
            let a = MatRef::from_row_major_slice(&tilde, rows, dim);
            matmul(gram.as_mut(), Accum::Add, a.transpose(), a, 1.0, Par::Seq);
        }
    }
    grams
}

/// Adds eigenvectors of the residual moment to `basis` until it spans `threshold` of `gram`'s
/// trace; returns how many.
fn grow(
    basis: &mut LayerBasis,
    gram: MatRef<'_, f64>,
    threshold: f64,
) -> Result<usize, PolicyError> {
    let dim = basis.dim;
    let total: f64 = (0..dim).map(|i| gram[(i, i)]).sum();
    // The inputs' spread about their mean, Σ ‖a − ā‖²: the last row of Σ ããᵀ is Σ ã, its last
    // entry the count N.
    let last = dim - 1;
    let n = gram[(last, last)];
    let spread: f64 = (0..last)
        .map(|i| gram[(i, i)] - gram[(last, i)] * gram[(last, i)] / n)
        .sum::<f64>()
        .max(0.0);
    // What may stay off the span: a share 1 − threshold of the spread (of the energy itself,
    // the mean's included, it would leave the small variations that decide a task unprotected).
    let allowed = (1.0 - threshold) * spread;
    if total.is_nan() || total <= 0.0 || basis.cols() >= dim {
        return Ok(0);
    }
    // The projector off the basis, Q = I − MMᵀ, and the spanned energy tr(MᵀCM).
    let mut q = Mat::<f64>::identity(dim, dim);
    let m = basis.mat();
    if basis.cols() > 0 {
        matmul(q.as_mut(), Accum::Add, m, m.transpose(), -1.0, Par::Seq);
    }
    let mut cq = Mat::<f64>::zeros(dim, dim);
    matmul(cq.as_mut(), Accum::Replace, gram, q.as_ref(), 1.0, Par::Seq);
    let mut residual = Mat::<f64>::zeros(dim, dim);
    matmul(
        residual.as_mut(),
        Accum::Replace,
        q.as_ref(),
        cq.as_ref(),
        1.0,
        Par::Seq,
    );
    let mut residual_energy: f64 = (0..dim).map(|i| residual[(i, i)]).sum();
    if residual_energy <= allowed {
        return Ok(0);
    }
    // Symmetrise against rounding before the decomposition.
    for i in 0..dim {
        for j in 0..i {
            let s = 0.5 * (residual[(i, j)] + residual[(j, i)]);
            residual[(i, j)] = s;
            residual[(j, i)] = s;
        }
    }
    let eigen = residual
        .as_ref()
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| PolicyError::Config {
            field: "gpm_threshold",
            reason: format!("the layer inputs' second moment has no eigendecomposition: {e:?}"),
        })?;
    let (values, vectors) = (eigen.S(), eigen.U());
    let mut added = 0;
    // Eigenvalues ascend: take them from the top.
    for j in (0..dim).rev() {
        if residual_energy <= allowed || basis.cols() >= dim {
            break;
        }
        let value = values[j];
        if value.is_nan() || value <= 1e-12 * total {
            break;
        }
        // Gram–Schmidt against the basis (the eigenvector is orthogonal to it up to rounding).
        let mut v: Vec<f64> = (0..dim).map(|i| vectors[(i, j)]).collect();
        for _ in 0..2 {
            for c in basis.columns.chunks_exact(dim) {
                let dot: f64 = c.iter().zip(&v).map(|(a, b)| a * b).sum();
                for (x, a) in v.iter_mut().zip(c) {
                    *x -= dot * a;
                }
            }
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm.is_nan() || norm <= 0.5 {
            continue;
        }
        basis.columns.extend(v.iter().map(|x| x / norm));
        residual_energy -= value;
        added += 1;
    }
    Ok(added)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn the_basis_spans_the_threshold_of_the_energy_and_is_orthonormal() {
        // Inputs in a 2-dimensional subspace of R³ (plus the bias's 1): a one-layer net [3 → 2]
        // whose only layer reads them, so its moment is of the inputs themselves.
        let layout = MlpLayout::new(&[3, 2]).unwrap();
        let theta = vec![0.0; layout.n_params()];
        let mut rng = Rng::new(3);
        let n = 200;
        let mut inputs = Vec::with_capacity(3 * n);
        for _ in 0..n {
            let (a, b) = (rng.normal(), 0.1 * rng.normal());
            inputs.extend_from_slice(&[a + b, a - b, 2.0 * b]);
        }
        let mut memory = ProjectionMemory::empty(&layout);
        // Threshold 1: every direction with energy (the two of the subspace and the bias's).
        let added = memory
            .extend(&layout, &theta, &inputs, 1.0 - 1e-12, 0)
            .unwrap();
        assert_eq!(added, vec![3]);
        let m = &memory.layers[0];
        for i in 0..3 {
            for j in 0..3 {
                let dot: f64 = (0..4)
                    .map(|r| m.columns[i * 4 + r] * m.columns[j * 4 + r])
                    .sum();
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((dot - want).abs() < 1e-12, "{i} {j}: {dot}");
            }
        }
        // Every [x; 1] lies in the span: its projection off the basis is zero.
        for x in inputs.chunks_exact(3) {
            let t = [x[0], x[1], x[2], 1.0];
            let mut residual = t;
            for c in m.columns.chunks_exact(4) {
                let dot: f64 = c.iter().zip(&t).map(|(a, b)| a * b).sum();
                for (r, a) in residual.iter_mut().zip(c) {
                    *r -= dot * a;
                }
            }
            assert!(residual.iter().all(|r| r.abs() < 1e-9), "{residual:?}");
        }
        // The same inputs again add nothing.
        assert_eq!(
            memory.extend(&layout, &theta, &inputs, 0.99, 0).unwrap(),
            vec![0]
        );
        // A lower threshold keeps fewer directions: the largest first, as many as leave at most
        // half the inputs' spread about their mean off the span, against a direct
        // eigendecomposition of Σ ããᵀ.
        let mut low = ProjectionMemory::empty(&layout);
        low.extend(&layout, &theta, &inputs, 0.5, 0).unwrap();
        let k = low.layers[0].cols();
        let mut gram = Mat::<f64>::zeros(4, 4);
        let mut mean = [0.0; 3];
        for x in inputs.chunks_exact(3) {
            let t = [x[0], x[1], x[2], 1.0];
            for i in 0..4 {
                for j in 0..4 {
                    gram[(i, j)] += t[i] * t[j];
                }
            }
            for (m, v) in mean.iter_mut().zip(x) {
                *m += v / n as f64;
            }
        }
        let spread: f64 = inputs
            .chunks_exact(3)
            .map(|x| {
                x.iter()
                    .zip(&mean)
                    .map(|(v, m)| (v - m) * (v - m))
                    .sum::<f64>()
            })
            .sum();
        let e = gram.as_ref().self_adjoint_eigen(Side::Lower).unwrap();
        let values: Vec<f64> = (0..4).rev().map(|j| e.S()[j]).collect();
        let total: f64 = values.iter().sum();
        let want = (1..=4)
            .find(|&k| total - values[..k].iter().sum::<f64>() <= 0.5 * spread)
            .unwrap();
        assert_eq!(k, want);
        assert!(k < 3, "the mean's direction and part of the spread: {k}");
        let top: Vec<f64> = (0..4).map(|i| e.U()[(i, 3)]).collect();
        let dot: f64 = top
            .iter()
            .zip(&low.layers[0].columns[..4])
            .map(|(a, b)| a * b)
            .sum();
        assert!((dot.abs() - 1.0).abs() < 1e-9, "{dot}");
    }

    #[test]
    fn a_projected_update_leaves_every_layers_pre_activations_on_the_old_inputs_unchanged() {
        let layout = MlpLayout::new(&[4, 6, 5, 2]).unwrap();
        let mut rng = Rng::new(9);
        let theta = layout.init(&mut rng, 0.7);
        // Old inputs in a 2-dimensional subspace of R⁴.
        let mut old = Vec::new();
        for _ in 0..50 {
            let (a, b) = (rng.normal(), rng.normal());
            old.extend_from_slice(&[a, b, a + b, a - 2.0 * b]);
        }
        let mut memory = ProjectionMemory::empty(&layout);
        memory
            .extend(&layout, &theta, &old, 1.0 - 1e-12, 0)
            .unwrap();
        assert!(memory.ranks()[0] <= 3);
        // A random change of every parameter, projected.
        let mut delta = vec![0.0; layout.n_params()];
        rng.fill_normal(&mut delta);
        let mut scratch = Scratch::default();
        memory.project(&layout, &mut delta, &mut scratch);
        let moved: Vec<f64> = theta.iter().zip(&delta).map(|(t, d)| t + 0.3 * d).collect();
        let outputs = |th: &[f64]| {
            let mut ws = Workspace::new(&layout, 50);
            ws.input_mut(50).copy_from_slice(&old);
            layout.forward(th, &mut ws, 50);
            ws.acts.clone()
        };
        let (before, after) = (outputs(&theta), outputs(&moved));
        for l in 1..before.len() {
            for (b, a) in before[l].iter().zip(&after[l]) {
                assert!((b - a).abs() < 1e-9, "layer {l}: {b} vs {a}");
            }
        }
        // Unprojected, the same change moves them.
        let mut raw = vec![0.0; layout.n_params()];
        rng.fill_normal(&mut raw);
        let moved: Vec<f64> = theta.iter().zip(&raw).map(|(t, d)| t + 0.3 * d).collect();
        let after = outputs(&moved);
        let last = before.len() - 1;
        let change: f64 = before[last]
            .iter()
            .zip(&after[last])
            .map(|(b, a)| (b - a).abs())
            .sum();
        assert!(change > 1e-2, "{change}");
    }
}
