//! The dynamics fit with the GMM prior against the GPS reference code (cbfinn/gps 82fa6cc) on the
//! cases `dyn_{arm,pend}_N{5,20}` (layout in shared/reference/README.md).
//!
//! EM starts from the reference's own initial labels (`gmm_cidx`), so every stage is compared:
//! the mixture after EM (and its number of e-steps), the prior (μ0, Φ, m, n0) at every step, and
//! the fitted F, f, Σ, x0mu, x0sigma. The fit uses the reference's constant-block
//! regularisation (`FitOptions::reference`) and its EM stopping rule.
//!
//! Tolerance: 1e-7 relative (the reference README's suggestion), |ours − ref| ≤ 1e-7 ·
//! max(|ref|, floor), with the floor 1% of the array's largest magnitude: entries below it are
//! held to an absolute 1e-9 · max |ref|. Why a floor: near-zero entries are cancellations of
//! O(1) terms (Σ_dyn = Σ_x'x' − F Σ Fᵀ is ~1e-4 of Σ_x'x' here, and single entries reach 1e-11),
//! so their rounding error is set by the operands' scale, not their own; and EM over 9-100
//! iterations amplifies rounding to ~1e-11 of the scale, the level at which the reference
//! reproduces itself across BLAS thread counts (2e-11). The second printed figure is the
//! norm-wise error, max |ours − ref| / max |ref|, which is ≤ 1e-10 on every array.

mod common;

use common::{Case, max_rel_err};
use smtgps_shared::model::dynamics::{EmStop, GmmPrior, fit};

const TOL: f64 = 1e-7;
const FLOOR: f64 = 1e-2;

fn err(name: &str, ours: &[f64], reference: &[f64]) -> f64 {
    assert_eq!(ours.len(), reference.len(), "{name}: length");
    let scale = reference.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let e = max_rel_err(ours, reference, (FLOOR * scale).max(f64::MIN_POSITIVE));
    let abs = ours
        .iter()
        .zip(reference)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    println!(
        "  {name:<12} max rel err {e:.2e}   max abs err / max|ref| {:.2e}",
        abs / scale.max(f64::MIN_POSITIVE)
    );
    e
}

fn run(name: &str) {
    let Some(case) = Case::load(name) else {
        return;
    };
    println!("{name}: arrays {:?}", case.names());
    let shape = case.dims();
    let n = case.scalar("N") as usize;
    let x = case.array("X");
    let u = case.array("U");
    let labels = case.labels();

    let options = case.prior_options();
    let mut prior = GmmPrior::new(options, 0);
    let report = prior
        .update_with_labels(x, u, shape, n, &labels)
        .expect("prior update");
    println!("  EM: {report:?}");
    assert_eq!(prior.trajectories(), case.scalar("gmm_n_trajs") as usize);
    assert_eq!(report.points, case.scalar("gmm_N") as usize);
    assert_eq!(report.clusters, case.scalar("gmm_K") as usize);
    assert_eq!(
        report.esteps,
        case.scalar("gmm_em_esteps") as usize,
        "e-steps"
    );
    assert_eq!(report.jitter_steps, 0);
    if report.esteps < 100 {
        assert_ne!(report.stop, EmStop::MaxIterations);
    }

    let gmm = prior.gmm();
    let mut worst: f64 = 0.0;
    worst = worst.max(err("gmm_mu", gmm.mu(), case.array("gmm_mu")));
    worst = worst.max(err("gmm_sigma", gmm.sigma(), case.array("gmm_sigma")));
    worst = worst.max(err("gmm_logmass", gmm.logmass(), case.array("gmm_logmass")));

    let steps = prior.eval_steps(x, u, shape, n).expect("step priors");
    worst = worst.max(err("prior_mu0", &steps.mu0, case.array("prior_mu0")));
    worst = worst.max(err("prior_Phi", &steps.phi, case.array("prior_Phi")));
    worst = worst.max(err("prior_m", &steps.m, case.array("prior_m")));
    worst = worst.max(err("prior_n0", &steps.n0, case.array("prior_n0")));

    // The one-query-set evaluation agrees with the batched per-step one.
    let d = shape.d();
    for t in [0, shape.t - 2] {
        let mut points = vec![0.0; n * d];
        for s in 0..n {
            let (xo, uo) = ((s * shape.t + t) * shape.dx, (s * shape.t + t) * shape.du);
            let row = &mut points[s * d..(s + 1) * d];
            row[..shape.dx].copy_from_slice(&x[xo..xo + shape.dx]);
            row[shape.dx..shape.n()].copy_from_slice(&u[uo..uo + shape.du]);
            row[shape.n()..].copy_from_slice(&x[xo + shape.dx..xo + 2 * shape.dx]);
        }
        let one = prior.eval(&points).expect("eval");
        assert!(max_rel_err(&one.mu0, &steps.mu0[t * d..(t + 1) * d], 1e-12) < 1e-10);
        assert!(max_rel_err(&one.phi, &steps.phi[t * d * d..(t + 1) * d * d], 1e-12) < 1e-10);
        assert_eq!((one.m, one.n0), (steps.m[t], steps.n0[t]));
    }

    let fit_options = case.fit_options();
    let dynamics = fit(x, u, shape, n, Some(&prior), &fit_options).expect("fit");
    worst = worst.max(err("Fm", &dynamics.fm, case.array("Fm")));
    worst = worst.max(err("fv", &dynamics.fv, case.array("fv")));
    worst = worst.max(err("dynsig", &dynamics.dynsig, case.array("dynsig")));
    worst = worst.max(err("x0mu", &dynamics.x0mu, case.array("x0mu")));
    worst = worst.max(err("x0sigma", &dynamics.x0sigma, case.array("x0sigma")));
    println!("  worst {worst:.3e}");
    assert!(
        worst <= TOL,
        "{name}: max relative error {worst:e} > {TOL:e}"
    );
}

#[test]
fn dyn_arm_n5() {
    run("dyn_arm_N5");
}

#[test]
fn dyn_arm_n20() {
    run("dyn_arm_N20");
}

#[test]
fn dyn_pend_n5() {
    run("dyn_pend_N5");
}

#[test]
fn dyn_pend_n20() {
    run("dyn_pend_N20");
}
