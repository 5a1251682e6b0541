//! The multilayer perceptron μθ(o): hidden layers with one [`Activation`] (ReLU by default, the
//! paper's), a linear output layer, all parameters in one flat vector θ.
//!
//! # Parameter order
//! For layer l = 0 … L−1 (mapping `sizes[l]` inputs to `sizes[l + 1]` outputs), θ holds W_l
//! row-major (out × in, so `W_l[i][j]` is at `weight_range(l).start + i·in + j`) followed by b_l (out).
//! Layers follow one another in order. The Fisher diagonal F_i, the anchors θ_i, the optimiser
//! moments and the state file use the same order, so they are plain slices.
//!
//! # Batches
//! A batch of B points is a row-major (B × n) matrix; layer l computes
//! Z = A W_lᵀ + 1 b_lᵀ with faer matmuls, then A' = σ(Z) for hidden layers.

use std::ops::Range;

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use crate::multiversion::multiversion;
use crate::policy::error::PolicyError;
use crate::rng::Rng;

/// The hidden layers' activation σ. Every derivative is a function of the output a = σ(z),
/// which is what the backward pass keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Activation {
    /// max(z, 0) (the paper's). A unit inactive on every point of a task has zero gradient
    /// there, so its weights get zero diagonal Fisher (docs/design.md §6).
    #[default]
    Relu,
    /// max(z, 0.01 z): no dead region.
    LeakyRelu,
    /// ln(1 + eᶻ): smooth, no dead region. Its exp and log per unit make training about 25×
    /// slower than ReLU's.
    Softplus,
    /// tanh z (about 12× slower to train than ReLU).
    Tanh,
}

impl Activation {
    /// σ(z).
    pub fn apply(self, z: f64) -> f64 {
        match self {
            Self::Relu => z.max(0.0),
            Self::LeakyRelu => {
                if z > 0.0 {
                    z
                } else {
                    0.01 * z
                }
            }
            // ln(1 + eᶻ), which is z itself in f64 past z = 36 (e⁻³⁶ is below ε).
            Self::Softplus => {
                if z > 36.0 {
                    z
                } else {
                    z.exp().ln_1p()
                }
            }
            Self::Tanh => z.tanh(),
        }
    }

    /// δ ← δ ⊙ σ′ at the outputs `a`, one activation's loop each (the choice made once, so
    /// the loop vectorises); the same products as [`Self::derivative_from_output`] per entry.
    pub fn mask(self, delta: &mut [f64], a: &[f64]) {
        fn each(delta: &mut [f64], a: &[f64], derivative: impl Fn(f64) -> f64) {
            for (d, &a) in delta.iter_mut().zip(a) {
                *d *= derivative(a);
            }
        }
        match self {
            Self::Relu => each(delta, a, |a| Self::Relu.derivative_from_output(a)),
            Self::LeakyRelu => each(delta, a, |a| Self::LeakyRelu.derivative_from_output(a)),
            Self::Softplus => each(delta, a, |a| Self::Softplus.derivative_from_output(a)),
            Self::Tanh => each(delta, a, |a| Self::Tanh.derivative_from_output(a)),
        }
    }

    /// σ′(z) from a = σ(z).
    pub fn derivative_from_output(self, a: f64) -> f64 {
        match self {
            Self::Relu => {
                if a > 0.0 {
                    1.0
                } else {
                    0.0
                }
            }
            Self::LeakyRelu => {
                if a > 0.0 {
                    1.0
                } else {
                    0.01
                }
            }
            // σ′ = logistic(z) = 1 − e^(−a).
            Self::Softplus => -(-a).exp_m1(),
            Self::Tanh => 1.0 - a * a,
        }
    }

    /// The byte of the state file.
    pub fn to_byte(self) -> u8 {
        match self {
            Self::Relu => 0,
            Self::LeakyRelu => 1,
            Self::Softplus => 2,
            Self::Tanh => 3,
        }
    }

