//! Tests of the global policy learner (shared/src/policy): analytic gradients and Fisher against
//! finite differences, EWC on a toy task sequence, the state file, the linearisation, errors,
//! and no allocation in the hot loops.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use smtgps_shared::local::controller::LinearGaussianController;
use smtgps_shared::local::trajectory::Trajectory;
use smtgps_shared::policy::*;
use smtgps_shared::rng::Rng;
use smtgps_shared::shape::Shape;

// ---------------------------------------------------------------------------------------------
// Allocation counting (per thread, so parallel tests do not disturb each other).

struct CountingAlloc;

thread_local! {
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

fn allocations_in(f: impl FnOnce()) -> usize {
    let before = ALLOCS.with(|c| c.get());
    f();
    ALLOCS.with(|c| c.get()) - before
}

// ---------------------------------------------------------------------------------------------
// Helpers.

/// `n` points of dimension `d_obs`, targets and random symmetric positive-definite precisions.
fn random_data(rng: &mut Rng, d_obs: usize, du: usize, n: usize, diagonal: bool) -> TaskData {
    let mut obs = vec![0.0; n * d_obs];
    rng.fill_normal(&mut obs);
    let mut targets = vec![0.0; n * du];
    rng.fill_normal(&mut targets);
    let mut precision = vec![0.0; n * du * du];
    for p in precision.chunks_exact_mut(du * du) {
        // P = A Aᵀ + I with A random (or a random positive diagonal).
        let mut a = vec![0.0; du * du];
        rng.fill_normal(&mut a);
        for i in 0..du {
            for j in 0..du {
                p[i * du + j] = if diagonal {
                    if i == j { 0.5 + rng.uniform() } else { 0.0 }
                } else {
                    (0..du).map(|k| a[i * du + k] * a[j * du + k]).sum::<f64>()
                        + if i == j { 1.0 } else { 0.0 }
                };
            }
        }
    }
    TaskData::new(d_obs, du, obs, targets, precision).unwrap()
}

/// Pre-activations of every hidden unit at every point, computed from the documented θ order
/// (W_l row-major out × in, then b_l).
fn hidden_pre_activations(layout: &MlpLayout, theta: &[f64], obs: &[f64]) -> Vec<f64> {
    let sizes = layout.sizes();
    let mut out = Vec::new();
    for x in obs.chunks_exact(sizes[0]) {
        let mut a = x.to_vec();
        for l in 0..layout.n_layers() {
            let w = &theta[layout.weight_range(l)];
            let b = &theta[layout.bias_range(l)];
            let z: Vec<f64> = (0..sizes[l + 1])
                .map(|i| {
                    b[i] + (0..sizes[l])
                        .map(|j| w[i * sizes[l] + j] * a[j])
                        .sum::<f64>()
                })
                .collect();
            if l + 1 < layout.n_layers() {
                out.extend_from_slice(&z);
            }
            a = z.iter().map(|v| layout.activation().apply(*v)).collect();
        }
    }
    out
}

/// A learner on [3, 5, 4, 2] with weights N(0, 0.8²) and the given activation, and a seed whose
/// net has no hidden pre-activation within 1e-3 of the (leaky) ReLU kink on `data` (so finite differences are smooth).
fn smooth_small_learner_with(
    data: &TaskData,
    weight_decay: f64,
    activation: Activation,
) -> PolicyLearner {
    for seed in 0..1000 {
        let cfg = PolicyConfig {
            hidden: vec![5, 4],
            activation,
            init_std: 0.8,
            weight_decay,
            seed,
            ..Default::default()
        };
        let l = PolicyLearner::new(3, 2, cfg).unwrap();
        let z = hidden_pre_activations(l.layout(), l.theta(), &data.obs);
        // Also require most units to be active somewhere, so the test covers real gradients.
        let active = z.iter().filter(|v| **v > 0.0).count();
        if z.iter().all(|v| v.abs() > 1e-3) && active * 2 > z.len() {
            return l;
        }
    }
    panic!("no smooth seed found");
}

fn assert_close(what: &str, got: &[f64], want: &[f64], rel: f64, floor: f64) {
    assert_eq!(got.len(), want.len());
    let mut worst = 0.0f64;
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let err = (g - w).abs() / g.abs().max(w.abs()).max(floor);
        assert!(err <= rel, "{what}[{i}]: {g} vs {w} (relative {err:.2e})");
        worst = worst.max(err);
    }
    println!("{what}: worst relative error {worst:.2e}");
}

// ---------------------------------------------------------------------------------------------
// Gradient and Fisher.

const ACTIVATIONS: [Activation; 4] = [
    Activation::Relu,
    Activation::LeakyRelu,
    Activation::Softplus,
    Activation::Tanh,
];

#[test]
fn gradient_of_the_full_loss_matches_central_differences() {
    for activation in ACTIVATIONS {
        gradient_matches_central_differences(activation);
    }
}

fn gradient_matches_central_differences(activation: Activation) {
    let mut rng = Rng::new(11);
    let data = random_data(&mut rng, 3, 2, 6, false);
    let mut learner = smooth_small_learner_with(&data, 0.05, activation);
    let n = learner.layout().n_params();
    for lambda in [0.7, 1.3] {
        let theta = learner
            .theta()
            .iter()
            .map(|t| t + 0.3 * rng.normal())
            .collect();
        let fisher = (0..n).map(|_| rng.uniform()).collect();
        learner
            .push_anchor(EwcAnchor {
                theta,
                fisher,
                lambda,
                floor: 0.0,
            })
            .unwrap();
    }
    let mut grad = vec![0.0; n];
    let terms = learner.loss(&data, Some(&mut grad)).unwrap();
    assert!(terms.data > 0.0 && terms.weight_decay > 0.0 && terms.ewc > 0.0);
    let theta0 = learner.theta().to_vec();
    let h = 1e-5;
    let mut fd = vec![0.0; n];
    for j in 0..n {
        let mut t = theta0.clone();
        t[j] = theta0[j] + h;
        learner.set_theta(&t).unwrap();
        let plus = learner.loss(&data, None).unwrap().total();
        t[j] = theta0[j] - h;
        learner.set_theta(&t).unwrap();
        let minus = learner.loss(&data, None).unwrap().total();
        fd[j] = (plus - minus) / (2.0 * h);
    }
    assert_close(
        &format!("gradient ({activation:?})"),
        &grad,
        &fd,
        1e-6,
        1e-3,
    );
}

