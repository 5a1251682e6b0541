//! The LQR, the dual search and the MDGPS path reproduce the GPS reference code's outputs
//! (`lqr_arm.npz`, `lqr_pend.npz`) to 1e-9 relative.
//!
//! Errors are |ours − theirs| / max(|theirs|, 1e-12): the absolute floor 1e-12 only matters for
//! entries that are exactly zero in the reference (the lower triangles of the Cholesky factors,
//! zero blocks of Σ_0); every other entry is compared purely relatively.

mod common;
use common::{Case, max_rel_err};
use smtgps_shared::cost::expansion::CostExpansion;
use smtgps_shared::local::controller::LinearGaussianController;
use smtgps_shared::local::lqr::{self, LqrOptions};
use smtgps_shared::model::dynamics::LinearGaussianDynamics;

const TOL: f64 = 1e-9;
const FLOOR: f64 = 1e-12;

struct Problem {
    case: Case,
    dynamics: LinearGaussianDynamics,
    cost: CostExpansion,
    previous: LinearGaussianController,
    options: LqrOptions,
}

fn load(name: &str) -> Option<Problem> {
    let c = Case::load(name)?;
    let dynamics = c.dynamics();
    let cost = c.cost();
    let previous = c.controller("prev_");
    let options = LqrOptions {
        del0: c.scalar("del0"),
        min_eta: c.scalar("min_eta"),
        max_eta: c.scalar("max_eta"),
        max_ent_traj: c.scalar("max_ent_traj"),
        ..LqrOptions::default()
    };
    Some(Problem {
        case: c,
        dynamics,
        cost,
        previous,
        options,
    })
}

/// Asserts `controller` ≈ the case's controller of `prefix` (see [`Case::controller`]), array
/// by array.
fn expect_controller(case: &Case, prefix: &str, controller: &LinearGaussianController) {
    let theirs = |name: &str| format!("{prefix}{name}");
    expect(case, &theirs("K"), &controller.gain);
    expect(case, &theirs("k"), &controller.bias);
    expect(case, &theirs("pol_covar"), &controller.covar);
    expect(case, &theirs("chol_pol_covar"), &controller.chol_covar);
    expect(case, &theirs("inv_pol_covar"), &controller.inv_covar);
}

/// Asserts ours ≈ theirs[key] to TOL and prints the error.
fn expect(case: &Case, key: &str, ours: &[f64]) {
    assert_eq!(
        ours.len(),
        case.array(key).len(),
        "{}: {key} length",
        case.name
    );
    let err = max_rel_err(ours, case.array(key), FLOOR);
    println!("{:>9} {key:>22}: max rel err {err:.2e}", case.name);
    assert!(
        err <= TOL,
        "{}: {key} max rel err {err:e} > {TOL:e}",
        case.name
    );
}

fn expect_scalar(case: &Case, key: &str, ours: f64) {
    expect(case, key, &[ours]);
}

fn single_backward_pass(name: &str) {
    let Some(p) = load(name) else { return };
    let c = &p.case;
    let result = lqr::backward(
        &p.dynamics,
        &p.cost,
        &p.previous,
        c.scalar("eta0"),
        &p.options,
    )
    .expect("backward pass");
    expect_controller(c, "bwd_", &result.controller);
    expect_scalar(c, "bwd_eta", result.info.eta);
}

fn dual_search(name: &str) {
    let Some(p) = load(name) else { return };
    let c = &p.case;
    let epsilon = c.scalar("kl_step");
    assert_eq!(
        epsilon,
        c.scalar("base_kl_step") * c.scalar("step_mult") * c.scalar("T")
    );
    let result = lqr::update(
        &p.dynamics,
        &p.cost,
        &p.previous,
        c.scalar("eta0"),
        epsilon,
        &p.options,
    )
    .expect("dual search");
    expect_controller(c, "", &result.controller);
    expect_scalar(c, "eta", result.eta);
    expect_scalar(c, "kl", result.kl);
    expect(c, "kl_per_t", &result.kl_per_t);
    expect(c, "fwd_mu", &result.marginals.mu);
    expect(c, "fwd_sigma", &result.marginals.sigma);
    expect(c, "eta_hist", &result.trace.eta_in);
    expect(c, "eta_out_hist", &result.trace.eta_out);
    expect(c, "kl_hist", &result.trace.kl);
    assert_eq!(result.converged, c.scalar("converged") != 0.0);
    assert_eq!(result.trace.kl.len(), c.scalar("n_dual_iters") as usize);
    assert_eq!(result.sweeps, c.scalar("n_bwd_sweeps") as usize);
    assert_eq!(result.next_eta, result.eta, "converged: next η is η");
}

fn mdgps(name: &str) {
    let Some(p) = load(name) else { return };
    let c = &p.case;
    // The global policy's linearisation K̄ = 0, k̄ = 0, S̄ = I, built here from K̄, k̄, S̄ as the
    // reference's PolicyInfo.traj_distr() does (not read from the case).
    let shape = p.dynamics.shape;
    let (t, dx, du) = (shape.t, shape.dx, shape.du);
    let mut identity = vec![0.0; t * du * du];
    for block in identity.chunks_exact_mut(du * du) {
        block.iter_mut().step_by(du + 1).for_each(|v| *v = 1.0);
    }
    let linearisation = lqr::controller_from_covariance(
        shape,
        &vec![0.0; t * du * dx],
        &vec![0.0; t * du],
        &identity,
    )
    .expect("linearisation");
    let result = lqr::update(
        &p.dynamics,
        &p.cost,
        &linearisation,
        c.scalar("eta0"),
        c.scalar("kl_step"),
        &p.options,
    )
    .expect("MDGPS dual search");
    expect(c, "mdgps_K", &result.controller.gain);
    expect(c, "mdgps_k", &result.controller.bias);
    expect(c, "mdgps_pol_covar", &result.controller.covar);
    expect_scalar(c, "mdgps_eta", result.eta);
}

/// The forward pass and the KL alone, on the reference's final controller.
fn forward_and_kl(name: &str) {
    let Some(p) = load(name) else { return };
    let c = &p.case;
    let controller = c.controller("");
    let marginals = lqr::forward(&p.dynamics, &controller).expect("forward");
    expect(c, "fwd_mu", &marginals.mu);
    expect(c, "fwd_sigma", &marginals.sigma);
    let kl = lqr::kl_divergence(&marginals, &controller, &p.previous).expect("kl");
    expect(c, "kl_per_t", &kl.per_t);
    expect_scalar(c, "kl", kl.total);
}

#[test]
fn arm_single_backward_pass() {
    single_backward_pass("lqr_arm");
}

#[test]
fn pendulum_single_backward_pass() {
    single_backward_pass("lqr_pend");
}

#[test]
fn arm_dual_search() {
    dual_search("lqr_arm");
}

#[test]
fn pendulum_dual_search() {
    dual_search("lqr_pend");
}

#[test]
fn arm_mdgps() {
    mdgps("lqr_arm");
}

#[test]
fn pendulum_mdgps() {
    mdgps("lqr_pend");
}

#[test]
fn arm_forward_and_kl() {
    forward_and_kl("lqr_arm");
}

#[test]
fn pendulum_forward_and_kl() {
    forward_and_kl("lqr_pend");
}
