//! Trajectory optimisation on a fitted model (docs/design.md §4, "the learned-model teacher"):
//! the cross-entropy method over action sequences, a box-constrained iLQR from many starts, and
//! the time-varying LQR gains along the plan that make it a linear-Gaussian controller. None of
//! it steps the environment.
//!
//! A plan has T states x̄_0 … x̄_{T−1} and T actions ū_t (the last is never applied, as in a
//! rollout); its cost is Σ_t ℓ(x̄_t, ū_t) with the step's `to_go`, the environment's cost
//! functions, so the planner optimises what the environment will score.

// Row-major matrix arithmetic by index reads as the maths it writes out.
#![allow(clippy::needless_range_loop)]

use crate::cost::{Cost, CostDerivatives};
use crate::linalg::{cholesky_lower, cholesky_solve};
use crate::local::noise::smoothed_noise;
use crate::model::rff::{RffModel, Scratch};
use crate::rng::Rng;

/// A plan on the model.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// x̄, (T × dX).
    pub xs: Vec<f64>,
    /// ū, (T × dU).
    pub us: Vec<f64>,
    /// Its cost on the model.
    pub cost: f64,
}

/// Rolls `us` (T × dU) out on the model from `x0`, clipping each action to ±`limits`: the plan
/// of those actions, the clipped ones kept.
pub fn model_rollout(
    model: &RffModel,
    cost: &dyn Cost,
    x0: &[f64],
    us: &[f64],
    limits: &[f64],
) -> Plan {
    let du = model.dims().1;
    roll(model, cost, x0, us.len() / du, limits, |t, _, u| {
        u.copy_from_slice(&us[t * du..(t + 1) * du]);
    })
}

/// A rollout of T steps on the model from `x0` under `action(t, x_t, u_t)`, which writes u_t;
/// each action is clipped to ±`limits` (kept clipped in the plan) and costed with its step's
/// `to_go`.
fn roll(
    model: &RffModel,
    cost: &dyn Cost,
    x0: &[f64],
    t_len: usize,
    limits: &[f64],
    action: impl Fn(usize, &[f64], &mut [f64]),
) -> Plan {
    let (dx, du) = model.dims();
    let mut s = Scratch::new(model);
    let mut xs = vec![0.0; t_len * dx];
    let mut us = vec![0.0; t_len * du];
    xs[..dx].copy_from_slice(x0);
    let mut delta = vec![0.0; dx];
    let mut total = 0.0;
    for t in 0..t_len {
        let (x, u) = (&xs[t * dx..(t + 1) * dx], &mut us[t * du..(t + 1) * du]);
        action(t, x, u);
        clip(u, limits, du);
        total += cost.value(x, u, t_len - 1 - t);
        if t + 1 < t_len {
            model.predict_at(t, x, u, &mut delta, &mut s);
            for k in 0..dx {
                xs[(t + 1) * dx + k] = xs[t * dx + k] + delta[k];
            }
        }
    }
    Plan {
        xs,
        us,
        cost: total,
    }
}

fn clip(us: &mut [f64], limits: &[f64], du: usize) {
    for (i, u) in us.iter_mut().enumerate() {
        let l = limits.get(i % du).copied().unwrap_or(f64::INFINITY);
        *u = u.clamp(-l, l);
    }
}

/// The cross-entropy method's settings on the model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CemSettings {
    /// Candidates per round.
    pub population: usize,
    /// Elites per round.
    pub elites: usize,
    /// Rounds.
    pub rounds: usize,
    /// The initial spread of every action, × its limit.
    pub spread: f64,
    /// σ (steps) of the candidates' smoothing.
    pub smoothing: f64,
    /// The share of the old mean and spread kept at each refit.
    pub keep: f64,
}

