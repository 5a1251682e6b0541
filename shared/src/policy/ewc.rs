//! Elastic weight consolidation: the anchors (θ_i, F_i, λ_i) of earlier tasks and their penalty
//! Σ_i (λ_i/2) (θ − θ_i)ᵀ diag(F_i + φ_i) (θ − θ_i), the second term of eq. 6. The floor φ_i
//! (0 in the paper's form) keeps parameters whose Fisher on D_i is exactly 0 (ReLU units dead
//! on every point of D_i, docs/design.md §6) from moving freely.

/// What task i leaves behind for later tasks: its trained parameters θ_i, the diagonal of its
/// Fisher information F_i at θ_i (same order as θ, see [`crate::policy::mlp`]) and its weight λ_i.
#[derive(Debug, Clone, PartialEq)]
pub struct EwcAnchor {
    /// θ_i.
    pub theta: Vec<f64>,
    /// diag F_i.
    pub fisher: Vec<f64>,
    /// λ_i (0 under Policy1).
    pub lambda: f64,
    /// φ_i, added to every entry of diag F_i in the penalty (0: the paper's form).
    pub floor: f64,
}

/// Σ_i (λ_i/2) Σ_j (F_ij + φ_i) (θ_j − θ_ij)²; adds its gradient to `grad`
/// if given. Anchors with λ_i = 0 are skipped.
pub fn ewc_penalty(theta: &[f64], anchors: &[EwcAnchor], mut grad: Option<&mut [f64]>) -> f64 {
    let mut value = 0.0;
    for a in anchors.iter().filter(|a| a.lambda != 0.0) {
        let mut sum = 0.0;
        match grad.as_deref_mut() {
            Some(g) => {
                for (((g, t), t0), f) in g.iter_mut().zip(theta).zip(&a.theta).zip(&a.fisher) {
                    let fd = (f + a.floor) * (t - t0);
                    sum += fd * (t - t0);
                    *g += a.lambda * fd;
                }
            }
            None => {
                for ((t, t0), f) in theta.iter().zip(&a.theta).zip(&a.fisher) {
                    sum += (f + a.floor) * (t - t0) * (t - t0);
                }
            }
        }
        value += 0.5 * a.lambda * sum;
    }
    value
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_floor_adds_to_every_fisher_entry_and_the_gradient_matches_differences() {
        let a = EwcAnchor {
            theta: vec![0.5, -1.0, 2.0],
            fisher: vec![0.0, 3.0, 0.5],
            lambda: 2.0,
            floor: 0.25,
        };
        let theta = [1.5, -0.5, 2.0];
        let anchors = [a];
        // λ/2 Σ (F + φ) Δ² = 1 · (0.25 · 1 + 3.25 · 0.25 + 0) = 1.0625
        let mut grad = vec![0.0; 3];
        let v = ewc_penalty(&theta, &anchors, Some(&mut grad));
        assert!((v - 1.0625).abs() < 1e-15);
        assert!((ewc_penalty(&theta, &anchors, None) - v).abs() < 1e-15);
        for j in 0..3 {
            let (mut p, mut m) = (theta, theta);
            p[j] += 1e-6;
            m[j] -= 1e-6;
            let fd = (ewc_penalty(&p, &anchors, None) - ewc_penalty(&m, &anchors, None)) / 2e-6;
            assert!((fd - grad[j]).abs() < 1e-8, "{j}: {fd} vs {}", grad[j]);
        }
        // A zero-Fisher parameter is held by the floor alone.
        assert!(grad[0] > 0.0);
    }
}