    /// From the state file's byte.
    pub fn from_byte(b: u8) -> Option<Self> {
        Some(match b {
            0 => Self::Relu,
            1 => Self::LeakyRelu,
            2 => Self::Softplus,
            3 => Self::Tanh,
            _ => return None,
        })
    }
}

/// The layer sizes of an MLP, its activation and where each layer's parameters sit in θ.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MlpLayout {
    sizes: Vec<usize>,
    activation: Activation,
    /// `starts[l]` is the offset of W_l; `starts[L]` is the number of parameters.
    starts: Vec<usize>,
}

impl MlpLayout {
    /// A ReLU layout for layer sizes `[n_in, hidden…, n_out]` (at least two sizes, all ≥ 1).
    pub fn new(sizes: &[usize]) -> Result<Self, PolicyError> {
        Self::with_activation(sizes, Activation::Relu)
    }

    /// A layout with the given hidden activation.
    pub fn with_activation(sizes: &[usize], activation: Activation) -> Result<Self, PolicyError> {
        if sizes.len() < 2 {
            return Err(PolicyError::Config {
                field: "layer sizes",
                reason: format!("{sizes:?} needs at least an input and an output size"),
            });
        }
        if sizes.contains(&0) {
            return Err(PolicyError::Config {
                field: "layer sizes",
                reason: format!("{sizes:?} has a zero size"),
            });
        }
        let mut starts = vec![0];
        for w in sizes.windows(2) {
            let last = starts[starts.len() - 1];
            starts.push(last + w[1] * w[0] + w[1]);
        }
        Ok(Self {
            sizes: sizes.to_vec(),
            activation,
            starts,
        })
    }

    /// The hidden layers' activation.
    pub fn activation(&self) -> Activation {
        self.activation
    }

    /// `[n_in, hidden…, n_out]`.
    pub fn sizes(&self) -> &[usize] {
        &self.sizes
    }

    /// Number of weight layers L (= `sizes().len() − 1`).
    pub fn n_layers(&self) -> usize {
        self.sizes.len() - 1
    }

    /// Input dimension dO.
    pub fn n_inputs(&self) -> usize {
        self.sizes[0]
    }

    /// Output dimension dU.
    pub fn n_outputs(&self) -> usize {
        self.sizes[self.sizes.len() - 1]
    }

    /// Length of θ.
    pub fn n_params(&self) -> usize {
        self.starts[self.starts.len() - 1]
    }

    /// Largest layer width (input included).
    pub fn max_width(&self) -> usize {
        self.sizes.iter().copied().max().unwrap_or(0)
    }

    /// Where W_l (out × in, row-major) sits in θ.
    pub fn weight_range(&self, l: usize) -> Range<usize> {
        let s = self.starts[l];
        s..s + self.sizes[l + 1] * self.sizes[l]
    }

    /// Where b_l (out) sits in θ.
    pub fn bias_range(&self, l: usize) -> Range<usize> {
        let s = self.starts[l] + self.sizes[l + 1] * self.sizes[l];
        s..s + self.sizes[l + 1]
    }

    /// Initial θ: every weight N(0, std²) from `rng` (layer by layer, row-major), biases 0.
    pub fn init(&self, rng: &mut Rng, std: f64) -> Vec<f64> {
        let mut theta = vec![0.0; self.n_params()];
        for l in 0..self.n_layers() {
            for w in &mut theta[self.weight_range(l)] {
                *w = std * rng.normal();
            }
        }
        theta
    }