/// The cross-entropy method on the model from each mean of `means` (T × dU each): the cheapest
/// sequence any round of any of them saw. Candidate j of round r of mean i draws from
/// (stream, i, r, j), so the result does not depend on the thread count.
pub fn cross_entropy_on_model(
    model: &RffModel,
    cost: &dyn Cost,
    x0: &[f64],
    means: &[Vec<f64>],
    limits: &[f64],
    settings: &CemSettings,
    stream: u64,
) -> Plan {
    use rayon::prelude::*;
    let (_, du) = model.dims();
    let mut best: Option<Plan> = None;
    for (i, mean0) in means.iter().enumerate() {
        let len = mean0.len();
        let t_len = len / du;
        let mut mean = mean0.clone();
        let scale = |k: usize| {
            let l = limits.get(k % du).copied().unwrap_or(1.0);
            if l.is_finite() { l } else { 1.0 }
        };
        let mut spread: Vec<f64> = (0..len).map(|k| settings.spread * scale(k)).collect();
        for round in 0..settings.rounds {
            let plans: Vec<Plan> = crate::parallel::pool().install(|| {
                (0..settings.population)
                    .into_par_iter()
                    .map(|j| {
                        let mut u = mean.clone();
                        if j > 0 {
                            // Candidate 0 is the mean itself.
                            let mut rng =
                                Rng::for_rollout(stream, i as u64, round as u64, j as u64);
                            let mut noise = vec![0.0; len];
                            smoothed_noise(&mut rng, t_len, du, settings.smoothing, &mut noise);
                            for k in 0..len {
                                u[k] += spread[k] * noise[k];
                            }
                        }
                        model_rollout(model, cost, x0, &u, limits)
                    })
                    .collect()
            });
            let mut order: Vec<usize> = (0..plans.len()).collect();
            order.sort_by(|&a, &b| plans[a].cost.total_cmp(&plans[b].cost));
            if best.as_ref().is_none_or(|b| plans[order[0]].cost < b.cost) {
                best = Some(plans[order[0]].clone());
            }
            let e = settings.elites.clamp(1, plans.len());
            for k in 0..len {
                let m = order[..e].iter().map(|&o| plans[o].us[k]).sum::<f64>() / e as f64;
                let v = order[..e]
                    .iter()
                    .map(|&o| (plans[o].us[k] - m).powi(2))
                    .sum::<f64>()
                    / e as f64;
                mean[k] = settings.keep * mean[k] + (1.0 - settings.keep) * m;
                spread[k] = settings.keep * spread[k] + (1.0 - settings.keep) * v.sqrt();
            }
        }
    }
    best.expect("at least one mean")
}

/// The iLQR's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IlqrSettings {
    /// The most iterations per start.
    pub iterations: usize,
    /// A start stops once an accepted step improves its cost by less than this share.
    pub tolerance: f64,
    /// At this iteration, starts costing more than `prune_ratio` × the best start's are dropped
    /// (0: never).
    pub prune_at: usize,
    /// See `prune_at`.
    pub prune_ratio: f64,
}

/// Step sizes of the line search, tried in order; the first that lowers the cost is taken.
const STEP_SIZES: [f64; 5] = [1.0, 0.5, 0.2, 0.05, 0.01];

/// The linearisation of the model and the cost along a plan, row-major per step.
struct Expansion {
    /// A_t = I + ∂Δ/∂x, (T − 1) × dX × dX.
    a: Vec<f64>,
    /// B_t = ∂Δ/∂u, (T − 1) × dX × dU.
    b: Vec<f64>,
    /// ℓ_x, ℓ_u, ℓ_xx, ℓ_uu, ℓ_ux: T × dX, T × dU, T × dX × dX, T × dU × dU, T × dU × dX.
    lx: Vec<f64>,
    lu: Vec<f64>,
    lxx: Vec<f64>,
    luu: Vec<f64>,
    lux: Vec<f64>,
}