#[test]
fn fisher_diagonal_equals_jacobian_form_from_finite_differences() {
    let mut rng = Rng::new(5);
    for (diagonal, activation) in [true, false]
        .into_iter()
        .flat_map(|d| ACTIVATIONS.map(|a| (d, a)))
    {
        let data = random_data(&mut rng, 3, 2, 5, diagonal);
        let mut learner = smooth_small_learner_with(&data, 0.0, activation);
        let (n, du, pts) = (learner.layout().n_params(), 2, data.len());
        let fisher = learner.fisher(&data).unwrap();
        assert!(fisher.iter().all(|f| *f >= 0.0));
        // J[p][k][j] = ∂μ_k(o_p)/∂θ_j by central differences.
        let theta0 = learner.theta().to_vec();
        let h = 1e-5;
        let mut jac = vec![0.0; pts * du * n];
        let mean = |l: &PolicyLearner| {
            let mut p = l.policy();
            let mut out = vec![0.0; pts * du];
            for (x, u) in data.obs.chunks_exact(3).zip(out.chunks_exact_mut(du)) {
                p.mean_action(x, u);
            }
            out
        };
        for j in 0..n {
            let mut t = theta0.clone();
            t[j] += h;
            learner.set_theta(&t).unwrap();
            let plus = mean(&learner);
            t[j] = theta0[j] - h;
            learner.set_theta(&t).unwrap();
            let minus = mean(&learner);
            for q in 0..pts * du {
                jac[q * n + j] = (plus[q] - minus[q]) / (2.0 * h);
            }
        }
        // diag(Jᵀ P J) with P diagonal; with a full P the Fisher uses only its diagonal:
        // Σ_k J_k² P_kk = diag(Jᵀ diag(P) J).
        let mut want = vec![0.0; n];
        for p in 0..pts {
            let prec = &data.precision[p * du * du..(p + 1) * du * du];
            for (j, w) in want.iter_mut().enumerate() {
                let mut s = 0.0;
                for k in 0..du {
                    for l in 0..du {
                        let pkl = if diagonal || k == l {
                            prec[k * du + l]
                        } else {
                            0.0
                        };
                        s += jac[(p * du + k) * n + j] * pkl * jac[(p * du + l) * n + j];
                    }
                }
                *w += s / pts as f64;
            }
        }
        assert_close(
            if diagonal {
                "fisher (diagonal P)"
            } else {
                "fisher (full P, its diagonal)"
            },
            &fisher,
            &want,
            1e-6,
            1e-4,
        );
    }
}

// ---------------------------------------------------------------------------------------------
// EWC on a toy sequence.

/// `n` evenly spaced 1-D inputs on [lo, hi] with targets f(x), precision 1 (the data loss is
/// then half the mean squared error).
fn toy_task(lo: f64, hi: f64, f: fn(f64) -> f64, n: usize) -> TaskData {
    let obs: Vec<f64> = (0..n)
        .map(|i| lo + (hi - lo) * (i as f64 + 0.5) / n as f64)
        .collect();
    let targets = obs.iter().map(|&x| f(x)).collect();
    TaskData::new(1, 1, obs, targets, vec![1.0; n]).unwrap()
}

/// The toy tasks A (sin 3x on [−2, −1]) and B (cos 3x + 2 on [1, 2]), 100 points each.
fn tasks_a_and_b() -> (TaskData, TaskData) {
    (
        toy_task(-2.0, -1.0, |x| (3.0 * x).sin(), 100),
        toy_task(1.0, 2.0, |x| (3.0 * x).cos() + 2.0, 100),
    )
}

/// The toy tasks' learner: a [1, 32, 32, 1] net, no weight decay, 3000 steps at lr 3e-3.
fn toy_config(seed: u64) -> PolicyConfig {
    PolicyConfig {
        hidden: vec![32, 32],
        init_std: 0.3,
        weight_decay: 0.0,
        lr: 3e-3,
        steps_per_task: 3000,
        seed,
        ..Default::default()
    }
}

/// A learner of the toy tasks (1 → 1) with `config`, its inputs left unnormalised.
fn toy_learner(config: PolicyConfig) -> PolicyLearner {
    let mut l = PolicyLearner::new(1, 1, config).unwrap();
    l.set_normalization(Normalization::identity(1)).unwrap();
    l
}

fn mse(learner: &PolicyLearner, data: &TaskData) -> f64 {
    2.0 * learner.loss(data, None).unwrap().data
}

/// Task A: sin 3x on [−2, −1]; task B: cos 3x + 2 on [1, 2]. A [1, 32, 32, 1] net learns A, then
/// B with EWC (λ = 300) or as Policy1 (λ = 0). The inputs are already O(1), so the normalisation
/// is set to the identity: fitted on A alone it would put B's inputs 10 standard deviations
/// away and test extrapolation rather than forgetting. No weight decay (it pulls θ away from θ_A
/// too; the report gives the numbers with it).
#[test]
fn ewc_keeps_the_first_task_where_fine_tuning_forgets_it() {
    let (a, b) = tasks_a_and_b();
    for seed in [1, 2] {
        let run = |mode| {
            let cfg = PolicyConfig {
                mode,
                ewc_lambda: 300.0,
                ..toy_config(seed)
            };
            let mut l = toy_learner(cfg);
            let ra = l.train_task(&a).unwrap();
            let a_after_a = mse(&l, &a);
            let rb = l.train_task(&b).unwrap();
            assert_eq!(ra.lambda, if mode == Mode::Smtgps { 300.0 } else { 0.0 });
            assert_eq!(rb.task, 1);
            (a_after_a, mse(&l, &a), mse(&l, &b), l)
        };
        let (a0, a_ewc, b_ewc, ewc) = run(Mode::Smtgps);
        let (a0_ft, a_ft, b_ft, ft) = run(Mode::Policy1);
        println!(
            "seed {seed}: A after A {a0:.2e}; after B: A {a_ewc:.2e} (EWC) vs {a_ft:.2e} (λ = 0), \
             B {b_ewc:.2e} (EWC) vs {b_ft:.2e} (λ = 0)"
        );
        // Task A's training does not depend on the mode.
        assert_eq!(a0, a0_ft);
        assert_eq!(ewc.anchors()[0].theta, ft.anchors()[0].theta);
        assert!(a0 < 1e-3, "A is learned: {a0}");
        assert!(a_ft > 0.1, "fine-tuning forgets A: {a_ft}");
        assert!(a_ewc * 5.0 < a_ft, "EWC keeps A: {a_ewc} vs {a_ft}");
        assert!(b_ewc < 3.0 * b_ft && b_ewc < 1e-2, "B: {b_ewc} vs {b_ft}");
        // Policy1 still stores its Fisher (for Fig. 5), with λ = 0.
        assert!(ft.anchors().iter().all(|x| x.lambda == 0.0));
        assert!(ft.anchors()[1].fisher.iter().sum::<f64>() > 0.0);
    }
}

