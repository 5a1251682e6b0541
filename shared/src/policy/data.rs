//! The training points of one task: observations o, target actions u* and target precisions P.

use crate::local::controller::LinearGaussianController;
use crate::local::trajectory::Trajectory;
use crate::policy::error::{PolicyError, check_dimensions, check_finite};

/// D_m's tube copies (`[pipeline] tube_copies`, `tube_scale`; [`TaskData::for_task`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Tube {
    /// Displaced copies of each successful sample (0: none, the paper's D_m).
    pub copies: usize,
    /// Multiplier of the samples' own deviation from their mean.
    pub scale: f64,
}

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
        let mut delta = vec![0.0; dx];
        Self::displaced(samples, controller, copies, |_, x| {
            rng.fill_normal(&mut delta);
            for ((x, d), sd) in x.iter_mut().zip(&delta).zip(std) {
                *x += d * sd;
            }
        })
    }

    /// [`Self::from_samples`] of `copies` copies of `samples` (copy-major), each state x_t of
    /// each copy moved in place by `displace(t, x_t)`, in that order (copy, sample, step).
    fn displaced(
        samples: &[Trajectory],
        controller: &LinearGaussianController,
        copies: usize,
        mut displace: impl FnMut(usize, &mut [f64]),
    ) -> Result<Self, PolicyError> {
        let dx = controller.shape.dx;
        let mut moved = Vec::with_capacity(copies * samples.len());
        for _ in 0..copies {
            for s in samples {
                let mut m = s.clone();
                for (t, x) in m.xs.chunks_exact_mut(dx).enumerate() {
                    displace(t, x);
                }
                moved.push(m);
            }
        }
        Self::from_samples(&moved, controller)
    }

    /// Points across D_m's tube, labelled by the local controller's feedback: for each of
    /// `copies` copies and each sample τ, every state x_t displaced by
    /// δ = `scale` · (x_t^(a) − x̄_t), the deviation of a sample a drawn from `rng` (one draw per
    /// state and copy) from the samples' mean x̄_t at t, and labelled u* = K_t (x_t + δ) + k_t,
    /// P = C_t⁻¹. So δ has the samples' own covariance at t times `scale`²: it moves along the
    /// directions the task's rollouts spread in (on the peg, joint angles and end-effector
    /// points together, as the kinematics tie them), which a per-dimension draw cannot. In
    /// expectation the squared error of these points is D_m's plus the mismatch between the
    /// policy's input slope and K_t over that covariance, the first-order Jacobian match of
    /// the teacher's feedback. They cost no environment step. Ordered copy-major, then as
    /// [`Self::from_samples`]. Needs at least two samples.
    pub fn tube_displaced(
        samples: &[Trajectory],
        controller: &LinearGaussianController,
        scale: f64,
        copies: usize,
        rng: &mut crate::rng::Rng,
    ) -> Result<Self, PolicyError> {
        let (t_len, dx) = (controller.shape.t, controller.shape.dx);
        if copies == 0 || samples.len() < 2 {
            return Err(PolicyError::Empty {
                what: "tube copies (at least one copy of at least two samples)",
            });
        }
        for s in samples {
            check_dimensions(&[("sample xs length (T·dX)", s.xs.len(), t_len * dx)])?;
        }
        let mut mean = vec![0.0; t_len * dx];
        for s in samples {
            for (m, x) in mean.iter_mut().zip(&s.xs) {
                *m += x;
            }
        }
        let inv = 1.0 / samples.len() as f64;
        for m in &mut mean {
            *m *= inv;
        }
        Self::displaced(samples, controller, copies, |t, x| {
            let a = &samples[rng.below(samples.len())].xs[t * dx..(t + 1) * dx];
            let centre = &mean[t * dx..(t + 1) * dx];
            for ((x, a), c) in x.iter_mut().zip(a).zip(centre) {
                *x += scale * (a - c);
            }
        })
    }

    /// D_m of eq. 6 for one task as the S-step trains on it: [`Self::from_samples`] of the
    /// task's successful `samples`, then, with `tube.copies` > 0 and at least two samples,
    /// [`Self::tube_displaced`] copies of them appended (drawn from a stream seeded by the run
    /// seed and the task), every target clipped to ±`limits`.
    pub fn for_task(
        samples: &[Trajectory],
        controller: &LinearGaussianController,
        limits: &[f64],
        tube: Tube,
        run_seed: u64,
        task: u64,
    ) -> Result<Self, PolicyError> {
        let mut data = Self::from_samples(samples, controller)?;
        if tube.copies > 0 && samples.len() >= 2 {
            let mut rng = crate::rng::Rng::new(crate::rng::mix_seed(
                run_seed ^ 0x5455_4245_434f_5059, // "TUBECOPY"
                &[task],
                0x9E37_79B9_7F4A_7C15,
            ));
            let extra =
                Self::tube_displaced(samples, controller, tube.scale, tube.copies, &mut rng)?;
            data = Self::merged(&[&data, &extra])?;
        }
        data.clip_targets(limits)?;
        Ok(data)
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

    /// Three samples of a 2-state, 1-action, 2-step task and a controller u = K_t x + k_t.
    fn three_samples() -> (Vec<Trajectory>, LinearGaussianController) {
        let shape = Shape::new(2, 2, 1);
        let mut c = LinearGaussianController::zero(shape, 0.5);
        c.gain = vec![1.0, 2.0, -1.0, 3.0];
        c.bias = vec![0.5, 1.0];
        let sample = |xs: [f64; 4]| Trajectory {
            shape,
            xs: xs.to_vec(),
            us: vec![0.0, 0.0],
            costs: vec![0.0, 0.0],
        };
        let samples = vec![
            sample([1.0, 1.0, 3.0, 4.0]),
            sample([2.0, 0.0, 3.5, 4.5]),
            sample([0.0, 2.0, 2.5, 2.5]),
        ];
        (samples, c)
    }

    #[test]
    fn tube_copies_move_along_the_samples_own_deviations_and_keep_the_feedback() {
        let (samples, c) = three_samples();
        // Means at t = 0: (1, 1); at t = 1: (3, 11/3).
        let mean = [[1.0, 1.0], [3.0, 11.0 / 3.0]];
        let scale = 1.5;
        let mut rng = crate::rng::Rng::new(7);
        let copies = 40;
        let d = TaskData::tube_displaced(&samples, &c, scale, copies, &mut rng).unwrap();
        assert_eq!(d.len(), copies * samples.len() * 2);
        let mut drawn = [[0usize; 3]; 2];
        for (point, (x, u)) in d.obs.chunks_exact(2).zip(&d.targets).enumerate() {
            let t = point % 2;
            let own = &samples[(point / 2) % 3].xs[t * 2..t * 2 + 2];
            let delta = [x[0] - own[0], x[1] - own[1]];
            // δ is scale × (x_a − x̄_t) for one of the samples a.
            let a = (0..3)
                .find(|&a| {
                    let xa = &samples[a].xs[t * 2..t * 2 + 2];
                    (0..2).all(|k| (delta[k] - scale * (xa[k] - mean[t][k])).abs() < 1e-12)
                })
                .unwrap_or_else(|| panic!("point {point}: δ {delta:?} is no sample's deviation"));
            drawn[t][a] += 1;
            // The label is the controller's action at the displaced state.
            let want = c.gain[t * 2] * x[0] + c.gain[t * 2 + 1] * x[1] + c.bias[t];
            assert!((u - want).abs() < 1e-12, "point {point}: {u} vs {want}");
            assert_eq!(d.precision[point], 2.0);
        }
        // Every sample's deviation is drawn at both steps.
        assert!(drawn.iter().flatten().all(|&n| n > 10), "{drawn:?}");
        // Scale 0 gives D_m itself, copy after copy.
        let zero = TaskData::tube_displaced(&samples, &c, 0.0, 2, &mut rng).unwrap();
        let plain = TaskData::from_samples(&samples, &c).unwrap();
        assert_eq!(zero, TaskData::merged(&[&plain, &plain]).unwrap());
        // One sample has no tube; no copies is refused.
        assert!(TaskData::tube_displaced(&samples[..1], &c, 1.0, 1, &mut rng).is_err());
        assert!(TaskData::tube_displaced(&samples, &c, 1.0, 0, &mut rng).is_err());
    }

    #[test]
    fn a_tasks_points_are_d_m_then_its_tube_copies_all_clipped_and_seeded_by_run_and_task() {
        let (samples, c) = three_samples();
        let none = Tube::default();
        let tube = Tube {
            copies: 2,
            scale: 1.0,
        };
        let mut plain = TaskData::from_samples(&samples, &c).unwrap();
        plain.clip_targets(&[6.0]).unwrap();
        assert_eq!(
            TaskData::for_task(&samples, &c, &[6.0], none, 1, 0).unwrap(),
            plain
        );
        let d = TaskData::for_task(&samples, &c, &[6.0], tube, 1, 0).unwrap();
        assert_eq!(d.len(), 3 * plain.len());
        assert_eq!(d.obs[..plain.obs.len()], plain.obs[..]);
        assert!(d.targets.iter().all(|u| u.abs() <= 6.0));
        assert!(
            d.targets.iter().any(|u| u.abs() == 6.0),
            "some label is clipped"
        );
        assert_eq!(
            d,
            TaskData::for_task(&samples, &c, &[6.0], tube, 1, 0).unwrap()
        );
        assert_ne!(
            d,
            TaskData::for_task(&samples, &c, &[6.0], tube, 2, 0).unwrap()
        );
        assert_ne!(
            d,
            TaskData::for_task(&samples, &c, &[6.0], tube, 1, 1).unwrap()
        );
        // A task with one successful sample has no tube: D_m alone.
        assert_eq!(
            TaskData::for_task(&samples[..1], &c, &[6.0], tube, 1, 0)
                .unwrap()
                .len(),
            2
        );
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