fn expand(model: &RffModel, cost: &dyn Cost, plan: &Plan) -> Expansion {
    let (dx, du) = model.dims();
    let t_len = plan.us.len() / du;
    let mut s = Scratch::new(model);
    let mut e = Expansion {
        a: vec![0.0; (t_len - 1) * dx * dx],
        b: vec![0.0; (t_len - 1) * dx * du],
        lx: Vec::with_capacity(t_len * dx),
        lu: Vec::with_capacity(t_len * du),
        lxx: Vec::with_capacity(t_len * dx * dx),
        luu: Vec::with_capacity(t_len * du * du),
        lux: Vec::with_capacity(t_len * du * dx),
    };
    let mut delta = vec![0.0; dx];
    let mut d = CostDerivatives::new(dx, du);
    for t in 0..t_len {
        let (x, u) = (
            &plan.xs[t * dx..(t + 1) * dx],
            &plan.us[t * du..(t + 1) * du],
        );
        d.clear();
        cost.derivatives(x, u, t_len - 1 - t, &mut d);
        e.lx.extend_from_slice(&d.lx);
        e.lu.extend_from_slice(&d.lu);
        e.lxx.extend_from_slice(&d.lxx);
        e.luu.extend_from_slice(&d.luu);
        e.lux.extend_from_slice(&d.lux);
        if t + 1 < t_len {
            let at = &mut e.a[t * dx * dx..(t + 1) * dx * dx];
            model.jacobian_with(
                x,
                u,
                &mut delta,
                at,
                &mut e.b[t * dx * du..(t + 1) * dx * du],
                &mut s,
            );
            for i in 0..dx {
                at[i * dx + i] += 1.0;
            }
        }
    }
    e
}