/// The functional anchor folded into the data (`PolicyLearner::functional_data`) is the sum of
/// the imitation term and β times the pull to the previous network, up to a constant in θ: at
/// three different θ, L(blended) − L(D) − β L(targets μ_prev, same P) takes one value. The
/// pull's targets are computed here point by point with `forward_one` at the anchor's θ, apart
/// from the learner's batched pass.
#[test]
fn the_functional_anchor_is_the_imitation_term_plus_beta_times_the_pull() {
    let mut rng = Rng::new(7);
    let a = random_data(&mut rng, 3, 2, 30, false);
    let b = random_data(&mut rng, 3, 2, 300, false);
    let beta = 0.7;
    let cfg = PolicyConfig {
        hidden: vec![6, 5],
        init_std: 0.4,
        steps_per_task: 50,
        batch_size: 10,
        lwf_lambda: beta,
        seed: 3,
        ..Default::default()
    };
    let mut l = PolicyLearner::new(3, 2, cfg.clone()).unwrap();
    assert!(
        l.functional_data(&a).unwrap().is_none(),
        "no previous network yet"
    );
    l.train_task(&a).unwrap();
    let blended = l.functional_data(&b).unwrap().expect("β > 0 after a task");
    // μ_prev at b's points, one at a time.
    let layout = l.layout().clone();
    let previous = l.anchors()[0].theta.clone();
    let obs = l.normalized(&b);
    let mut prev_targets = Vec::new();
    let (mut out, mut s1, mut s2) = (
        vec![0.0; 2],
        vec![0.0; layout.max_width()],
        vec![0.0; layout.max_width()],
    );
    for o in obs.chunks_exact(layout.n_inputs()) {
        layout.forward_one(&previous, o, &mut out, &mut s1, &mut s2);
        prev_targets.extend_from_slice(&out);
    }
    let pull = TaskData::new(3, 2, b.obs.clone(), prev_targets, b.precision.clone()).unwrap();
    let mut offsets = Vec::new();
    for k in 0..3 {
        let mut theta = l.theta().to_vec();
        for (i, t) in theta.iter_mut().enumerate() {
            *t += 0.05 * k as f64 * ((i * 7 + k) as f64).sin();
        }
        let mut probe = l.clone();
        probe.set_theta(&theta).unwrap();
        let data = |d: &TaskData| probe.loss(d, None).unwrap().data;
        offsets.push(data(&blended) - data(&b) - beta * data(&pull));
    }
    for o in &offsets[1..] {
        assert!(
            (o - offsets[0]).abs() < 1e-9 * offsets[0].abs().max(1.0),
            "{offsets:?}"
        );
    }
    // Policy1 and β = 0 train on the data as it is.
    let mut p1 = PolicyLearner::new(
        3,
        2,
        PolicyConfig {
            mode: Mode::Policy1,
            ..cfg.clone()
        },
    )
    .unwrap();
    p1.train_task(&a).unwrap();
    assert!(p1.functional_data(&b).unwrap().is_none());
    let mut zero = PolicyLearner::new(
        3,
        2,
        PolicyConfig {
            lwf_lambda: 0.0,
            ..cfg
        },
    )
    .unwrap();
    zero.train_task(&a).unwrap();
    assert!(zero.functional_data(&b).unwrap().is_none());
}

/// Task A: sin 3x on [−2, 1]; task B: sin 3x + 1 on [−1, 2], so the two disagree by 1 where
/// they overlap. Fine-tuning on B moves the overlap to B's targets and forgets A there; the
/// functional anchor (β = 1) keeps the net near A's outputs on B's own inputs, using B's points
/// only: A's error after B falls by more than half, and B pays for it on the overlap.
#[test]
fn the_functional_anchor_reduces_forgetting_on_shared_states() {
    let a = toy_task(-2.0, 1.0, |x| (3.0 * x).sin(), 150);
    let b = toy_task(-1.0, 2.0, |x| (3.0 * x).sin() + 1.0, 150);
    for seed in [1, 2] {
        let run = |lwf_lambda| {
            let cfg = PolicyConfig {
                ewc_lambda: 0.0,
                lwf_lambda,
                ..toy_config(seed)
            };
            let mut l = toy_learner(cfg);
            l.train_task(&a).unwrap();
            let a0 = mse(&l, &a);
            l.train_task(&b).unwrap();
            (a0, mse(&l, &a), mse(&l, &b))
        };
        let (a0, a_ft, b_ft) = run(0.0);
        let (a0_lwf, a_lwf, b_lwf) = run(1.0);
        println!(
            "seed {seed}: A after A {a0:.2e}; after B: A {a_lwf:.3} (LwF) vs {a_ft:.3} (none), B {b_lwf:.3} vs {b_ft:.3}"
        );
        assert_eq!(a0, a0_lwf, "task A trains alike");
        assert!(a0 < 1e-2, "A is learned: {a0}");
        assert!(a_ft > 0.3, "fine-tuning forgets A on the overlap: {a_ft}");
        assert!(a_lwf < 0.5 * a_ft, "the anchor keeps A: {a_lwf} vs {a_ft}");
        assert!(b_lwf > b_ft, "and B pays on the overlap: {b_lwf} vs {b_ft}");
    }
}

