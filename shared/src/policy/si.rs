//! Synaptic Intelligence (Zenke, Poole & Ganguli 2017), an importance measure Ω in place of the
//! Fisher: how much each parameter's own movement lowered the task's loss while the task was
//! trained.
//!
//! Over the task's Adam steps s the path integral ω_k = Σ_s −g_k(s) (θ_k(s+1) − θ_k(s)) sums
//! each parameter's share of the decrease of the data loss (g the minibatch gradient of the data
//! term alone, before the weight decay and the anchors are added). At the task's end
//! Ω_k = max(ω_k, 0) / ((θ_k − θ_k^start)² + ξ), θ^start the parameters when the task's training
//! began and ξ the damping (`[policy] si_damping`), which keeps a parameter that barely moved
//! from a huge Ω. Unlike the Fisher it is measured along the whole path, not at θ_i alone, so a
//! weight that mattered early in training and then settled keeps its weight.

/// The running path integral of the task being trained.
#[derive(Debug, Clone, PartialEq)]
pub struct PathIntegral {
    /// ω, the sum so far (same order as θ).
    pub omega: Vec<f64>,
    /// θ when the task's training began.
    pub start: Vec<f64>,
}

impl PathIntegral {
    /// A path starting at `theta`, its sum 0.
    pub fn starting_at(theta: &[f64]) -> Self {
        Self {
            omega: vec![0.0; theta.len()],
            start: theta.to_vec(),
        }
    }

    /// Adds one step's −g ⊙ (θ_after − θ_before).
    pub fn record(&mut self, grad: &[f64], before: &[f64], after: &[f64]) {
        for (((w, g), b), a) in self.omega.iter_mut().zip(grad).zip(before).zip(after) {
            *w -= g * (a - b);
        }
    }

    /// Ω at `theta`, the parameters at the task's end: max(ω, 0) / ((θ − θ^start)² + ξ).
    pub fn importance(&self, theta: &[f64], damping: f64) -> Vec<f64> {
        self.omega
            .iter()
            .zip(theta)
            .zip(&self.start)
            .map(|((w, t), s)| w.max(0.0) / ((t - s) * (t - s) + damping))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// On a quadratic loss ½ Σ c_k θ_k² followed by exact gradient flow (tiny steps), the path
    /// integral of each parameter is its own share of the loss decrease, ½ c_k (θ_k(0)² −
    /// θ_k(T)²): the closed form the sum must reach.
    #[test]
    fn on_a_quadratic_the_path_integral_is_each_parameters_loss_decrease() {
        let c = [3.0, 0.5, 0.0];
        let mut theta = vec![1.0, -2.0, 0.7];
        let start = theta.clone();
        let mut path = PathIntegral::starting_at(&theta);
        let lr = 1e-4;
        for _ in 0..20_000 {
            let g: Vec<f64> = theta.iter().zip(&c).map(|(t, c)| c * t).collect();
            let before = theta.clone();
            for (t, g) in theta.iter_mut().zip(&g) {
                *t -= lr * g;
            }
            path.record(&g, &before, &theta);
        }
        for k in 0..3 {
            let exact = 0.5 * c[k] * (start[k] * start[k] - theta[k] * theta[k]);
            assert!(
                (path.omega[k] - exact).abs() <= 1e-3 * exact.abs().max(1e-12),
                "{k}: {} vs {exact}",
                path.omega[k]
            );
        }
        // Ω divides by the squared distance moved plus ξ; a parameter that did not matter
        // (c = 0) has Ω = 0.
        let omega = path.importance(&theta, 0.1);
        for k in 0..3 {
            let d = theta[k] - start[k];
            assert!((omega[k] - path.omega[k].max(0.0) / (d * d + 0.1)).abs() < 1e-15);
        }
        assert_eq!(omega[2], 0.0);
        // A parameter whose movement raised the loss gets 0, not a negative weight.
        let mut up = PathIntegral::starting_at(&[0.0]);
        up.record(&[1.0], &[0.0], &[0.5]);
        assert_eq!(up.importance(&[0.5], 0.1), vec![0.0]);
    }
}