    fn weights<'a>(&self, theta: &'a [f64], l: usize) -> MatRef<'a, f64> {
        MatRef::from_row_major_slice(
            &theta[self.weight_range(l)],
            self.sizes[l + 1],
            self.sizes[l],
        )
    }

    /// μθ(o) for one point, with plain loops (no allocation): `out` (dU); `a`, `b` are scratch
    /// of at least [`Self::max_width`] entries each.
    pub fn forward_one(
        &self,
        theta: &[f64],
        input: &[f64],
        out: &mut [f64],
        a: &mut [f64],
        b: &mut [f64],
    ) {
        let n_in = self.sizes[0];
        a[..n_in].copy_from_slice(&input[..n_in]);
        let (mut cur, mut next) = (a, b);
        let last = self.n_layers() - 1;
        for l in 0..=last {
            let (n_in, n_out) = (self.sizes[l], self.sizes[l + 1]);
            let w = &theta[self.weight_range(l)];
            let bias = &theta[self.bias_range(l)];
            for i in 0..n_out {
                let row = &w[i * n_in..(i + 1) * n_in];
                let z = bias[i]
                    + row
                        .iter()
                        .zip(&cur[..n_in])
                        .map(|(w, x)| w * x)
                        .sum::<f64>();
                next[i] = if l < last {
                    self.activation.apply(z)
                } else {
                    z
                };
            }
            std::mem::swap(&mut cur, &mut next);
        }
        out[..self.n_outputs()].copy_from_slice(&cur[..self.n_outputs()]);
    }

    /// Every layer's W_lᵀ ((in × out) row-major), the layers one after another: the layout
    /// [`Self::forward_one_transposed`] reads.
    pub fn transposed_weights(&self, theta: &[f64]) -> Vec<f64> {
        let mut wt = Vec::with_capacity(self.n_params());
        for l in 0..self.n_layers() {
            let (n_in, n_out) = (self.sizes[l], self.sizes[l + 1]);
            let w = &theta[self.weight_range(l)];
            for j in 0..n_in {
                wt.extend((0..n_out).map(|i| w[i * n_in + j]));
            }
        }
        wt
    }

    /// [`Self::forward_one`] with the weights read from `wt` ([`Self::transposed_weights`] of
    /// `theta`; the biases from `theta`), bit for bit the same numbers. Each unit's sum runs over
    /// the inputs in the same order, with the same roundings (a product, then a sum: no fused
    /// multiply-add), starting where `f64`'s `Sum` starts; only the units are taken side by side,
    /// so the loop vectorises instead of waiting on one running sum.
    pub fn forward_one_transposed(
        &self,
        theta: &[f64],
        wt: &[f64],
        input: &[f64],
        out: &mut [f64],
        a: &mut [f64],
        b: &mut [f64],
    ) {
        let start: f64 = std::iter::empty::<f64>().sum();
        let n_in = self.sizes[0];
        a[..n_in].copy_from_slice(&input[..n_in]);
        let (mut cur, mut next) = (a, b);
        let last = self.n_layers() - 1;
        let mut offset = 0;
        for l in 0..=last {
            let (n_in, n_out) = (self.sizes[l], self.sizes[l + 1]);
            let w = &wt[offset..offset + n_in * n_out];
            offset += n_in * n_out;
            let sums = &mut next[..n_out];
            sums.fill(start);
            accumulate_columns(sums, w, &cur[..n_in]);
            for (s, bias) in sums.iter_mut().zip(&theta[self.bias_range(l)]) {
                let z = bias + *s;
                *s = if l < last {
                    self.activation.apply(z)
                } else {
                    z
                };
            }
            std::mem::swap(&mut cur, &mut next);
        }
        out[..self.n_outputs()].copy_from_slice(&cur[..self.n_outputs()]);
    }

    /// Batched forward pass over the first `rows` rows of `ws.input` (see [`Workspace`]);
    /// afterwards [`Workspace::output`] holds μθ for each row and the hidden activations are kept
    /// for [`Self::backward`].
    pub fn forward(&self, theta: &[f64], ws: &mut Workspace, rows: usize) {
        debug_assert!(rows <= ws.cap);
        let last = self.n_layers() - 1;
        for l in 0..=last {
            let (n_in, n_out) = (self.sizes[l], self.sizes[l + 1]);
            let (before, after) = ws.acts.split_at_mut(l + 1);
            let a = MatRef::from_row_major_slice(&before[l][..rows * n_in], rows, n_in);
            let z_data = &mut after[0][..rows * n_out];
            matmul(
                MatMut::from_row_major_slice_mut(z_data, rows, n_out),
                Accum::Replace,
                a,
                self.weights(theta, l).transpose(),
                1.0,
                Par::Seq,
            );
            let bias = &theta[self.bias_range(l)];
            for row in z_data.chunks_exact_mut(n_out) {
                for (z, b) in row.iter_mut().zip(bias) {
                    *z += b;
                    if l < last {
                        *z = self.activation.apply(*z);
                    }
                }
            }
        }
    }

    /// Batched backward pass after [`Self::forward`] on the same `rows`: takes ∂ℓ/∂μ from
    /// [`Workspace::output_grad_mut`] (rows × dU) and writes ∂ℓ/∂θ into `grad` (overwritten,
    /// summed over the rows). The output gradient buffer is consumed.
    pub fn backward(&self, theta: &[f64], ws: &mut Workspace, rows: usize, grad: &mut [f64]) {
        for l in (0..self.n_layers()).rev() {
            let (n_in, n_out) = (self.sizes[l], self.sizes[l + 1]);
            let delta = MatRef::from_row_major_slice(&ws.delta[..rows * n_out], rows, n_out);
            let a = MatRef::from_row_major_slice(&ws.acts[l][..rows * n_in], rows, n_in);
            matmul(
                MatMut::from_row_major_slice_mut(&mut grad[self.weight_range(l)], n_out, n_in),
                Accum::Replace,
                delta.transpose(),
                a,
                1.0,
                Par::Seq,
            );
            let gb = &mut grad[self.bias_range(l)];
            gb.fill(0.0);
            for row in ws.delta[..rows * n_out].chunks_exact(n_out) {
                for (g, d) in gb.iter_mut().zip(row) {
                    *g += d;
                }
            }
            if l > 0 {
                self.backprop_layer(theta, ws, rows, l);
            }
        }
    }

    /// Batched input gradient after [`Self::forward`] on the same `rows`: takes ∂ℓ/∂μ from
    /// [`Workspace::output_grad_mut`] (rows × dU) and writes ∂ℓ/∂input (rows × n_0) into `out`,
    /// without the parameters' gradient (DDPG's actor step needs ∂Q/∂a of the critic). The
    /// output gradient buffer is consumed.
    pub fn input_gradient(&self, theta: &[f64], ws: &mut Workspace, rows: usize, out: &mut [f64]) {
        for l in (1..self.n_layers()).rev() {
            self.backprop_layer(theta, ws, rows, l);
        }
        let (n_in, n_out) = (self.sizes[0], self.sizes[1]);
        matmul(
            MatMut::from_row_major_slice_mut(&mut out[..rows * n_in], rows, n_in),
            Accum::Replace,
            MatRef::from_row_major_slice(&ws.delta[..rows * n_out], rows, n_out),
            self.weights(theta, 0),
            1.0,
            Par::Seq,
        );
    }

    /// Backpropagates the (rows × n_out) `ws.delta` at the output of layer `l` to its input,
    /// masking with the activation's derivative at layer l − 1; used by [`Self::backward`],
    /// [`Self::input_gradient`] and the batched passes of the Fisher and MAS. Result in `ws.delta`
    /// (rows × n_in).
    pub(crate) fn backprop_layer(&self, theta: &[f64], ws: &mut Workspace, rows: usize, l: usize) {
        let (n_in, n_out) = (self.sizes[l], self.sizes[l + 1]);
        matmul(
            MatMut::from_row_major_slice_mut(&mut ws.delta_next[..rows * n_in], rows, n_in),
            Accum::Replace,
            MatRef::from_row_major_slice(&ws.delta[..rows * n_out], rows, n_out),
            self.weights(theta, l),
            1.0,
            Par::Seq,
        );
        self.activation.mask(
            &mut ws.delta_next[..rows * n_in],
            &ws.acts[l][..rows * n_in],
        );
        std::mem::swap(&mut ws.delta, &mut ws.delta_next);
    }
}

