//! The training points of one task: observations o, target actions u* and target precisions P.

use crate::local::controller::LinearGaussianController;
use crate::local::trajectory::Trajectory;
use crate::policy::error::{PolicyError, check_dimensions, check_finite};

/// The points (o_j, u*_j, P_j) the global policy is trained on for one task (or several tasks
/// merged with [`TaskData::merged`]).
///
/// Layout (row-major): `obs` (N, dO) raw (unnormalised) observations, `targets` (N, dU) target
/// actions u*, `precision` (N, dU, dU) the target precision P (symmetrised on construction; the
/// quadratic form ½ eᵀ P e is unchanged by that).
#[derive(Debug, Clone, PartialEq)]
pub struct TaskData {
    /// Observation dimension dO.
    pub d_obs: usize,
    /// Action dimension dU.
    pub du: usize,
    /// Observations, (N, dO).
    pub obs: Vec<f64>,
    /// Targets u*, (N, dU).
    pub targets: Vec<f64>,
    /// Precisions P, (N, dU, dU).
    pub precision: Vec<f64>,
}

impl TaskData {
    /// Checks the lengths (N ≥ 1 points), that every value is finite and that every P has a
    /// positive diagonal; symmetrises P.
    pub fn new(
        d_obs: usize,
        du: usize,
        obs: Vec<f64>,
        targets: Vec<f64>,
        mut precision: Vec<f64>,
    ) -> Result<Self, PolicyError> {
        // Symmetrise (a non-finite pair is left as it is, for `validate` to name).
        for p in precision.chunks_exact_mut((du * du).max(1)) {
            for i in 0..du {
                for j in 0..i {
                    let s = 0.5 * (p[i * du + j] + p[j * du + i]);
                    if s.is_finite() {
                        p[i * du + j] = s;
                        p[j * du + i] = s;
                    }
                }
            }
        }
        let data = Self {
            d_obs,
            du,
            obs,
            targets,
            precision,
        };
        data.validate()?;
        Ok(data)
    }

    /// Checks N ≥ 1, the lengths, that every value is finite and that every P has a positive
    /// diagonal (the fields are public, so the learner checks again before using them).
    pub fn validate(&self) -> Result<(), PolicyError> {
        let (d_obs, du) = (self.d_obs, self.du);
        if d_obs == 0 || du == 0 {
            return Err(PolicyError::Config {
                field: "task data dimensions",
                reason: format!("dO = {d_obs}, dU = {du} must both be ≥ 1"),
            });
        }
        let n = self.obs.len() / d_obs;
        if n == 0 {
            return Err(PolicyError::Empty { what: "task data" });
        }
        check_dimensions(&[
            ("obs length (N·dO)", self.obs.len(), n * d_obs),
            ("targets length (N·dU)", self.targets.len(), n * du),
            (
                "precision length (N·dU·dU)",
                self.precision.len(),
                n * du * du,
            ),
        ])?;
        check_finite("obs", &self.obs, d_obs)?;
        check_finite("targets", &self.targets, du)?;
        check_finite("precision", &self.precision, du * du)?;
        for (point, p) in self.precision.chunks_exact(du * du).enumerate() {
            for i in 0..du {
                let value = p[i * du + i];
                if value <= 0.0 {
                    return Err(PolicyError::NonPositivePrecision {
                        point,
                        index: i,
                        value,
                    });
                }
            }
        }
        Ok(())
    }

    /// The dataset of eq. 6 for one task: for every sample τ in `samples` (the task's successful
    /// samples D_m) and every step t, the point o = x_t, u* = K_t x_t + k_t, P = C_t⁻¹ (the
    /// controller's `inv_covar` at t), with `controller` the task's local controller p_m.
    ///
    /// Points are ordered sample-major (point n·T + t). The policy observes the state (dO = dX).
    pub fn from_samples(
        samples: &[Trajectory],
        controller: &LinearGaussianController,
    ) -> Result<Self, PolicyError> {
        Self::from_samples_at(samples, controller, |t, _| t)
    }