// ---------------------------------------------------------------------------------------------
// State file.

fn trained_learner() -> (PolicyLearner, TaskData, TaskData) {
    let mut rng = Rng::new(21);
    let a = random_data(&mut rng, 4, 2, 60, false);
    let b = random_data(&mut rng, 4, 2, 40, true);
    let cfg = PolicyConfig {
        hidden: vec![8, 6],
        init_std: 0.3,
        steps_per_task: 150,
        batch_size: 7,
        task_lambdas: vec![2.5],
        seed: 4,
        // A non-default value of every enum, so the round trip covers its byte.
        relabel_time: smtgps_shared::policy::RelabelTime::Nearest,
        ..Default::default()
    };
    let mut l = PolicyLearner::new(4, 2, cfg).unwrap();
    l.train_task(&a).unwrap();
    l.train(&b, 40).unwrap();
    (l, a, b)
}

fn temp_path(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("policy-test-{name}.bin"))
}

#[test]
fn save_then_load_gives_identical_outputs_and_training() {
    let (mut learner, a, b) = trained_learner();
    let path = temp_path("roundtrip");
    learner.save(&path).unwrap();
    let mut loaded = PolicyLearner::load(&path, Some(learner.layout().sizes())).unwrap();
    assert_eq!(loaded, learner);
    assert_eq!(loaded.anchors()[0].lambda, 2.5);
    let (mut p, mut q) = (learner.policy(), loaded.policy());
    let (mut u, mut v) = ([0.0; 2], [0.0; 2]);
    for x in a.obs.chunks_exact(4) {
        p.act(x, Some(&[0.3, -1.2]), &mut u);
        q.act(x, Some(&[0.3, -1.2]), &mut v);
        assert_eq!(u.map(f64::to_bits), v.map(f64::to_bits));
    }
    let r1 = learner.train_task(&b).unwrap();
    let r2 = loaded.train_task(&b).unwrap();
    assert_eq!(r1, r2);
    assert_eq!(
        learner
            .theta()
            .iter()
            .map(|t| t.to_bits())
            .collect::<Vec<_>>(),
        loaded
            .theta()
            .iter()
            .map(|t| t.to_bits())
            .collect::<Vec<_>>()
    );
    assert_eq!(loaded, learner);
    // A fresh learner (no normalisation yet) round-trips too.
    let fresh = PolicyLearner::new(4, 2, PolicyConfig::default()).unwrap();
    assert_eq!(
        PolicyLearner::from_bytes(&fresh.to_bytes(), None).unwrap(),
        fresh
    );
}

#[test]
fn bad_state_files_are_refused_with_the_matching_error() {
    let (learner, _, _) = trained_learner();
    let bytes = learner.to_bytes();
    let sizes = learner.layout().sizes().to_vec();
    // Every strict prefix is a truncated file.
    for cut in 0..bytes.len() {
        match PolicyLearner::from_bytes(&bytes[..cut], Some(&sizes)) {
            Err(PolicyError::Truncated { .. }) => {}
            other => panic!("cut at {cut}: {other:?}"),
        }
    }
    let path = temp_path("truncated");
    std::fs::write(&path, &bytes[..bytes.len() - 3]).unwrap();
    match PolicyLearner::load(&path, Some(&sizes)) {
        Err(
            e @ PolicyError::Truncated {
                field: "anchor fisher",
                ..
            },
        ) => println!("{e}"),
        other => panic!("{other:?}"),
    }
    let mut foreign = bytes.clone();
    foreign[0] = b'X';
    assert!(matches!(
        PolicyLearner::from_bytes(&foreign, None),
        Err(PolicyError::BadMagic { .. })
    ));
    assert!(matches!(
        PolicyLearner::from_bytes(b"[experiment]\nname = \"peg\"\n", None),
        Err(PolicyError::BadMagic { .. })
    ));
    let mut v2 = bytes.clone();
    v2[8..12].copy_from_slice(&(FORMAT_VERSION + 1).to_le_bytes());
    match PolicyLearner::from_bytes(&v2, None) {
        Err(
            e @ PolicyError::UnsupportedVersion {
                found,
                supported: FORMAT_VERSION,
            },
        ) if found == FORMAT_VERSION + 1 => {
            println!("{e}")
        }
        Err(
            e @ PolicyError::UnsupportedVersion {
                found: 0,
                supported: 0,
            },
        ) => {
            println!("{e}")
        }
        other => panic!("{other:?}"),
    }
    match PolicyLearner::from_bytes(&bytes, Some(&[4, 8, 7, 2])) {
        Err(e @ PolicyError::ShapeMismatch { .. }) => println!("{e}"),
        other => panic!("{other:?}"),
    }
    let mut trailing = bytes.clone();
    trailing.push(0);
    assert!(matches!(
        PolicyLearner::from_bytes(&trailing, None),
        Err(PolicyError::Corrupt { field: "end", .. })
    ));
    assert!(matches!(
        PolicyLearner::load(&temp_path("does-not-exist"), None),
        Err(PolicyError::Io { .. })
    ));
}

// ---------------------------------------------------------------------------------------------
// Linearisation.

fn samples_around(
    rng: &mut Rng,
    center: &[f64],
    spread: f64,
    n: usize,
    t: usize,
) -> Vec<Trajectory> {
    let dx = center.len();
    (0..n)
        .map(|_| {
            let mut xs = vec![0.0; t * dx];
            for s in 0..t {
                for i in 0..dx {
                    xs[s * dx + i] = center[i] + 0.1 * s as f64 + spread * rng.normal();
                }
            }
            Trajectory {
                shape: Shape::new(t, dx, 2),
                xs,
                us: vec![0.0; t * 2],
                costs: vec![0.0; t],
            }
        })
        .collect()
}