/// Preallocated buffers for batched passes of up to `cap` points through one layout.
#[derive(Debug, Clone)]
pub struct Workspace {
    cap: usize,
    /// `acts[0]` is the input (cap × n_0), `acts[l]` the output of layer l − 1 (after its activation),
    /// `acts[L]` the network output μθ (cap × dU).
    pub(crate) acts: Vec<Vec<f64>>,
    /// ∂ℓ/∂Z of the layer being backpropagated (cap × max width).
    pub(crate) delta: Vec<f64>,
    pub(crate) delta_next: Vec<f64>,
    /// Per-point scratch of dU entries (the residual u* − μθ).
    pub(crate) err: Vec<f64>,
}

impl Workspace {
    /// Buffers for batches of up to `cap` points.
    pub fn new(layout: &MlpLayout, cap: usize) -> Self {
        let width = layout.max_width();
        Self {
            cap,
            acts: layout.sizes().iter().map(|n| vec![0.0; cap * n]).collect(),
            delta: vec![0.0; cap * width],
            delta_next: vec![0.0; cap * width],
            err: vec![0.0; layout.n_outputs()],
        }
    }

    /// The largest batch these buffers hold.
    pub fn capacity(&self) -> usize {
        self.cap
    }

    /// The input rows to fill before [`MlpLayout::forward`]: (rows × dO), row-major.
    pub fn input_mut(&mut self, rows: usize) -> &mut [f64] {
        let n = self.acts[0].len() / self.cap.max(1);
        &mut self.acts[0][..rows * n]
    }