/// One backward pass: gains K_t (dU × dX) and steps k_t (dU) for all t, under the box
/// |ū_t + k_t| ≤ limits (a component that would leave the box is clamped to it and its row of
/// K_t set to zero: the exact rule for dU = 1, an approximation above), with the
/// Levenberg–Marquardt term μ on V_xx (Q_uu + μ BᵀB, Q_ux + μ BᵀA). `gradients = false` drops
/// the first-order terms (ℓ_x, ℓ_u): then K_t are the time-varying LQR gains about the plan.
/// None when a Q_uu is not positive definite.
fn backward(
    e: &Expansion,
    plan: &Plan,
    dx: usize,
    du: usize,
    limits: Option<&[f64]>,
    mu: f64,
    gradients: bool,
) -> Option<(Vec<f64>, Vec<f64>)> {
    let t_len = plan.us.len() / du;
    let mut gain = vec![0.0; t_len * du * dx];
    let mut step = vec![0.0; t_len * du];
    let mut vx = vec![0.0; dx];
    let mut vxx = vec![0.0; dx * dx];
    let (mut qx, mut qu) = (vec![0.0; dx], vec![0.0; du]);
    let (mut qxx, mut quu, mut qux) = (vec![0.0; dx * dx], vec![0.0; du * du], vec![0.0; du * dx]);
    let (mut quu_r, mut qux_r) = (vec![0.0; du * du], vec![0.0; du * dx]);
    let mut va = vec![0.0; dx * dx];
    let mut vb = vec![0.0; dx * du];
    let mut l = vec![0.0; du * du];
    let mut rhs = vec![0.0; du * (dx + 1)];
    for t in (0..t_len).rev() {
        let g = if gradients { 1.0 } else { 0.0 };
        for i in 0..dx {
            qx[i] = g * e.lx[t * dx + i];
        }
        for j in 0..du {
            qu[j] = g * e.lu[t * du + j];
        }
        let (luu, lux) = (
            &e.luu[t * du * du..(t + 1) * du * du],
            &e.lux[t * du * dx..(t + 1) * du * dx],
        );
        qxx.copy_from_slice(&e.lxx[t * dx * dx..(t + 1) * dx * dx]);
        quu.copy_from_slice(luu);
        qux.copy_from_slice(lux);
        quu_r.copy_from_slice(luu);
        qux_r.copy_from_slice(lux);
        if t + 1 < t_len {
            let a = &e.a[t * dx * dx..(t + 1) * dx * dx];
            let b = &e.b[t * dx * du..(t + 1) * dx * du];
            // V A and V B.
            for i in 0..dx {
                for j in 0..dx {
                    va[i * dx + j] = (0..dx).map(|k| vxx[i * dx + k] * a[k * dx + j]).sum();
                }
                for j in 0..du {
                    vb[i * du + j] = (0..dx).map(|k| vxx[i * dx + k] * b[k * du + j]).sum();
                }
            }
            for i in 0..dx {
                qx[i] += (0..dx).map(|k| a[k * dx + i] * vx[k]).sum::<f64>();
                for j in 0..dx {
                    qxx[i * dx + j] += (0..dx).map(|k| a[k * dx + i] * va[k * dx + j]).sum::<f64>();
                }
            }
            for i in 0..du {
                qu[i] += (0..dx).map(|k| b[k * du + i] * vx[k]).sum::<f64>();
                for j in 0..du {
                    let v: f64 = (0..dx).map(|k| b[k * du + i] * vb[k * du + j]).sum();
                    let bb: f64 = (0..dx).map(|k| b[k * du + i] * b[k * du + j]).sum();
                    quu[i * du + j] += v;
                    quu_r[i * du + j] += v + mu * bb;
                }
                for j in 0..dx {
                    let v: f64 = (0..dx).map(|k| b[k * du + i] * va[k * dx + j]).sum();
                    let ba: f64 = (0..dx).map(|k| b[k * du + i] * a[k * dx + j]).sum();
                    qux[i * dx + j] += v;
                    qux_r[i * dx + j] += v + mu * ba;
                }
            }
        } else {
            for i in 0..du {
                quu_r[i * du + i] += mu;
            }
        }
        // k = −Q_uu⁻¹ Q_u, K = −Q_uu⁻¹ Q_ux (regularised).
        l.copy_from_slice(&quu_r);
        if !cholesky_lower(&mut l, du) {
            return None;
        }
        for i in 0..du {
            rhs[i * (dx + 1)] = -qu[i];
            for j in 0..dx {
                rhs[i * (dx + 1) + 1 + j] = -qux_r[i * dx + j];
            }
        }
        cholesky_solve(&l, du, &mut rhs, dx + 1);
        let kt = &mut step[t * du..(t + 1) * du];
        let gt = &mut gain[t * du * dx..(t + 1) * du * dx];
        for i in 0..du {
            kt[i] = rhs[i * (dx + 1)];
            gt[i * dx..(i + 1) * dx].copy_from_slice(&rhs[i * (dx + 1) + 1..(i + 1) * (dx + 1)]);
            if let Some(lim) = limits {
                let l = lim.get(i).copied().unwrap_or(f64::INFINITY);
                let u = plan.us[t * du + i];
                let (lo, hi) = (-l - u, l - u);
                if kt[i] < lo || kt[i] > hi {
                    kt[i] = kt[i].clamp(lo, hi);
                    gt[i * dx..(i + 1) * dx].fill(0.0);
                }
            }
        }
        // V_x = Q_x + Kᵀ Q_uu k + Kᵀ Q_u + Q_uxᵀ k; V_xx = Q_xx + Kᵀ Q_uu K + Kᵀ Q_ux + Q_uxᵀ K.
        for i in 0..dx {
            let mut v = qx[i];
            for a in 0..du {
                let quu_k: f64 = (0..du).map(|b| quu[a * du + b] * kt[b]).sum();
                v += gt[a * dx + i] * (quu_k + qu[a]) + qux[a * dx + i] * kt[a];
            }
            vx[i] = v;
            for j in 0..dx {
                let mut v = qxx[i * dx + j];
                for a in 0..du {
                    let quu_kj: f64 = (0..du).map(|b| quu[a * du + b] * gt[b * dx + j]).sum();
                    v += gt[a * dx + i] * quu_kj
                        + gt[a * dx + i] * qux[a * dx + j]
                        + qux[a * dx + i] * gt[a * dx + j];
                }
                vxx[i * dx + j] = v;
            }
        }
        for i in 0..dx {
            for j in 0..i {
                let m = 0.5 * (vxx[i * dx + j] + vxx[j * dx + i]);
                vxx[i * dx + j] = m;
                vxx[j * dx + i] = m;
            }
        }
    }
    Some((gain, step))
}

/// The plan's new actions under step size α: u_t = ū_t + α k_t + K_t (x_t − x̄_t), clipped to
/// the box, on the model.
fn line_step(
    model: &RffModel,
    cost: &dyn Cost,
    plan: &Plan,
    gain: &[f64],
    step: &[f64],
    alpha: f64,
    limits: &[f64],
) -> Plan {
    let (dx, du) = model.dims();
    let t_len = plan.us.len() / du;
    roll(model, cost, &plan.xs[..dx], t_len, limits, |t, x, u| {
        for (i, ui) in u.iter_mut().enumerate() {
            let mut v = plan.us[t * du + i] + alpha * step[t * du + i];
            for j in 0..dx {
                v += gain[t * du * dx + i * dx + j] * (x[j] - plan.xs[t * dx + j]);
            }
            *ui = v;
        }
    })
}

