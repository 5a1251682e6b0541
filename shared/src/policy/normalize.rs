//! Observation normalisation o ↦ o ⊙ scale + bias (docs/design.md §6), fitted on the first task's
//! observations and then fixed, so the network sees the same input map on every later task.

/// Per-dimension affine map of the observation: scale = 1 / max(std, 1e-3), bias = −mean·scale.
#[derive(Debug, Clone, PartialEq)]
pub struct Normalization {
    /// Per-dimension scale.
    pub scale: Vec<f64>,
    /// Per-dimension bias.
    pub bias: Vec<f64>,
}

/// The smallest standard deviation a dimension is divided by (a constant dimension keeps its
/// values instead of blowing up).
pub const MIN_STD: f64 = 1e-3;

impl Normalization {
    /// scale 1, bias 0 (used before the first task).
    pub fn identity(dim: usize) -> Self {
        Self {
            scale: vec![1.0; dim],
            bias: vec![0.0; dim],
        }
    }

    /// Fitted on `obs` (N × dim, row-major, N ≥ 1): mean and population standard deviation
    /// (divided by N) per dimension.
    pub fn fit(obs: &[f64], dim: usize) -> Self {
        let n = (obs.len() / dim.max(1)).max(1) as f64;
        let mut mean = vec![0.0; dim];
        for row in obs.chunks_exact(dim.max(1)) {
            for (m, x) in mean.iter_mut().zip(row) {
                *m += x;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n);
        let mut var = vec![0.0; dim];
        for row in obs.chunks_exact(dim.max(1)) {
            for ((v, x), m) in var.iter_mut().zip(row).zip(&mean) {
                *v += (x - m) * (x - m);
            }
        }
        let scale: Vec<f64> = var
            .iter()
            .map(|v| 1.0 / (v / n).sqrt().max(MIN_STD))
            .collect();
        let bias = mean.iter().zip(&scale).map(|(m, s)| -m * s).collect();
        Self { scale, bias }
    }

    /// Input dimension.
    pub fn dim(&self) -> usize {
        self.scale.len()
    }

    /// `out = x ⊙ scale + bias` for one observation.
    pub fn apply(&self, x: &[f64], out: &mut [f64]) {
        for (((o, x), s), b) in out.iter_mut().zip(x).zip(&self.scale).zip(&self.bias) {
            *o = x * s + b;
        }
    }

    /// Normalises every row of `obs` (N × dim).
    pub fn apply_rows(&self, obs: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; obs.len()];
        if self.dim() == 0 {
            return out;
        }
        for (o, x) in out
            .chunks_exact_mut(self.dim())
            .zip(obs.chunks_exact(self.dim()))
        {
            self.apply(x, o);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fitted_map_gives_zero_mean_unit_std_and_guards_constant_dims() {
        let obs = [1.0, 5.0, 3.0, 5.0, 5.0, 5.0];
        let n = Normalization::fit(&obs, 2);
        let o = n.apply_rows(&obs);
        let m0 = (o[0] + o[2] + o[4]) / 3.0;
        let v0 = (o[0] * o[0] + o[2] * o[2] + o[4] * o[4]) / 3.0;
        assert!(m0.abs() < 1e-12 && (v0 - 1.0).abs() < 1e-12);
        assert_eq!(n.scale[1], 1.0 / MIN_STD);
        assert!(o[1].abs() < 1e-9);
    }
}