    /// μθ of the last forward pass: (rows × dU), row-major.
    pub fn output(&self, rows: usize) -> &[f64] {
        let last = &self.acts[self.acts.len() - 1];
        let n = last.len() / self.cap.max(1);
        &last[..rows * n]
    }

    /// The output and the buffer for ∂ℓ/∂μ (both rows × dU) at once.
    pub fn output_and_grad_mut(&mut self, rows: usize) -> (&[f64], &mut [f64]) {
        let last = &self.acts[self.acts.len() - 1];
        let n = last.len() / self.cap.max(1);
        (&last[..rows * n], &mut self.delta[..rows * n])
    }

    /// The buffer for ∂ℓ/∂μ (rows × dU) that [`MlpLayout::backward`] reads.
    pub fn output_grad_mut(&mut self, rows: usize) -> &mut [f64] {
        self.output_and_grad_mut(rows).1
    }
}

multiversion!(
    /// sums_i += w_ji · x_j for j = 0, 1, … in order (`w` (in × out) row-major, out =
    /// `sums.len()`), in the widest registers the CPU has; each sum's operations and their order
    /// are the same on every path (IEEE-exact: a product, then a sum, no fused multiply-add).
    fn accumulate_columns(sums: &mut [f64], w: &[f64], x: &[f64]) => accumulate_columns_elements,
        ["avx512f" => accumulate_columns_avx512, "avx2" => accumulate_columns_avx2]
);