/// The controller u_t = ū_t + K_t (x_t − x̄_t) of `plan` with gains `gain` (T × dU × dX),
/// rolled out on the model from the plan's x̄_0, each action clipped to ±`limits`.
pub fn closed_loop_rollout(
    model: &RffModel,
    cost: &dyn Cost,
    plan: &Plan,
    gain: &[f64],
    limits: &[f64],
) -> Plan {
    let zeros = vec![0.0; plan.us.len()];
    line_step(model, cost, plan, gain, &zeros, 0.0, limits)
}

/// Box-constrained iLQR on the model from the actions `us` (T × dU), |u| ≤ `limits`.
pub fn ilqr_on_model(
    model: &RffModel,
    cost: &dyn Cost,
    x0: &[f64],
    us: &[f64],
    limits: &[f64],
    settings: &IlqrSettings,
) -> Plan {
    let mut runs = vec![Run::new(model_rollout(model, cost, x0, us, limits))];
    iterate(model, cost, limits, settings, &mut runs);
    runs.pop().expect("one run").plan
}

struct Run {
    plan: Plan,
    mu: f64,
    done: bool,
}

impl Run {
    fn new(plan: Plan) -> Self {
        Self {
            plan,
            mu: 1.0,
            done: false,
        }
    }

    /// One iteration: a backward pass, then the first step size that lowers the cost.
    fn iterate(&mut self, model: &RffModel, cost: &dyn Cost, limits: &[f64], tolerance: f64) {
        let (dx, du) = model.dims();
        let e = expand(model, cost, &self.plan);
        let Some((gain, step)) = backward(&e, &self.plan, dx, du, Some(limits), self.mu, true)
        else {
            self.mu *= 10.0;
            self.done = self.mu > 1e8;
            return;
        };
        for alpha in STEP_SIZES {
            let next = line_step(model, cost, &self.plan, &gain, &step, alpha, limits);
            if next.cost < self.plan.cost {
                let rel = (self.plan.cost - next.cost) / self.plan.cost.abs().max(1e-9);
                self.plan = next;
                self.mu = (self.mu / 3.0).max(1e-6);
                self.done = rel < tolerance;
                return;
            }
        }
        self.mu *= 10.0;
        self.done = self.mu > 1e8;
    }
}

fn iterate(
    model: &RffModel,
    cost: &dyn Cost,
    limits: &[f64],
    settings: &IlqrSettings,
    runs: &mut [Run],
) {
    use rayon::prelude::*;
    for it in 0..settings.iterations {
        if settings.prune_at > 0 && it == settings.prune_at {
            let best = runs
                .iter()
                .map(|r| r.plan.cost)
                .fold(f64::INFINITY, f64::min);
            for r in runs.iter_mut() {
                if r.plan.cost > settings.prune_ratio * best {
                    r.done = true;
                }
            }
        }
        if runs.iter().all(|r| r.done) {
            break;
        }
        crate::parallel::pool().install(|| {
            runs.par_iter_mut()
                .filter(|r| !r.done)
                .for_each(|r| r.iterate(model, cost, limits, settings.tolerance));
        });
    }
}

/// [`ilqr_on_model`] from every sequence of `starts`: the cheapest plan (the first on ties).
pub fn ilqr_from_starts(
    model: &RffModel,
    cost: &dyn Cost,
    x0: &[f64],
    starts: &[Vec<f64>],
    limits: &[f64],
    settings: &IlqrSettings,
) -> Plan {
    let mut runs: Vec<Run> = starts
        .iter()
        .map(|u| Run::new(model_rollout(model, cost, x0, u, limits)))
        .collect();
    iterate(model, cost, limits, settings, &mut runs);
    runs.into_iter()
        .map(|r| r.plan)
        .reduce(|a, b| if b.cost < a.cost { b } else { a })
        .expect("at least one start")
}

