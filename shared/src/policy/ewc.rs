//! Elastic weight consolidation: the anchors (θ_i, F_i, λ_i) of earlier tasks and their penalty
//! Σ_i (λ_i/2) (θ − θ_i)ᵀ diag(F_i) (θ − θ_i), the second term of eq. 6.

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
}

/// Σ_i (λ_i/2) Σ_j F_ij (θ_j − θ_ij)²; adds its gradient Σ_i λ_i F_ij (θ_j − θ_ij) to `grad`
/// if given. Anchors with λ_i = 0 are skipped.
pub fn ewc_penalty(theta: &[f64], anchors: &[EwcAnchor], mut grad: Option<&mut [f64]>) -> f64 {
    let mut value = 0.0;
    for a in anchors.iter().filter(|a| a.lambda != 0.0) {
        let mut sum = 0.0;
        match grad.as_deref_mut() {
            Some(g) => {
                for (((g, t), t0), f) in g.iter_mut().zip(theta).zip(&a.theta).zip(&a.fisher) {
                    let fd = f * (t - t0);
                    sum += fd * (t - t0);
                    *g += a.lambda * fd;
                }
            }
            None => {
                for ((t, t0), f) in theta.iter().zip(&a.theta).zip(&a.fisher) {
                    sum += f * (t - t0) * (t - t0);
                }
            }
        }
        value += 0.5 * a.lambda * sum;
    }
    value
}