#[test]
fn linearisation_of_a_linear_policy_recovers_its_gain() {
    // [3, 4, 2] with large first-layer biases: every ReLU is active near the samples, so
    // μ(x) = W1 (W0 (x ⊙ s + c) + b0) + b1 is affine with gain W1 W0 diag(s).
    let layout = MlpLayout::new(&[3, 4, 2]).unwrap();
    let mut rng = Rng::new(8);
    let mut theta = layout.init(&mut rng, 0.5);
    theta[layout.bias_range(0)].fill(20.0);
    theta[layout.bias_range(1)].copy_from_slice(&[0.3, -0.7]);
    let norm = Normalization {
        scale: vec![2.0, 0.5, 1.5],
        bias: vec![0.1, -0.2, 0.3],
    };
    let variance = vec![0.04, 0.09];
    let mut policy = GlobalPolicy::new(
        Features::State,
        3,
        layout.clone(),
        theta.clone(),
        norm.clone(),
        variance,
    )
    .unwrap();
    let samples = samples_around(&mut rng, &[0.5, -1.0, 2.0], 0.3, 12, 4);
    let lin = policy.linearize(&samples, 1e-10).unwrap();
    let (w0, w1) = (
        &theta[layout.weight_range(0)],
        &theta[layout.weight_range(1)],
    );
    let mut gain = [0.0; 6];
    for k in 0..2 {
        for j in 0..3 {
            gain[k * 3 + j] =
                (0..4).map(|h| w1[k * 4 + h] * w0[h * 3 + j]).sum::<f64>() * norm.scale[j];
        }
    }
    let mut u = [0.0; 2];
    for t in 0..4 {
        assert_close("gain", &lin.gain[t * 6..(t + 1) * 6], &gain, 1e-7, 1e-3);
        // The bias reproduces μ at any point: μ(0) = k̄.
        policy.mean_action(&[0.0; 3], &mut u);
        assert_close("bias", &lin.bias[t * 2..(t + 1) * 2], &u, 1e-7, 1e-3);
        check_covariance(&lin, t, &[0.04, 0.09]);
    }
}

/// S̄_t ≈ diag(var) (no residual for an affine policy); chol (upper) and inverse consistent.
fn check_covariance(lin: &LinearGaussianController, t: usize, var: &[f64]) {
    let du = 2;
    let c = &lin.covar[t * 4..(t + 1) * 4];
    let u = &lin.chol_covar[t * 4..(t + 1) * 4];
    let inv = &lin.inv_covar[t * 4..(t + 1) * 4];
    for i in 0..du {
        for j in 0..du {
            let want = if i == j { var[i] } else { 0.0 };
            assert!((c[i * du + j] - want).abs() < 1e-6, "S̄ {c:?}");
            let utu: f64 = (0..du).map(|k| u[k * du + i] * u[k * du + j]).sum();
            assert!((utu - c[i * du + j]).abs() < 1e-12);
            let ci: f64 = (0..du).map(|k| c[i * du + k] * inv[k * du + j]).sum();
            assert!((ci - if i == j { 1.0 } else { 0.0 }).abs() < 1e-9);
        }
    }
    assert_eq!(u[du], 0.0, "chol_covar is upper triangular");
}

#[test]
fn linearisation_of_a_nonlinear_policy_matches_its_jacobian_at_tight_samples() {
    let layout = MlpLayout::new(&[3, 8, 8, 2]).unwrap();
    let mut rng = Rng::new(13);
    let theta = layout.init(&mut rng, 0.6);
    let mut policy = GlobalPolicy::new(
        Features::State,
        3,
        layout,
        theta,
        Normalization::identity(3),
        vec![0.5, 0.5],
    )
    .unwrap();
    let center = [0.4, -0.3, 0.8];
    let samples = samples_around(&mut rng, &center, 1e-4, 30, 1);
    let lin = policy.linearize(&samples, 1e-14).unwrap();
    let h = 1e-6;
    let mut jac = [0.0; 6];
    let (mut up, mut um) = ([0.0; 2], [0.0; 2]);
    for j in 0..3 {
        let mut x = center;
        x[j] += h;
        policy.mean_action(&x, &mut up);
        x[j] -= 2.0 * h;
        policy.mean_action(&x, &mut um);
        for k in 0..2 {
            jac[k * 3 + j] = (up[k] - um[k]) / (2.0 * h);
        }
    }
    assert_close("gain vs Jacobian", &lin.gain, &jac, 1e-3, 1e-2);
}

// ---------------------------------------------------------------------------------------------
// The policy as a controller, datasets, errors.

#[test]
fn act_adds_scaled_noise_to_the_mean_and_does_not_allocate() {
    let (learner, a, _) = trained_learner();
    let mut p = learner.policy();
    let var = learner.policy_variance().to_vec();
    let mut mean = [0.0; 2];
    let mut u = [0.0; 2];
    let xi = [0.7, -1.1];
    let x = &a.obs[..4];
    let allocs = allocations_in(|| {
        for _ in 0..100 {
            p.mean_action(x, &mut mean);
            p.act(x, Some(&xi), &mut u);
        }
    });
    assert_eq!(allocs, 0);
    for k in 0..2 {
        assert!((u[k] - mean[k] - var[k].sqrt() * xi[k]).abs() < 1e-14);
    }
    p.act(x, None, &mut u);
    assert_eq!(u, mean);
}

#[test]
fn policy_variance_is_the_inverse_mean_precision_diagonal() {
    let (mut learner, _, b) = trained_learner();
    learner.train(&b, 1).unwrap();
    for k in 0..2 {
        let mean: f64 = b
            .precision
            .chunks_exact(4)
            .map(|p| p[k * 2 + k])
            .sum::<f64>()
            / b.len() as f64;
        assert!((learner.policy_variance()[k] - 1.0 / mean).abs() < 1e-12);
    }
}

#[test]
fn training_steps_do_not_allocate() {
    let (mut learner, a, _) = trained_learner();
    let few = allocations_in(|| {
        learner.train(&a, 10).unwrap();
    });
    let many = allocations_in(|| {
        learner.train(&a, 1010).unwrap();
    });
    // The per-call setup allocates; the steps do not (the loss trace is preallocated).
    assert_eq!(few, many, "allocations: 10 steps {few}, 1010 steps {many}");
}

