//! The policy's input features φ(x) of a state x (docs/design.md §6): the state
//! itself, or, for a state whose first entry is an angle, [cos x₀, sin x₀, x₁, …] (gymnasium's
//! Pendulum-v1 observation), so that the two ways up are one input and the input stays bounded
//! over any number of turns.

use serde::{Deserialize, Serialize};

/// Which features the network sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Features {
    /// φ(x) = x.
    #[default]
    State,
    /// φ(x) = [cos x₀, sin x₀, x₁, …]: the first entry is an angle.
    AngleTrig,
}

impl Features {
    /// dim φ for a state of `dx` entries.
    pub fn dim(self, dx: usize) -> usize {
        match self {
            Self::State => dx,
            Self::AngleTrig => dx + 1,
        }
    }

    /// φ(x) into `out` (dim φ entries).
    pub fn map(self, x: &[f64], out: &mut [f64]) {
        match self {
            Self::State => out.copy_from_slice(x),
            Self::AngleTrig => {
                out[0] = x[0].cos();
                out[1] = x[0].sin();
                out[2..].copy_from_slice(&x[1..]);
            }
        }
    }

    /// φ of every row of `xs` (N × dx, row-major).
    pub fn map_rows(self, xs: &[f64], dx: usize) -> Vec<f64> {
        let d = self.dim(dx);
        let rows = xs.len() / dx.max(1);
        let mut out = vec![0.0; rows * d];
        for (o, x) in out
            .chunks_exact_mut(d.max(1))
            .zip(xs.chunks_exact(dx.max(1)))
        {
            self.map(x, o);
        }
        out
    }

    /// The file byte of the variant.
    pub fn to_byte(self) -> u8 {
        match self {
            Self::State => 0,
            Self::AngleTrig => 1,
        }
    }

    /// The variant of a file byte.
    pub fn from_byte(b: u8) -> Option<Self> {
        match b {
            0 => Some(Self::State),
            1 => Some(Self::AngleTrig),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn angle_features_are_periodic_and_keep_the_rest() {
        let f = Features::AngleTrig;
        let mut a = [0.0; 3];
        let mut b = [0.0; 3];
        f.map(&[0.3, -2.0], &mut a);
        f.map(&[0.3 + 4.0 * std::f64::consts::PI, -2.0], &mut b);
        assert!((a[0] - 0.3f64.cos()).abs() < 1e-15 && (a[1] - 0.3f64.sin()).abs() < 1e-15);
        assert_eq!(a[2], -2.0);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-12);
        }
        assert_eq!(
            Features::State.map_rows(&[1.0, 2.0, 3.0, 4.0], 2),
            vec![1.0, 2.0, 3.0, 4.0]
        );
        assert_eq!(f.map_rows(&[0.0, 5.0], 2), vec![1.0, 0.0, 5.0]);
    }
}