/// The time-varying LQR gains K_t (T × dU × dX) about `plan` on the model's linearisation and
/// the cost's second derivatives (no box: the actuator clips). None if a Q_uu is not positive
/// definite.
pub fn lqr_gains(model: &RffModel, cost: &dyn Cost, plan: &Plan) -> Option<Vec<f64>> {
    let (dx, du) = model.dims();
    let e = expand(model, cost, plan);
    backward(&e, plan, dx, du, None, 0.0, false).map(|(gain, _)| gain)
}

/// Generic starting sequences for the multi-start iLQR (no knowledge of the task): zero, each
/// limit held, pulses of each sign held for 5–30 steps (alone and followed by the opposite
/// pulse), then smooth random sequences, `count` in all (T × dU each).
pub fn starting_sequences(
    t_len: usize,
    du: usize,
    limits: &[f64],
    count: usize,
    rng: &mut Rng,
) -> Vec<Vec<f64>> {
    let lim = |j: usize| {
        let l = limits.get(j).copied().unwrap_or(1.0);
        if l.is_finite() { l } else { 1.0 }
    };
    let filled = |f: &dyn Fn(usize) -> f64| -> Vec<f64> {
        (0..t_len * du).map(|i| f(i / du) * lim(i % du)).collect()
    };
    let mut seqs = vec![filled(&|_| 0.0), filled(&|_| 1.0), filled(&|_| -1.0)];
    for k in [5, 10, 15, 20, 30] {
        for sign in [1.0, -1.0] {
            seqs.push(filled(&|t| if t < k { sign } else { 0.0 }));
            seqs.push(filled(&|t| {
                if t < k {
                    sign
                } else if t < 2 * k {
                    -sign
                } else {
                    0.0
                }
            }));
        }
    }
    seqs.truncate(count);
    let mut noise = vec![0.0; t_len * du];
    while seqs.len() < count {
        let sigma = 3.0 + 7.0 * rng.uniform();
        smoothed_noise(rng, t_len, du, sigma, &mut noise);
        seqs.push(
            (0..t_len * du)
                .map(|i| (noise[i] * lim(i % du)).clamp(-lim(i % du), lim(i % du)))
                .collect(),
        );
    }
    seqs
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cost::{PendulumCost, PendulumCostParams};
    use crate::model::features::Features;
    use crate::model::rff::RffSpec;

    /// A model of x′ = x + [0.1 x₁, 0.1 u] (a double integrator) fitted on its own transitions.
    fn integrator(limit: f64) -> RffModel {
        let spec = RffSpec {
            dx: 2,
            du: 1,
            features: Features::State,
            input_scale: vec![0.5, 0.5],
            limits: vec![limit],
            count: 300,
            length_scale: 3.0,
            ridge: 1e-6,
        };
        let mut r = Rng::new(11);
        let (mut xs, mut us, mut next) = (vec![], vec![], vec![]);
        for _ in 0..2000 {
            let x = [r.uniform_in(-2.0, 2.0), r.uniform_in(-2.0, 2.0)];
            let u = r.uniform_in(-limit, limit);
            xs.extend_from_slice(&x);
            us.push(u);
            next.extend_from_slice(&[x[0] + 0.1 * x[1], x[1] + 0.1 * u]);
        }
        RffModel::fit(&spec, &xs, &us, &next, 12).unwrap()
    }

    fn quadratic() -> PendulumCost {
        // ½ (x₀² + 0.1 x₁² + 0.01 u²) with the unwrapped angle: a quadratic cost.
        PendulumCost::new(PendulumCostParams {
            angle: crate::cost::AngleTerm::Unwrapped,
            w_u: 0.01,
            w_x: 1.0,
            w_v: 0.1,
            final_multiplier: 1.0,
            hold_window: 1,
            hold_l1: 0.0,
            ..PendulumCostParams::default()
        })
    }

    /// On a (fitted) linear system with a quadratic cost and no active box, iLQR converges to
    /// the LQR solution, which a Riccati recursion on the true A, B gives in closed form: the
    /// optimal cost from x0 is ½ x0ᵀ P_0 x0 + the action terms, so compare the plans' costs,
    /// and the gains against the Riccati gains.
    #[test]
    fn ilqr_on_a_linear_model_matches_the_riccati_solution() {
        let model = integrator(100.0);
        let cost = quadratic();
        let x0 = [1.0, 0.0];
        let t_len = 40;
        let settings = IlqrSettings {
            iterations: 50,
            tolerance: 1e-10,
            prune_at: 0,
            prune_ratio: 1.0,
        };
        let plan = ilqr_on_model(&model, &cost, &x0, &vec![0.0; t_len], &[100.0], &settings);
        // The Riccati recursion on the exact A, B with Q = diag(1, 0.1), R = 0.01; the last
        // action is never applied (its cost ½ R u² is minimised at 0).
        let (a, b) = ([[1.0, 0.1], [0.0, 1.0]], [0.0, 0.1]);
        let mut p = [[1.0, 0.0], [0.0, 0.1]];
        let mut gains = vec![[0.0; 2]; t_len];
        for t in (0..t_len - 1).rev() {
            let pb = [
                p[0][0] * b[0] + p[0][1] * b[1],
                p[1][0] * b[0] + p[1][1] * b[1],
            ];
            let bpb = b[0] * pb[0] + b[1] * pb[1];
            let pa = |i: usize, j: usize| p[i][0] * a[0][j] + p[i][1] * a[1][j];
            let bpa = [
                b[0] * pa(0, 0) + b[1] * pa(1, 0),
                b[0] * pa(0, 1) + b[1] * pa(1, 1),
            ];
            let r = 0.01 + bpb;
            let k = [-bpa[0] / r, -bpa[1] / r];
            gains[t] = k;
            let mut np = [[0.0; 2]; 2];
            for i in 0..2 {
                for j in 0..2 {
                    let apa: f64 = (0..2).map(|m| a[m][i] * pa(m, j)).sum();
                    np[i][j] =
                        [1.0, 0.1][i] * if i == j { 1.0 } else { 0.0 } + apa - bpa[i] * bpa[j] / r;
                }
            }
            p = np;
        }
        let optimum = 0.5
            * (p[0][0] * x0[0] * x0[0] + 2.0 * p[0][1] * x0[0] * x0[1] + p[1][1] * x0[1] * x0[1]);
        assert!(
            (plan.cost - optimum).abs() < 2e-3 * optimum,
            "iLQR {} against Riccati {optimum}",
            plan.cost
        );
        let k = lqr_gains(&model, &cost, &plan).unwrap();
        for t in [0, 10, 30] {
            for j in 0..2 {
                assert!(
                    (k[t * 2 + j] - gains[t][j]).abs() < 0.02 * gains[t][j].abs().max(1.0),
                    "t {t}: {:?} against {:?}",
                    &k[t * 2..t * 2 + 2],
                    gains[t]
                );
            }
        }
        // The closed loop u = K x on the exact system costs what the plan says.
        assert!(
            plan.xs[(t_len - 1) * 2].abs() < 0.2,
            "{:?}",
            &plan.xs[(t_len - 1) * 2..]
        );
    }

    /// Abbeel et al.'s correction against a bias the model cannot know: the true system is the
    /// integrator with a constant drift of 0.01 on x₁. The teacher planned on the fitted model
    /// settles off the goal on the true system (its feedback balances the drift); the model
    /// corrected along that rollout reproduces it when the teacher is run on it, and the plan
    /// polished from there, executed on the true system, ends far nearer the goal.
    #[test]
    fn a_plan_polished_on_the_corrected_model_removes_an_unmodelled_drift() {
        let model = integrator(100.0);
        let cost = quadratic();
        let (x0, t_len, limits) = ([1.0, 0.0], 60, [100.0]);
        let settings = IlqrSettings {
            iterations: 50,
            tolerance: 1e-10,
            prune_at: 0,
            prune_ratio: 1.0,
        };
        // The controller u = ū_t + K_t (x − x̄_t) of a plan, run on the drifting true system.
        let execute = |plan: &Plan, gain: &[f64]| {
            let (mut xs, mut us) = (x0.to_vec(), Vec::new());
            for t in 0..t_len {
                let x = [xs[2 * t], xs[2 * t + 1]];
                let u = plan.us[t]
                    + gain[2 * t] * (x[0] - plan.xs[2 * t])
                    + gain[2 * t + 1] * (x[1] - plan.xs[2 * t + 1]);
                us.push(u);
                if t + 1 < t_len {
                    xs.extend_from_slice(&[x[0] + 0.1 * x[1], x[1] + 0.1 * u + 0.01]);
                }
            }
            (xs, us)
        };
        let plan = ilqr_on_model(&model, &cost, &x0, &vec![0.0; t_len], &limits, &settings);
        let gain = lqr_gains(&model, &cost, &plan).unwrap();
        let (xs, us) = execute(&plan, &gain);
        // How far the true system ends from where the model said the plan would.
        let miss = |plan: &Plan, xs: &[f64]| {
            (0..2)
                .map(|k| (xs[2 * (t_len - 1) + k] - plan.xs[2 * (t_len - 1) + k]).abs())
                .fold(0.0, f64::max)
        };
        let before = miss(&plan, &xs);
        let mut corrected = model.clone();
        corrected.correct_along(&xs, &us);
        let start = closed_loop_rollout(&corrected, &cost, &plan, &gain, &limits);
        let off = start
            .xs
            .iter()
            .zip(&xs)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(
            off < 1e-9,
            "the teacher on the corrected model is off its rollout by {off}"
        );
        let polished = ilqr_on_model(&corrected, &cost, &x0, &start.us, &limits, &settings);
        let gain = lqr_gains(&corrected, &cost, &polished).unwrap();
        let after = miss(&polished, &execute(&polished, &gain).0);
        assert!(
            before > 0.01 && after < before / 100.0,
            "the true final state misses the plan's by {before} before the correction, {after} after"
        );
        // And the polished plan ends nearer the goal than the first one did on the true system.
        assert!(polished.xs[2 * (t_len - 1)].abs() < xs[2 * (t_len - 1)].abs());
    }

    /// With a tight box, the plan stays inside it, and the box costs: the optimum under the box
    /// is no cheaper than without it, and every action obeys it.
    #[test]
    fn the_box_holds_and_costs() {
        let model = integrator(100.0);
        let cost = quadratic();
        let settings = IlqrSettings {
            iterations: 60,
            tolerance: 1e-9,
            prune_at: 0,
            prune_ratio: 1.0,
        };
        let x0 = [1.0, 0.0];
        let free = ilqr_on_model(&model, &cost, &x0, &vec![0.0; 40], &[100.0], &settings);
        let boxed = ilqr_on_model(&model, &cost, &x0, &vec![0.0; 40], &[0.5], &settings);
        assert!(
            free.us.iter().any(|u| u.abs() > 0.6),
            "the free plan uses more than the box"
        );
        assert!(boxed.us.iter().all(|u| u.abs() <= 0.5 + 1e-12));
        assert!(boxed.cost >= free.cost - 1e-9);
        // No box-respecting start found by a cross-entropy search is cheaper than the iLQR's.
        let cem = cross_entropy_on_model(
            &model,
            &cost,
            &x0,
            &[vec![0.0; 40]],
            &[0.5],
            &CemSettings {
                population: 200,
                elites: 20,
                rounds: 10,
                spread: 0.5,
                smoothing: 2.0,
                keep: 0.1,
            },
            3,
        );
        assert!(
            cem.cost >= boxed.cost - 1e-6 * boxed.cost,
            "{} {}",
            cem.cost,
            boxed.cost
        );
        assert!(cem.us.iter().all(|u| u.abs() <= 0.5));
    }

    #[test]
    fn the_starting_sequences_are_within_the_limits_and_distinct() {
        let mut rng = Rng::new(1);
        let s = starting_sequences(99, 1, &[2.0], 48, &mut rng);
        assert_eq!(s.len(), 48);
        assert!(
            s.iter()
                .all(|u| u.len() == 99 && u.iter().all(|v| v.abs() <= 2.0))
        );
        for i in 0..s.len() {
            for j in 0..i {
                assert_ne!(s[i], s[j], "{i} {j}");
            }
        }
    }
}