    /// The data without the points at the ascending indices `drop` (`None` if none is left).
    pub fn without(&self, drop: &[usize]) -> Option<Self> {
        let (d_obs, du) = (self.d_obs, self.du);
        let mut skip = drop.iter().peekable();
        let mut kept = Self {
            d_obs,
            du,
            obs: Vec::new(),
            targets: Vec::new(),
            precision: Vec::new(),
        };
        for i in 0..self.len() {
            if skip.peek() == Some(&&i) {
                skip.next();
                continue;
            }
            kept.obs
                .extend_from_slice(&self.obs[i * d_obs..(i + 1) * d_obs]);
            kept.targets
                .extend_from_slice(&self.targets[i * du..(i + 1) * du]);
            kept.precision
                .extend_from_slice(&self.precision[i * du * du..(i + 1) * du * du]);
        }
        (!kept.is_empty()).then_some(kept)
    }

    /// Points near D_m that no rollout visited, labelled by the local controller's feedback: for
    /// each sample τ and each of `copies` copies, every state x_t displaced by δ ~ N(0, diag
    /// `std`²) (one draw per state and copy from `rng`) and labelled u* = K_t (x_t + δ) + k_t,
    /// P = C_t⁻¹. The linear-Gaussian controller defines its action at every state, and near its
    /// own samples that action is the feedback the optimiser fitted there; so these points show
    /// the policy the slope K_t of the teacher around its tube, which D_m alone (samples whose
    /// noise is small) cannot. They cost no environment step. Ordered copy-major, then as
    /// [`Self::from_samples`].
    pub fn perturbed(
        samples: &[Trajectory],
        controller: &LinearGaussianController,
        std: &[f64],
        copies: usize,
        rng: &mut crate::rng::Rng,
    ) -> Result<Self, PolicyError> {
        let dx = controller.shape.dx;
        if std.len() != dx {
            return Err(PolicyError::Dimension {
                what: "perturbation std (one per state dimension dX)",
                expected: dx,
                got: std.len(),
            });
        }
        if copies == 0 || samples.is_empty() {
            return Err(PolicyError::Empty {
                what: "perturbed copies",
            });
        }
        let mut moved = Vec::with_capacity(copies * samples.len());
        let mut delta = vec![0.0; dx];
        for _ in 0..copies {
            for s in samples {
                let mut m = s.clone();
                for x in m.xs.chunks_exact_mut(dx) {
                    rng.fill_normal(&mut delta);
                    for ((x, d), sd) in x.iter_mut().zip(&delta).zip(std) {
                        *x += d * sd;
                    }
                }
                moved.push(m);
            }
        }
        Self::from_samples(&moved, controller)
    }

    /// [`Self::from_samples`] with each state x_t labelled at the controller's step
    /// `step(t, x_t)` instead of t: u* = K_τ x_t + k_τ, P = C_τ⁻¹ with τ = step(t, x_t) (< T).
    pub fn from_samples_at(
        samples: &[Trajectory],
        controller: &LinearGaussianController,
        mut step: impl FnMut(usize, &[f64]) -> usize,
    ) -> Result<Self, PolicyError> {
        let shape = controller.shape;
        let (t_len, dx, du) = (shape.t, shape.dx, shape.du);
        if samples.is_empty() || t_len == 0 {
            return Err(PolicyError::Empty { what: "samples" });
        }
        check_dimensions(&[
            (
                "controller.gain length (T·dU·dX)",
                controller.gain.len(),
                t_len * du * dx,
            ),
            (
                "controller.bias length (T·dU)",
                controller.bias.len(),
                t_len * du,
            ),
            (
                "controller.inv_covar length (T·dU·dU)",
                controller.inv_covar.len(),
                t_len * du * du,
            ),
        ])?;
        check_finite("controller.gain", &controller.gain, du * dx)?;
        check_finite("controller.bias", &controller.bias, du)?;
        for s in samples {
            check_dimensions(&[
                ("sample horizon T", s.shape.t, t_len),
                ("sample state dimension dX", s.shape.dx, dx),
                ("sample xs length (T·dX)", s.xs.len(), t_len * dx),
            ])?;
        }
        let n = samples.len() * t_len;
        let mut obs = Vec::with_capacity(n * dx);
        let mut targets = vec![0.0; n * du];
        let mut precision = Vec::with_capacity(n * du * du);
        for (i, s) in samples.iter().enumerate() {
            for t in 0..t_len {
                let x = s.x(t);
                let point = i * t_len + t;
                if let Some(j) = x.iter().position(|v| !v.is_finite()) {
                    return Err(PolicyError::NonFinite {
                        array: "sample states xs",
                        point,
                        index: j,
                        value: x[j],
                    });
                }
                let tau = step(t, x).min(t_len - 1);
                obs.extend_from_slice(x);
                controller.action(tau, x, None, &mut targets[point * du..(point + 1) * du]);
                precision
                    .extend_from_slice(&controller.inv_covar[tau * du * du..(tau + 1) * du * du]);
            }
        }
        Self::new(dx, du, obs, targets, precision)
    }