/// [`accumulate_columns`]' loop, inlined into each instruction-set variant.
#[inline(always)]
fn accumulate_columns_elements(sums: &mut [f64], w: &[f64], x: &[f64]) {
    for (x, column) in x.iter().zip(w.chunks_exact(sums.len())) {
        for (s, w) in sums.iter_mut().zip(column) {
            *s += w * x;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_offsets_follow_the_documented_order() {
        let l = MlpLayout::new(&[3, 5, 2]).unwrap();
        assert_eq!(l.weight_range(0), 0..15);
        assert_eq!(l.bias_range(0), 15..20);
        assert_eq!(l.weight_range(1), 20..30);
        assert_eq!(l.bias_range(1), 30..32);
        assert_eq!(l.n_params(), 32);
        assert!(MlpLayout::new(&[3]).is_err());
        assert!(MlpLayout::new(&[3, 0, 2]).is_err());
    }

    #[test]
    fn the_input_gradient_matches_finite_differences() {
        for activation in [Activation::Relu, Activation::Tanh] {
            let l = MlpLayout::with_activation(&[4, 7, 5, 2], activation).unwrap();
            let mut rng = Rng::new(11);
            let theta = l.init(&mut rng, 0.6);
            let (rows, n0) = (3, 4);
            let mut input = vec![0.0; rows * n0];
            rng.fill_normal(&mut input);
            // ℓ = Σ_rows c · μ(input), so ∂ℓ/∂input is the input gradient with output grad c.
            let c = [0.7, -1.3];
            let loss = |x: &[f64]| {
                let mut ws = Workspace::new(&l, rows);
                ws.input_mut(rows).copy_from_slice(x);
                l.forward(&theta, &mut ws, rows);
                ws.output(rows)
                    .chunks_exact(2)
                    .map(|o| c[0] * o[0] + c[1] * o[1])
                    .sum::<f64>()
            };
            let mut ws = Workspace::new(&l, rows);
            ws.input_mut(rows).copy_from_slice(&input);
            l.forward(&theta, &mut ws, rows);
            for g in ws.output_grad_mut(rows).chunks_exact_mut(2) {
                g.copy_from_slice(&c);
            }
            let mut grad = vec![0.0; rows * n0];
            l.input_gradient(&theta, &mut ws, rows, &mut grad);
            for i in 0..rows * n0 {
                let h = 1e-6;
                let (mut up, mut down) = (input.clone(), input.clone());
                up[i] += h;
                down[i] -= h;
                let fd = (loss(&up) - loss(&down)) / (2.0 * h);
                assert!(
                    (fd - grad[i]).abs() < 1e-6 * (1.0 + fd.abs()),
                    "{i}: {fd} vs {}",
                    grad[i]
                );
            }
        }
    }

    #[test]
    fn transposed_single_point_pass_is_bit_identical_to_the_row_pass() {
        // The reference is forward_one's running sum per unit; the transposed pass must give
        // the same bits (signs of zero included) for every activation and width.
        for (sizes, activation) in [
            (&[26, 256, 256, 7][..], Activation::Relu),
            (&[3, 100, 100, 1][..], Activation::Relu),
            (&[5, 9, 3][..], Activation::LeakyRelu),
            (&[4, 7, 2][..], Activation::Softplus),
            (&[4, 7, 6, 2][..], Activation::Tanh),
        ] {
            let l = MlpLayout::with_activation(sizes, activation).unwrap();
            let mut rng = Rng::new(11);
            let theta = l.init(&mut rng, 0.3);
            let wt = l.transposed_weights(&theta);
            let width = l.max_width();
            let (mut a, mut b) = (vec![0.0; width], vec![0.0; width]);
            let (mut c, mut d) = (vec![0.0; width], vec![0.0; width]);
            let mut input = vec![0.0; sizes[0]];
            for trial in 0..20 {
                rng.fill_normal(&mut input);
                if trial % 4 == 0 {
                    input[0] = 0.0;
                    input[sizes[0] - 1] = -0.0;
                }
                let (mut want, mut got) = (vec![0.0; l.n_outputs()], vec![0.0; l.n_outputs()]);
                l.forward_one(&theta, &input, &mut want, &mut a, &mut b);
                l.forward_one_transposed(&theta, &wt, &input, &mut got, &mut c, &mut d);
                let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(
                    bits(&want),
                    bits(&got),
                    "{sizes:?} {activation:?} trial {trial}"
                );
            }
        }
    }

    #[test]
    fn batched_forward_matches_single_point_forward() {
        let l = MlpLayout::new(&[3, 6, 4, 2]).unwrap();
        let mut rng = Rng::new(3);
        let theta = l.init(&mut rng, 0.7);
        let mut ws = Workspace::new(&l, 5);
        let mut input = vec![0.0; 15];
        rng.fill_normal(&mut input);
        ws.input_mut(5).copy_from_slice(&input);
        l.forward(&theta, &mut ws, 5);
        let (mut a, mut b, mut out) = (vec![0.0; 6], vec![0.0; 6], [0.0; 2]);
        for r in 0..5 {
            l.forward_one(&theta, &input[r * 3..r * 3 + 3], &mut out, &mut a, &mut b);
            for (o, w) in out.iter().zip(&ws.output(5)[r * 2..r * 2 + 2]) {
                assert!((o - w).abs() < 1e-14);
            }
        }
    }
}