/// A (T 3, dX 2, dU 1) controller with gains [1, 0], [0, 1], [1, 1], biases 0, 1, 2 and
/// C = 0.25, and a sample of it with states [1, 2], [3, 4], [5, 6].
fn three_step_controller_and_sample() -> (LinearGaussianController, Trajectory) {
    let shape = Shape::new(3, 2, 1);
    let mut c = LinearGaussianController::zero(shape, 0.25);
    c.gain = vec![1.0, 0.0, 0.0, 1.0, 1.0, 1.0];
    c.bias = vec![0.0, 1.0, 2.0];
    let traj = Trajectory {
        shape,
        xs: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
        us: vec![0.0; 3],
        costs: vec![0.0; 3],
    };
    (c, traj)
}

/// Perturbed points: each copy's states move by δ of the given spread (0 in a dimension with
/// std 0), the label is the controller's u = K_t x' + k_t at the moved state (checked by hand
/// with the gains below), the precision that of step t; copies are independent draws.
#[test]
fn perturbed_points_carry_the_controllers_feedback() {
    let (c, traj) = three_step_controller_and_sample();
    let mut rng = Rng::new(9);
    let data =
        TaskData::perturbed(std::slice::from_ref(&traj), &c, &[0.5, 0.0], 2, &mut rng).unwrap();
    assert_eq!(data.len(), 6);
    for p in 0..6 {
        let (t, x) = (p % 3, &data.obs[p * 2..p * 2 + 2]);
        assert_eq!(x[1], traj.xs[t * 2 + 1], "std 0 leaves θ̇ as it was");
        let want = c.gain[t * 2] * x[0] + c.gain[t * 2 + 1] * x[1] + c.bias[t];
        assert!((data.targets[p] - want).abs() < 1e-12);
    }
    assert_ne!(data.obs[0], traj.xs[0]);
    assert_ne!(
        data.obs[0], data.obs[6],
        "the two copies are different draws"
    );
    assert_eq!(data.precision, vec![4.0; 6]);
    assert!(TaskData::perturbed(std::slice::from_ref(&traj), &c, &[0.5], 1, &mut rng).is_err());
    assert!(TaskData::perturbed(&[traj], &c, &[0.5, 0.5], 0, &mut rng).is_err());
}

#[test]
fn dataset_from_samples_and_controller() {
    let (c, traj) = three_step_controller_and_sample();
    let data = TaskData::from_samples(&[traj.clone(), traj.clone()], &c).unwrap();
    assert_eq!(data.len(), 6);
    assert_eq!(&data.targets[..3], &[1.0, 5.0, 13.0]);
    assert_eq!(data.precision, vec![4.0; 6]);
    let mut bad = traj.clone();
    bad.xs[3] = f64::INFINITY;
    match TaskData::from_samples(&[traj, bad], &c) {
        Err(
            e @ PolicyError::NonFinite {
                point: 4, index: 1, ..
            },
        ) => println!("{e}"),
        other => panic!("{other:?}"),
    }
}

#[test]
fn a_non_finite_loss_stops_training_naming_the_step() {
    let data = TaskData::new(1, 1, vec![0.0, 1.0], vec![1e200, 1e200], vec![1.0, 1.0]).unwrap();
    let mut l = PolicyLearner::new(1, 1, PolicyConfig::default()).unwrap();
    let before = l.theta().to_vec();
    match l.train(&data, 10) {
        Err(
            e @ PolicyError::NonFiniteLoss {
                step: 0,
                global_step: 1,
                ..
            },
        ) => println!("{e}"),
        other => panic!("{other:?}"),
    }
    assert_eq!(l.theta(), before.as_slice());
    let wrong = TaskData::new(2, 1, vec![0.0; 4], vec![0.0; 2], vec![1.0; 2]).unwrap();
    assert!(matches!(
        l.train(&wrong, 1),
        Err(PolicyError::Dimension { .. })
    ));
}

/// docs/design.md §6's mechanism and its fix: a hidden unit inactive on every point gets exactly zero
/// diagonal Fisher on its in-weights under ReLU (EWC cannot protect them), and a positive one
/// under the activations without dead regions.
#[test]
fn only_relu_gives_a_dead_unit_zero_fisher() {
    let mut rng = Rng::new(21);
    let data = random_data(&mut rng, 3, 2, 12, true);
    for activation in ACTIVATIONS {
        let cfg = PolicyConfig {
            hidden: vec![6],
            activation,
            init_std: 0.3,
            ..Default::default()
        };
        let mut learner = PolicyLearner::new(3, 2, cfg).unwrap();
        // Unit 0 of the hidden layer: pre-activation w·o − 10 < 0 on every point.
        let mut theta = learner.theta().to_vec();
        theta[learner.layout().bias_range(0).start] = -10.0;
        learner.set_theta(&theta).unwrap();
        let z = hidden_pre_activations(learner.layout(), learner.theta(), &data.obs);
        assert!(z.chunks_exact(6).all(|row| row[0] < 0.0));
        let fisher = learner.fisher(&data).unwrap();
        let w0 = learner.layout().weight_range(0);
        let unit0 = &fisher[w0.start..w0.start + 3];
        if activation == Activation::Relu {
            assert!(unit0.iter().all(|f| *f == 0.0), "{activation:?}: {unit0:?}");
        } else {
            assert!(unit0.iter().all(|f| *f > 0.0), "{activation:?}: {unit0:?}");
        }
    }
}