    /// The points of several datasets in order (for training on all conditions at once).
    pub fn merged(parts: &[&TaskData]) -> Result<Self, PolicyError> {
        let first = parts.first().ok_or(PolicyError::Empty {
            what: "datasets to merge",
        })?;
        let mut out = (*first).clone();
        for p in &parts[1..] {
            if p.d_obs != out.d_obs {
                return Err(PolicyError::Dimension {
                    what: "merged dataset dO",
                    expected: out.d_obs,
                    got: p.d_obs,
                });
            }
            if p.du != out.du {
                return Err(PolicyError::Dimension {
                    what: "merged dataset dU",
                    expected: out.du,
                    got: p.du,
                });
            }
            out.obs.extend_from_slice(&p.obs);
            out.targets.extend_from_slice(&p.targets);
            out.precision.extend_from_slice(&p.precision);
        }
        Ok(out)
    }

    /// Clips every target u* to ±`limit` per action dimension (the actuator's torque limits).
    ///
    /// The local controller commands actions beyond the limits where the torque saturates; the
    /// plant cannot tell them from the limit itself, so imitating the clipped action loses
    /// nothing and removes targets that contradict each other only outside the actuator's
    /// range (on the pendulum it cuts the imitation loss about tenfold).
    pub fn clip_targets(&mut self, limit: &[f64]) -> Result<(), PolicyError> {
        if limit.len() != self.du {
            return Err(PolicyError::Dimension {
                what: "target clip limits (dU)",
                expected: self.du,
                got: limit.len(),
            });
        }
        for row in self.targets.chunks_mut(self.du) {
            for (u, l) in row.iter_mut().zip(limit) {
                *u = u.clamp(-l.abs(), l.abs());
            }
        }
        Ok(())
    }

    /// Number of points N.
    pub fn len(&self) -> usize {
        self.obs.len().checked_div(self.d_obs).unwrap_or(0)
    }

    /// Always false for a constructed dataset (N ≥ 1); present for clippy's `len` convention.
    pub fn is_empty(&self) -> bool {
        self.obs.is_empty()
    }

    /// The policy variance of docs/design.md §6: 1 / mean over the points of P_kk, per action dimension
    /// (the reciprocal of the diagonal of the mean precision, as the GPS reference code does).
    pub fn policy_variance(&self) -> Vec<f64> {
        let du = self.du;
        let mut mean = vec![0.0; du];
        for p in self.precision.chunks_exact((du * du).max(1)) {
            for (k, m) in mean.iter_mut().enumerate() {
                *m += p[k * du + k];
            }
        }
        let n = self.len() as f64;
        mean.iter().map(|m| n / m).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shape::Shape;

    #[test]
    fn from_samples_builds_targets_and_precisions() {
        let shape = Shape::new(2, 2, 1);
        let mut c = LinearGaussianController::zero(shape, 0.5);
        c.gain = vec![1.0, 2.0, -1.0, 0.0];
        c.bias = vec![0.5, 1.0];
        let traj = Trajectory {
            shape,
            xs: vec![1.0, 1.0, 3.0, 4.0],
            us: vec![0.0, 0.0],
            costs: vec![0.0, 0.0],
        };
        let d = TaskData::from_samples(&[traj.clone(), traj], &c).unwrap();
        assert_eq!(d.len(), 4);
        assert_eq!(d.targets, vec![3.5, -2.0, 3.5, -2.0]);
        assert_eq!(d.precision, vec![2.0; 4]);
        assert_eq!(d.policy_variance(), vec![0.5]);
    }

    #[test]
    fn non_finite_and_bad_precision_are_named() {
        let e = TaskData::new(1, 1, vec![0.0, f64::NAN], vec![0.0, 0.0], vec![1.0, 1.0]);
        assert!(matches!(
            e,
            Err(PolicyError::NonFinite {
                array: "obs",
                point: 1,
                ..
            })
        ));
        let e = TaskData::new(1, 1, vec![0.0, 1.0], vec![0.0, 0.0], vec![1.0, 0.0]);
        assert!(matches!(
            e,
            Err(PolicyError::NonPositivePrecision { point: 1, .. })
        ));
    }
}