/// The MAS importance Ω_k = mean over points of |∂‖μθ(o)‖²/∂θ_k|, against central finite
/// differences of ‖μθ(o)‖² computed point by point with `forward_one` (a tanh net, so no kink
/// lies within the step).
#[test]
fn mas_importance_matches_finite_differences_point_by_point() {
    let mut rng = Rng::new(11);
    let layout = MlpLayout::with_activation(&[3, 5, 4, 2], Activation::Tanh).unwrap();
    let theta = layout.init(&mut rng, 0.6);
    let obs: Vec<f64> = (0..6 * 3).map(|_| rng.normal()).collect();
    let got = mas_importance(&layout, &theta, &obs);
    let width = layout.max_width();
    let (mut out, mut s1, mut s2) = (vec![0.0; 2], vec![0.0; width], vec![0.0; width]);
    let mut sq_norm = |theta: &[f64], o: &[f64]| {
        layout.forward_one(theta, o, &mut out, &mut s1, &mut s2);
        out.iter().map(|m| m * m).sum::<f64>()
    };
    let h = 1e-6;
    for k in 0..layout.n_params() {
        let mut fd = 0.0;
        for o in obs.chunks_exact(3) {
            let mut up = theta.clone();
            up[k] += h;
            let mut down = theta.clone();
            down[k] -= h;
            fd += ((sq_norm(&up, o) - sq_norm(&down, o)) / (2.0 * h)).abs();
        }
        fd /= 6.0;
        assert!(
            (got[k] - fd).abs() <= 1e-7 + 1e-6 * fd,
            "parameter {k}: {} vs finite differences {fd}",
            got[k]
        );
    }
    assert!(got.iter().all(|v| *v >= 0.0));
}

/// The two tasks of `ewc_keeps_the_first_task_where_fine_tuning_forgets_it` with MAS as the
/// anchors' importance (`[policy] importance = "mas"`): it too keeps task A where fine-tuning
/// (λ = 0) forgets it, and the anchor stores Ω, not the Fisher.
#[test]
fn mas_keeps_the_first_task_where_fine_tuning_forgets_it() {
    let (a, b) = tasks_a_and_b();
    for seed in [1, 2] {
        let run = |mode, importance| {
            let cfg = PolicyConfig {
                mode,
                ewc_lambda: 300.0,
                importance,
                ..toy_config(seed)
            };
            let mut l = toy_learner(cfg);
            l.train_task(&a).unwrap();
            let omega = l.mas(&a).unwrap();
            let stored = l.anchors()[0].fisher.clone();
            l.train_task(&b).unwrap();
            (mse(&l, &a), mse(&l, &b), omega, stored)
        };
        let (a_mas, b_mas, omega, stored) = run(Mode::Smtgps, Importance::Mas);
        let (a_ft, _, _, _) = run(Mode::Policy1, Importance::Mas);
        println!("seed {seed}: A after B {a_mas:.2e} (MAS) vs {a_ft:.2e} (λ = 0); B {b_mas:.2e}");
        assert_eq!(stored, omega, "the anchor holds Ω");
        assert!(a_ft > 0.1, "fine-tuning forgets A: {a_ft}");
        assert!(a_mas * 5.0 < a_ft, "MAS keeps A: {a_mas} vs {a_ft}");
        assert!(b_mas < 1e-2, "B is still learned: {b_mas}");
    }
}

/// Online EWC (`[policy] consolidation = "online"`) over three toy tasks on disjoint inputs
/// (A on [−2, −1], B on [1, 2], C on [−0.5, 0.5]): its one anchor at θ_B with F* = γ λ F_A + λ F_B
/// keeps A after C where fine-tuning forgets it, and C is still learned. With one earlier task
/// its penalty is the separate anchor's (the same term, summed in another order).
#[test]
fn online_ewc_keeps_the_first_of_three_tasks_where_fine_tuning_forgets_it() {
    let (a, b) = tasks_a_and_b();
    let c = toy_task(-0.5, 0.5, |x| (3.0 * x).sin() + 1.0, 100);
    for seed in [1, 2] {
        let run = |mode, consolidation| {
            let cfg = PolicyConfig {
                mode,
                ewc_lambda: 1000.0,
                consolidation,
                online_gamma: 0.9,
                ..toy_config(seed)
            };
            let mut l = toy_learner(cfg);
            l.train_task(&a).unwrap();
            let mut g_separate = vec![0.0; l.theta().len()];
            let one = l.penalty_anchors().into_owned();
            l.train_task(&b).unwrap();
            let probe = l.theta().to_vec();
            let v_separate = ewc_penalty(&probe, &l.anchors()[..1], Some(&mut g_separate));
            let mut g_one = vec![0.0; probe.len()];
            let v_one = ewc_penalty(&probe, &one, Some(&mut g_one));
            l.train_task(&c).unwrap();
            (
                mse(&l, &a),
                mse(&l, &c),
                (v_separate, v_one),
                (g_separate, g_one),
                l,
            )
        };
        let (a_on, c_on, (vs, vo), (gs, go), online) = run(Mode::Smtgps, Consolidation::Online);
        let (a_ft, c_ft, _, _, _) = run(Mode::Policy1, Consolidation::Online);
        let (a_sep, c_sep, _, _, _) = run(Mode::Smtgps, Consolidation::Separate);
        println!(
            "seed {seed}: A after C {a_on:.2e} (online EWC) vs {a_sep:.2e} (separate) vs {a_ft:.2e} (λ = 0); \
             C {c_on:.2e} vs {c_sep:.2e} vs {c_ft:.2e}"
        );
        assert!((vs - vo).abs() <= 1e-12 * vs.abs().max(1.0), "{vs} vs {vo}");
        for (x, y) in gs.iter().zip(&go) {
            assert!((x - y).abs() <= 1e-12 * x.abs().max(1.0), "{x} vs {y}");
        }
        // After C the penalty has one term at θ_B (the last anchor before C's) …
        let anchors = online.anchors();
        assert_eq!(anchors.len(), 3, "each task still leaves its own anchor");
        let consolidated = online.penalty_anchors();
        assert_eq!(consolidated.len(), 1);
        assert_eq!(consolidated[0].theta, anchors[2].theta);
        // … weighted by the decayed sum of all three importances.
        let j = anchors[0]
            .fisher
            .iter()
            .enumerate()
            .fold(0, |best, (k, f)| {
                if *f > anchors[0].fisher[best] {
                    k
                } else {
                    best
                }
            });
        let expected = 1000.0
            * (0.9 * (0.9 * anchors[0].fisher[j] + anchors[1].fisher[j]) + anchors[2].fisher[j]);
        assert!((consolidated[0].fisher[j] - expected).abs() <= 1e-9 * expected);
        assert!(a_ft > 1e-2, "fine-tuning forgets A: {a_ft}");
        assert!(a_on * 5.0 < a_ft, "online EWC keeps A: {a_on} vs {a_ft}");
        assert!(c_on < 1e-2, "C is still learned: {c_on}");
    }
}

/// The two tasks of `ewc_keeps_the_first_task_where_fine_tuning_forgets_it` with Synaptic
/// Intelligence as the anchors' importance (`[policy] importance = "si"`): it too keeps task A
/// where fine-tuning (λ = 0) forgets it, the anchor stores Ω from task A's training path (every
/// entry ≥ 0, not the Fisher), and a learner saved in the middle of task B's training and read
/// back ends B with the same θ as one that never stopped (its path integral is in the file).
#[test]
fn si_keeps_the_first_task_where_fine_tuning_forgets_it_and_resumes_mid_path() {
    let (a, b) = tasks_a_and_b();
    for seed in [1, 2] {
        let run = |mode| {
            let cfg = PolicyConfig {
                mode,
                ewc_lambda: 300.0,
                importance: Importance::Si,
                ..toy_config(seed)
            };
            let mut l = toy_learner(cfg);
            l.train_task(&a).unwrap();
            let fisher = l.fisher(&a).unwrap();
            let stored = l.anchors()[0].fisher.clone();
            l.train_task(&b).unwrap();
            (mse(&l, &a), mse(&l, &b), fisher, stored)
        };
        let (a_si, b_si, fisher, stored) = run(Mode::Smtgps);
        let (a_ft, _, _, _) = run(Mode::Policy1);
        println!("seed {seed}: A after B {a_si:.2e} (SI) vs {a_ft:.2e} (λ = 0); B {b_si:.2e}");
        assert!(stored.iter().all(|w| *w >= 0.0) && stored.iter().any(|w| *w > 0.0));
        assert_ne!(stored, fisher, "the anchor holds Ω, not the Fisher");
        assert!(a_ft > 0.1, "fine-tuning forgets A: {a_ft}");
        assert!(a_si * 5.0 < a_ft, "SI keeps A: {a_si} vs {a_ft}");
        assert!(b_si < 1e-2, "B is still learned: {b_si}");
    }
    // Saved halfway through B and read back, the learner finishes B as if it had not stopped.
    resumes_mid_task(PolicyConfig {
        ewc_lambda: 300.0,
        importance: Importance::Si,
        ..toy_config(1)
    });
}

/// A learner of `cfg` trained on task A, saved halfway through B's training and read back,
/// equals the one it was saved from and ends B with the same θ, anchors and projection bases
/// as one that never stopped (whatever it keeps across a task is in the file).
fn resumes_mid_task(cfg: PolicyConfig) {
    let (a, b) = tasks_a_and_b();
    let mut whole = toy_learner(cfg);
    whole.train_task(&a).unwrap();
    let mut halves = whole.clone();
    whole.train(&b, 1000).unwrap();
    whole.train_task_steps(&b, 1000).unwrap();
    halves.train(&b, 1000).unwrap();
    let mut back = PolicyLearner::from_bytes(&halves.to_bytes(), None).unwrap();
    assert_eq!(back, halves, "the state reads back");
    back.train_task_steps(&b, 1000).unwrap();
    assert_eq!(back.theta(), whole.theta());
    assert_eq!(back.anchors(), whole.anchors());
    assert_eq!(back.memory_ranks(), whole.memory_ranks());
}

/// The two toy tasks with Gradient Projection Memory (`[policy] gpm_threshold`) and no EWC
/// term (λ = 0 under SMT-GPS, so only the projection protects): after task A each layer keeps
/// the span of A's layer inputs, and training B moves no pre-activation on A's points. A is
/// kept where fine-tuning (Policy1) forgets it, B is still learned in the directions left free,
/// and a learner saved in the middle of B and read back ends B as one that never stopped.
#[test]
fn gradient_projection_keeps_the_first_task_where_fine_tuning_forgets_it() {
    let (a, b) = tasks_a_and_b();
    for seed in [1, 2] {
        let run = |mode| {
            let cfg = PolicyConfig {
                mode,
                ewc_lambda: 0.0,
                gpm_threshold: 0.999,
                gpm_from_layer: 0,
                ..toy_config(seed)
            };
            let mut l = toy_learner(cfg);
            l.train_task(&a).unwrap();
            let ranks = l.memory_ranks();
            l.train_task(&b).unwrap();
            (mse(&l, &a), mse(&l, &b), ranks)
        };
        let (a_gpm, b_gpm, ranks) = run(Mode::Smtgps);
        let (a_ft, _, ft_ranks) = run(Mode::Policy1);
        println!(
            "seed {seed}: A after B {a_gpm:.2e} (GPM, ranks {ranks:?}) vs {a_ft:.2e} (λ = 0); B {b_gpm:.2e}"
        );
        assert!(
            ranks.iter().all(|&k| k > 0),
            "every layer keeps a basis: {ranks:?}"
        );
        assert!(ranks[1] < 33, "and leaves directions free: {ranks:?}");
        assert!(ft_ranks.iter().all(|&k| k == 0), "Policy1 keeps none");
        assert!(a_ft > 0.1, "fine-tuning forgets A: {a_ft}");
        assert!(a_gpm * 5.0 < a_ft, "GPM keeps A: {a_gpm} vs {a_ft}");
        assert!(b_gpm < 2e-2, "B is still learned: {b_gpm}");
    }
    // By default (gpm_from_layer 1) the first layer keeps no basis and is not projected.
    let mut first_free = toy_learner(PolicyConfig {
        gpm_threshold: 0.999,
        ..toy_config(1)
    });
    first_free.train_task(&a).unwrap();
    let ranks = first_free.memory_ranks();
    assert!(ranks[0] == 0 && ranks[1] > 0 && ranks[2] > 0, "{ranks:?}");
    let layer0 = first_free.layout().weight_range(0).start..first_free.layout().bias_range(0).end;
    let before = first_free.theta()[layer0.clone()].to_vec();
    first_free.train(&b, 200).unwrap();
    assert_ne!(
        first_free.theta()[layer0].to_vec(),
        before,
        "the first layer learns B freely"
    );
    resumes_mid_task(PolicyConfig {
        gpm_threshold: 0.999,
        gpm_from_layer: 0,
        ..toy_config(1)
    });
}
