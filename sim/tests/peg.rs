//! Tests of the peg-insertion arm, each against a truth independent of the code under test:
//! signs of the joint-space inverse inertia, rest under zero torque, the wall geometry, rapier's
//! own body poses, finite differences, bitwise replay, hand-placed states, error variants.

// Index loops read like the formulas they check.
#![allow(clippy::needless_range_loop)]

use smtgps_sim::env::{Environment, SimError};
use smtgps_sim::peg::kinematics::{self, EePoints};
use smtgps_sim::peg::{DU, DX, NUM_JOINTS, PegArm, PegParams, layout};

/// A small deterministic generator (64-bit LCG) for test inputs.
struct Lcg(u64);

impl Lcg {
    /// Uniform in [0, 1).
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }

    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next()
    }
}

fn arm() -> PegArm {
    PegArm::new(PegParams::default()).expect("default parameters are valid")
}

fn observe(env: &PegArm) -> [f64; DX] {
    let mut x = [0.0; DX];
    env.observe(&mut x).expect("observe after reset");
    x
}

fn q_of(x: &[f64; DX]) -> [f64; NUM_JOINTS] {
    std::array::from_fn(|i| x[layout::Q + i])
}

fn qd_of(x: &[f64; DX]) -> [f64; NUM_JOINTS] {
    std::array::from_fn(|i| x[layout::QD + i])
}

/// A random joint configuration inside the ranges (rolls in [-π, π]).
fn random_q(p: &PegParams, rng: &mut Lcg) -> [f64; NUM_JOINTS] {
    std::array::from_fn(|i| {
        let [lo, hi] = p.joint_ranges[i];
        if p.is_limited(i) {
            rng.uniform(lo, hi)
        } else {
            rng.uniform(-std::f64::consts::PI, std::f64::consts::PI)
        }
    })
}

// ---------------------------------------------------------------- dynamics sanity

#[test]
fn torque_on_one_joint_accelerates_that_joint_in_its_direction() {
    // Truth: from rest with no other force, q̈ = M⁻¹ τ and (M⁻¹)_ii > 0, so a torque on joint i
    // alone starts joint i moving in the torque's direction.
    let mut env = arm();
    let x0 = env.params().x0_q;
    for i in 0..NUM_JOINTS {
        for sign in [1.0, -1.0] {
            env.reset(&[0.0, 0.0]).unwrap();
            let mut u = [0.0; DU];
            u[i] = sign * 2.0;
            env.step(&u).unwrap();
            let x = observe(&env);
            let qd = x[layout::QD + i];
            let dq = x[layout::Q + i] - x0[i];
            assert!(
                sign * qd > 1e-3 && sign * dq > 0.0,
                "joint {i}, torque {}: q̇ = {qd}, Δq = {dq}",
                u[i]
            );
        }
    }
}

#[test]
fn zero_torque_from_rest_stays_at_rest() {
    // Truth: with zero gravity and no contact, a system at rest with no applied torque has no
    // generalised force, so it stays at x0 (it does so exactly here; the bound is 1e-12).
    let mut env = arm();
    let c = env.conditions()[0];
    env.reset(&c).unwrap();
    let start = observe(&env);
    for _ in 0..env.dims().horizon {
        env.step(&[0.0; DU]).unwrap();
    }
    let end = observe(&env);
    for k in 0..DX {
        assert!(
            (end[k] - start[k]).abs() < 1e-12,
            "state entry {k} moved from {} to {}",
            start[k],
            end[k]
        );
    }
}

#[test]
fn simulated_masses_are_the_link_masses_plus_the_peg() {
    // Truth: the parameters' masses and the peg cylinder's volume times its density.
    let p = PegParams::default();
    let mut env = arm();
    env.reset(&[0.0, 0.0]).unwrap();
    env.step(&[0.0; DU]).unwrap();
    let m = env.link_masses().unwrap();
    let peg = std::f64::consts::PI * p.peg_radius.powi(2) * p.peg_length * p.peg_density;
    for i in 0..NUM_JOINTS {
        let expected = p.link_masses[i] + if i == NUM_JOINTS - 1 { peg } else { 0.0 };
        assert!(
            (m[i] - expected).abs() < 1e-5 * expected,
            "link {i}: rapier mass {} vs {expected}",
            m[i]
        );
    }
}

// ---------------------------------------------------------------- kinematics

/// A rotation's matrix as rows.
fn rows(r: &nalgebra::Rotation3<f64>) -> [[f64; 3]; 3] {
    let m = r.matrix();
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
}

fn assert_pose_close(
    what: &str,
    got_t: [f64; 3],
    got_r: [[f64; 3]; 3],
    want_t: [f64; 3],
    want_r: [[f64; 3]; 3],
    tol: f64,
) {
    for a in 0..3 {
        assert!(
            (got_t[a] - want_t[a]).abs() < tol,
            "{what}: translation {got_t:?} vs {want_t:?}"
        );
        for b in 0..3 {
            assert!(
                (got_r[a][b] - want_r[a][b]).abs() < tol,
                "{what}: rotation {got_r:?} vs {want_r:?}"
            );
        }
    }
}

/// Compares every rapier link pose and the peg collider with the analytic kinematics at the
/// joint angles in the state, and the state's end-effector points with the collider's ends.
fn check_kinematics_against_rapier(env: &PegArm, base: [f64; 2], tol: f64) -> f64 {
    let p = env.params();
    let x = observe(env);
    let q = q_of(&x);
    let frames = kinematics::link_frames(p, base, &q);
    let poses = env.link_poses().unwrap();
    for i in 0..NUM_JOINTS {
        assert_pose_close(
            &format!("link {i} at q = {q:?}"),
            poses[i].translation,
            poses[i].rotation,
            frames.origins[i].into(),
            rows(&frames.rotations[i]),
            tol,
        );
    }
    // The peg collider: centre at the tool point, its local y axis along the link's z axis.
    let peg = env.peg_pose().unwrap();
    let axis = [peg.rotation[0][1], peg.rotation[1][1], peg.rotation[2][1]];
    let h = 0.5 * p.peg_length;
    let mut worst: f64 = 0.0;
    for k in 0..3 {
        let bottom = peg.translation[k] - h * axis[k];
        let top = peg.translation[k] + h * axis[k];
        worst = worst
            .max((x[layout::EE + k] - bottom).abs())
            .max((x[layout::EE + 3 + k] - top).abs())
            .max((frames.tool[k] - peg.translation[k]).abs());
    }
    assert!(
        worst < tol,
        "end-effector points differ from the peg collider by {worst}"
    );
    worst
}

#[test]
fn forward_kinematics_matches_rapier_body_poses() {
    let p = PegParams::default();
    let mut env = arm();
    let mut rng = Lcg(7);
    let mut worst: f64 = 0.0;
    for trial in 0..20 {
        let base = [rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15)];
        let q = random_q(&p, &mut rng);
        env.reset_to_joints(&base, &q, &[0.0; NUM_JOINTS]).unwrap();
        assert_eq!(q_of(&observe(&env)).map(|v| v as f32), q.map(|v| v as f32));
        worst = worst.max(check_kinematics_against_rapier(&env, base, 1e-4));
        // After simulated motion, the poses come from rapier's integration.
        if trial % 4 == 0 {
            for _ in 0..10 {
                let u: [f64; DU] = std::array::from_fn(|_| rng.uniform(-5.0, 5.0));
                env.step(&u).unwrap();
            }
            worst = worst.max(check_kinematics_against_rapier(&env, base, 1e-4));
        }
    }
    // x0 of docs/design.md §8: the peg's bottom end at about (0.37, 0.38, -0.13), 14° from vertical.
    env.reset(&[0.0, 0.0]).unwrap();
    let x = observe(&env);
    let bottom = &x[layout::EE..layout::EE + 3];
    let top = &x[layout::EE + 3..layout::EE + 6];
    assert!((bottom[0] - 0.37).abs() < 0.01, "{bottom:?}");
    assert!((bottom[1] - 0.38).abs() < 0.01, "{bottom:?}");
    assert!((bottom[2] + 0.13).abs() < 0.01, "{bottom:?}");
    let tilt = ((top[2] - bottom[2]) / p.peg_length).acos().to_degrees();
    assert!((tilt - 14.4).abs() < 0.5, "tilt {tilt}");
    println!(
        "kinematics vs rapier: worst difference {worst:.2e} m; x0 bottom {bottom:?}, tilt {tilt:.1} deg"
    );
}

#[test]
fn jacobian_and_hessian_match_finite_differences() {
    let p = PegParams::default();
    let mut rng = Lcg(11);
    let h = 1e-5;
    for _ in 0..10 {
        let base = [rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15)];
        let q = random_q(&p, &mut rng);
        let e = kinematics::ee_points(&p, base, &q);
        for j in 0..NUM_JOINTS {
            let mut qp = q;
            let mut qm = q;
            qp[j] += h;
            qm[j] -= h;
            let ep: EePoints = kinematics::ee_points(&p, base, &qp);
            let em: EePoints = kinematics::ee_points(&p, base, &qm);
            for i in 0..6 {
                let fd = (ep.points[i] - em.points[i]) / (2.0 * h);
                assert!(
                    (fd - e.jac[i][j]).abs() < 1e-8,
                    "jac[{i}][{j}] = {} vs finite difference {fd}",
                    e.jac[i][j]
                );
                for k in 0..NUM_JOINTS {
                    let fd = (ep.jac[i][k] - em.jac[i][k]) / (2.0 * h);
                    assert!(
                        (fd - e.hess[i][j][k]).abs() < 1e-8,
                        "hess[{i}][{j}][{k}] = {} vs finite difference {fd}",
                        e.hess[i][j][k]
                    );
                    assert_eq!(e.hess[i][j][k], e.hess[i][k][j]);
                }
            }
        }
        // The points agree with the link-frame construction.
        let ends = kinematics::peg_ends(&p, &kinematics::link_frames(&p, base, &q));
        assert_eq!(&e.points[..3], ends[0].as_slice());
        assert_eq!(&e.points[3..], ends[1].as_slice());
    }
}

#[test]
fn state_point_velocities_match_finite_differences_of_points() {
    // ṗ = J q̇ in the state against central differences of the simulated points over two steps
    // of a smooth torque input (loose: the simulator integrates with semi-implicit Euler).
    let mut env = arm();
    env.reset(&[0.0, 0.0]).unwrap();
    let dt = env.dims().dt;
    let u = [3.0, -3.0, 1.0, 2.0, 0.5, -0.5, 0.5];
    let mut xs = Vec::new();
    for _ in 0..12 {
        env.step(&u).unwrap();
        xs.push(observe(&env));
    }
    for t in 1..xs.len() - 1 {
        for k in 0..6 {
            let fd = (xs[t + 1][layout::EE + k] - xs[t - 1][layout::EE + k]) / (2.0 * dt);
            let v = xs[t][layout::EE_VEL + k];
            assert!(
                (fd - v).abs() < 0.1 * v.abs() + 0.005,
                "t {t}, coordinate {k}: ṗ = {v}, finite difference {fd}"
            );
        }
    }
}

// ---------------------------------------------------------------- insertion and contact

/// Solves the two end-effector points onto `targets` by damped least squares from `start`,
/// keeping limited joints inside their ranges. Returns the joint angles and the residual.
fn ik(p: &PegParams, base: [f64; 2], start: [f64; 7], targets: [f64; 6]) -> ([f64; 7], f64) {
    let mut q = start;
    let mut err = f64::INFINITY;
    for _ in 0..500 {
        let e = kinematics::ee_points(p, base, &q);
        let r: [f64; 6] = std::array::from_fn(|i| targets[i] - e.points[i]);
        err = r.iter().map(|v| v * v).sum::<f64>().sqrt();
        if err < 1e-10 {
            break;
        }
        // (J Jᵀ + λ² I) y = r, Δq = Jᵀ y.
        let lambda2 = 1e-4;
        let mut a = [[0.0; 7]; 6];
        for i in 0..6 {
            for k in 0..6 {
                a[i][k] = (0..7).map(|j| e.jac[i][j] * e.jac[k][j]).sum::<f64>();
            }
            a[i][i] += lambda2;
            a[i][6] = r[i];
        }
        let y = solve6(a);
        for j in 0..7 {
            q[j] += (0..6).map(|i| e.jac[i][j] * y[i]).sum::<f64>();
            if p.is_limited(j) {
                let [lo, hi] = p.joint_ranges[j];
                q[j] = q[j].clamp(lo, hi);
            }
        }
    }
    (q, err)
}

/// Gaussian elimination with partial pivoting on an augmented 6 × 7 system.
fn solve6(mut a: [[f64; 7]; 6]) -> [f64; 6] {
    for c in 0..6 {
        let piv = (c..6)
            .max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))
            .unwrap();
        a.swap(c, piv);
        for r in c + 1..6 {
            let f = a[r][c] / a[c][c];
            for k in c..7 {
                a[r][k] -= f * a[c][k];
            }
        }
    }
    let mut y = [0.0; 6];
    for r in (0..6).rev() {
        let s: f64 = (r + 1..6).map(|k| a[r][k] * y[k]).sum();
        y[r] = (a[r][6] - s) / a[r][r];
    }
    y
}

/// Targets for the peg held vertically over the hole with its bottom end at height `z`.
fn vertical_targets(p: &PegParams, z: f64) -> [f64; 6] {
    let [hx, hy] = p.hole_center;
    [hx, hy, z, hx, hy, z + p.peg_length]
}

/// PD gains of the scripted insertion.
const KP: [f64; 7] = [150.0, 150.0, 40.0, 40.0, 8.0, 8.0, 8.0];
const KD: [f64; 7] = [20.0, 20.0, 4.0, 6.0, 0.6, 0.6, 0.6];

/// Scripted insertion: a joint-space path from x0 to the peg held vertically 0.1 m above the
/// hole, then a vertical descent to the floor (inverse kinematics at each step), tracked by a
/// PD controller on the joint angles. Returns the final state and the largest |τ| commanded.
fn scripted_insertion(env: &mut PegArm, base: [f64; 2]) -> ([f64; DX], f64) {
    let p = env.params().clone();
    let (reach, settle, descend, hold) = (40, 20, 60, 20);
    let above_z = p.table_top_z + 0.1;
    let (q_above, res) = ik(&p, base, p.x0_q, vertical_targets(&p, above_z));
    assert!(res < 1e-8, "no IK solution above the hole: residual {res}");
    let mut path = Vec::new();
    for t in 1..=reach {
        let s = t as f64 / reach as f64;
        let s = s * s * (3.0 - 2.0 * s);
        path.push(std::array::from_fn(|i| {
            p.x0_q[i] + s * (q_above[i] - p.x0_q[i])
        }));
    }
    path.extend(std::iter::repeat_n(q_above, settle));
    let mut q = q_above;
    for t in 1..=descend {
        let s = t as f64 / descend as f64;
        let z = above_z + s * (p.hole_floor_z - above_z);
        let (qt, res) = ik(&p, base, q, vertical_targets(&p, z));
        assert!(res < 1e-8, "no IK solution at z = {z}: residual {res}");
        q = qt;
        path.push(q);
    }
    path.extend(std::iter::repeat_n(q, hold));

    env.reset(&base).unwrap();
    let mut max_tau: f64 = 0.0;
    let dt = env.dims().dt;
    for (t, q_ref) in path.iter().enumerate() {
        let x = observe(env);
        // Reference velocity (forward difference of the path) removes the tracking lag.
        let next = path.get(t + 1).unwrap_or(q_ref);
        let u: [f64; 7] = std::array::from_fn(|i| {
            let qd_ref = (next[i] - q_ref[i]) / dt;
            KP[i] * (q_ref[i] - x[layout::Q + i]) + KD[i] * (qd_ref - x[layout::QD + i])
        });
        max_tau = u.iter().fold(max_tau, |m, v| m.max(v.abs()));
        env.step(&u).unwrap();
    }
    (observe(env), max_tau)
}

/// Largest sideways offset of the peg axis from the hole's centre line, over axis points below
/// the table top (None when the whole peg is above the table).
fn axis_offset_in_hole(p: &PegParams, x: &[f64; DX]) -> Option<f64> {
    let [hx, hy] = p.hole_center;
    let b = &x[layout::EE..layout::EE + 3];
    let t = &x[layout::EE + 3..layout::EE + 6];
    let mut worst: Option<f64> = None;
    for k in 0..=20 {
        let s = k as f64 / 20.0;
        let pt: [f64; 3] = std::array::from_fn(|c| b[c] + s * (t[c] - b[c]));
        if pt[2] < p.table_top_z {
            let off = (pt[0] - hx).abs().max((pt[1] - hy).abs());
            worst = Some(worst.map_or(off, |w: f64| w.max(off)));
        }
    }
    worst
}

/// Penetration depth of a point into the table: the table is the solid z <= table top minus
/// the hole (|x - hx| < w, |y - hy| < w, z > hole floor). Negative outside the solid.
fn point_depth(p: &PegParams, pt: [f64; 3]) -> f64 {
    let [hx, hy] = p.hole_center;
    let w = p.hole_half_width;
    let below_top = p.table_top_z - pt[2];
    let dx = (pt[0] - hx).abs() - w;
    let dy = (pt[1] - hy).abs() - w;
    if dx < 0.0 && dy < 0.0 {
        // Inside the hole's footprint: only the floor is solid.
        let below_floor = p.hole_floor_z - pt[2];
        if below_floor > 0.0 {
            below_floor.min(-dx).min(-dy)
        } else {
            below_floor
        }
    } else {
        // Outside the footprint: distance to the top face or to the hole's side.
        let side = (dx.max(0.0).powi(2) + dy.max(0.0).powi(2)).sqrt();
        below_top.min(side)
    }
}

/// Deepest penetration of the peg (the cylinder of radius r around bottom → top) into the
/// table, from geometry alone: the maximum of [`point_depth`] over a fine sampling of the
/// peg's surface (side and both caps).
fn table_penetration(p: &PegParams, x: &[f64; DX]) -> f64 {
    let b: [f64; 3] = std::array::from_fn(|c| x[layout::EE + c]);
    let t: [f64; 3] = std::array::from_fn(|c| x[layout::EE + 3 + c]);
    let a: [f64; 3] = std::array::from_fn(|c| (t[c] - b[c]) / p.peg_length);
    let helper = if a[2].abs() < 0.9 {
        [0.0, 0.0, 1.0]
    } else {
        [1.0, 0.0, 0.0]
    };
    let cross = |p: [f64; 3], q: [f64; 3]| {
        [
            p[1] * q[2] - p[2] * q[1],
            p[2] * q[0] - p[0] * q[2],
            p[0] * q[1] - p[1] * q[0],
        ]
    };
    let u = cross(a, helper);
    let un = (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).sqrt();
    let u = u.map(|c| c / un);
    let v = cross(a, u);
    let mut worst = f64::NEG_INFINITY;
    let (n_phi, n_s, n_rho) = (90, 60, 4);
    for k in 0..n_phi {
        let phi = std::f64::consts::TAU * k as f64 / n_phi as f64;
        let dir: [f64; 3] = std::array::from_fn(|c| phi.cos() * u[c] + phi.sin() * v[c]);
        for i in 0..=n_s {
            let s = p.peg_length * i as f64 / n_s as f64;
            // The side at radius r; the caps also at smaller radii.
            let radii = if i == 0 || i == n_s { n_rho } else { 1 };
            for j in 0..radii {
                let rho = p.peg_radius * (n_rho - j) as f64 / n_rho as f64;
                let pt = std::array::from_fn(|c| b[c] + s * a[c] + rho * dir[c]);
                worst = worst.max(point_depth(p, pt));
            }
        }
    }
    worst
}

/// Joint torques pushing the peg with the force `f` (world frame) on both ends, τ ∝ Jᵀ f,
/// scaled by `scale` times the torque limit on the largest entry.
fn push_torques(p: &PegParams, base: [f64; 2], x: &[f64; DX], f: [f64; 3], scale: f64) -> [f64; 7] {
    let e = kinematics::ee_points(p, base, &q_of(x));
    let g: [f64; 7] = std::array::from_fn(|j| (0..6).map(|r| f[r % 3] * e.jac[r][j]).sum());
    let gmax = g.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    std::array::from_fn(|j| scale * p.torque_limit[j] * g[j] / gmax)
}

#[test]
fn scripted_insertion_reaches_the_hole_floor_and_full_torque_push_stays_in_the_clearance() {
    let p = PegParams::default();
    let clearance = p.hole_half_width - p.peg_radius;
    let tol = 1e-3;
    let mut env = arm();
    let (mut worst_axis, mut worst_depth): (f64, f64) = (0.0, f64::NEG_INFINITY);
    for &base in &p.conditions {
        let (x, max_tau) = scripted_insertion(&mut env, base);
        let err = env.goal_error(&x);
        println!(
            "condition {base:?}: scripted insertion ends {err:.1e} m from the targets, max |τ| {max_tau:.1} N·m"
        );
        assert!(env.is_success(&x), "insertion failed: {err}");
        assert!(err < 0.005, "insertion ends {err} m from the targets");

        // Push at full torque: a horizontal force (with a smaller downward part that keeps the
        // peg in the hole; a purely horizontal one also drives the peg's free axial motion
        // and can lever it out) on both ends, τ ∝ Jᵀ f with the largest joint at its limit.
        let (q_in, qd_in) = (q_of(&x), qd_of(&x));
        for dir in [
            [1.0, 0.0],
            [-1.0, 0.0],
            [0.0, 1.0],
            [0.0, -1.0],
            [0.7, -0.7],
        ] {
            env.reset_to_joints(&base, &q_in, &qd_in).unwrap();
            for step in 0..40 {
                let u = push_torques(&p, base, &observe(&env), [dir[0], dir[1], -0.5], 1.0);
                env.step(&u).unwrap();
                let x = observe(&env);
                assert!(
                    x[layout::EE + 2] < p.table_top_z - 0.05,
                    "push {dir:?}, step {step}: the peg left the hole: {x:?}"
                );
                // Invariant: the bottom end is below the table top (asserted above).
                let off = axis_offset_in_hole(&p, &x).unwrap();
                assert!(
                    off <= clearance + tol,
                    "push {dir:?}, step {step}: peg axis {off} m off the hole centre (clearance {clearance})"
                );
                let depth = table_penetration(&p, &x);
                assert!(
                    depth <= tol,
                    "push {dir:?}, step {step}: the peg is {depth} m deep in the table"
                );
                worst_axis = worst_axis.max(off);
                worst_depth = worst_depth.max(depth);
            }
        }
    }
    println!(
        "full-torque push: peg axis within {:.2} mm of the hole centre (clearance {:.1} mm), deepest penetration {:.2} mm",
        worst_axis * 1e3,
        clearance * 1e3,
        worst_depth * 1e3
    );
}

/// Many full-torque pushes in random directions and strengths from the inserted pose at every
/// condition; prints how deep the peg gets into the table (in the hole, and after it was levered
/// out and slammed around). A measurement, not a pass/fail test:
/// `cargo test --release -p smtgps-sim --test peg -- --ignored --nocapture`.
#[test]
#[ignore]
fn stress_full_torque_pushes() {
    let p = PegParams::default();
    let mut env = arm();
    let mut rng = Lcg(1);
    let (mut in_hole, mut levered_out) = (Vec::new(), Vec::new());
    for &base in &p.conditions {
        let (x, _) = scripted_insertion(&mut env, base);
        assert!(env.is_success(&x));
        let q_in = q_of(&x);
        for _ in 0..100 {
            let ang = rng.uniform(0.0, std::f64::consts::TAU);
            let f = [ang.cos(), ang.sin(), -rng.uniform(0.0, 1.0)];
            let scale = rng.uniform(0.3, 1.0);
            env.reset_to_joints(&base, &q_in, &[0.0; NUM_JOINTS])
                .unwrap();
            let (mut depth, mut out) = (f64::NEG_INFINITY, false);
            for _ in 0..40 {
                let u = push_torques(&p, base, &observe(&env), f, scale);
                env.step(&u).unwrap();
                let x = observe(&env);
                depth = depth.max(table_penetration(&p, &x));
                out |= x[layout::EE + 2] > p.table_top_z - 0.02;
            }
            if out {
                levered_out.push(depth)
            } else {
                in_hole.push(depth)
            }
        }
    }
    for (what, v) in [
        ("in the hole", &mut in_hole),
        ("levered out", &mut levered_out),
    ] {
        v.sort_by(f64::total_cmp);
        let n = v.len();
        if n > 0 {
            println!(
                "{what}: {n} pushes, deepest penetration median {:.2} mm, 90% {:.2} mm, max {:.2} mm",
                v[n / 2] * 1e3,
                v[n * 9 / 10] * 1e3,
                v[n - 1] * 1e3
            );
        }
    }
}

// ---------------------------------------------------------------- determinism

fn run(env: &mut PegArm, base: [f64; 2], seed: u64) -> Vec<u64> {
    let mut rng = Lcg(seed);
    env.reset(&base).unwrap();
    let mut bits = Vec::new();
    bits.extend(observe(env).map(f64::to_bits));
    for _ in 0..env.dims().horizon {
        let u: [f64; DU] = std::array::from_fn(|_| rng.uniform(-20.0, 20.0));
        env.step(&u).unwrap();
        bits.extend(observe(env).map(f64::to_bits));
    }
    bits
}

#[test]
fn same_condition_and_actions_give_bitwise_identical_trajectories() {
    let base = [0.12, -0.12];
    let mut a = arm();
    let mut b = arm();
    let ta = run(&mut a, base, 3);
    let tb = run(&mut b, base, 3);
    assert!(ta == tb, "two instances diverged");
    // Reset and rerun on one instance, after a different rollout in between.
    let _ = run(&mut a, [-0.12, 0.08], 4);
    let tc = run(&mut a, base, 3);
    assert!(ta == tc, "reset-and-rerun diverged");
    // And the inputs matter (the comparison above is not vacuous).
    let td = run(&mut b, base, 5);
    assert!(ta != td);
}

// ---------------------------------------------------------------- success and errors

#[test]
fn success_on_hand_placed_states() {
    let env = arm();
    let p = env.params();
    let mut x = [0.0; DX];
    for m in 0..2 {
        x[layout::EE + 3 * m..layout::EE + 3 * m + 3].copy_from_slice(&p.targets[m]);
    }
    assert_eq!(env.goal_error(&x), 0.0);
    assert!(env.is_success(&x));
    // Point 0 moved 0.07 m sideways: fails.
    x[layout::EE] += 0.07;
    assert!((env.goal_error(&x) - 0.07).abs() < 1e-12);
    assert!(!env.is_success(&x));
    // Both points 0.04 m off along z: norm 0.0566 < 0.06 succeeds; 0.045 (0.0636) fails.
    x[layout::EE] -= 0.07;
    x[layout::EE + 2] += 0.04;
    x[layout::EE + 5] += 0.04;
    assert!(env.is_success(&x));
    x[layout::EE + 2] += 0.005;
    x[layout::EE + 5] += 0.005;
    assert!(!env.is_success(&x));
    // The threshold is a parameter.
    let loose = PegArm::new(PegParams {
        success_threshold: 0.1,
        ..PegParams::default()
    })
    .unwrap();
    assert!(loose.is_success(&x));
    // Wrong-length states never succeed.
    assert!(!env.is_success(&x[..DX - 1]));
    assert!(env.goal_error(&x[..DX - 1]).is_nan());
}

#[test]
fn bad_actions_are_errors_and_leave_the_state_unchanged() {
    let mut env = arm();
    assert_eq!(env.step(&[0.0; DU]), Err(SimError::NotReset));
    let mut x = [0.0; DX];
    assert_eq!(env.observe(&mut x), Err(SimError::NotReset));
    env.reset(&[0.0, 0.0]).unwrap();
    env.step(&[1.0; DU]).unwrap();
    let before = observe(&env);
    assert_eq!(
        env.step(&[0.0; DU - 1]),
        Err(SimError::ActionLength {
            expected: DU,
            got: DU - 1
        })
    );
    assert_eq!(
        env.step(&[0.0; DU + 1]),
        Err(SimError::ActionLength {
            expected: DU,
            got: DU + 1
        })
    );
    let mut u = [0.0; DU];
    u[3] = f64::NAN;
    assert!(matches!(
        env.step(&u),
        Err(SimError::NonFiniteAction { index: 3, .. })
    ));
    u[3] = f64::INFINITY;
    assert!(matches!(
        env.step(&u),
        Err(SimError::NonFiniteAction { index: 3, .. })
    ));
    let after = observe(&env);
    assert!(before.map(f64::to_bits) == after.map(f64::to_bits));
    // Bad conditions and state buffers.
    assert!(matches!(
        env.reset(&[0.0]),
        Err(SimError::ConditionLength {
            expected: 2,
            got: 1,
            ..
        })
    ));
    assert!(matches!(
        env.reset(&[0.0, f64::NAN]),
        Err(SimError::NonFiniteCondition { index: 1, .. })
    ));
    assert!(matches!(
        env.observe(&mut [0.0; DX - 1]),
        Err(SimError::StateLength { expected: DX, .. })
    ));
    // A huge but finite torque is clipped (the actuator's physics), not an error.
    env.step(&[1e9; DU]).unwrap();
}

#[test]
fn torques_beyond_the_limit_are_clipped() {
    // Truth: the actuator saturates, so 1e4 N·m and the limit (100 N·m) give the same motion.
    let mut a = arm();
    let mut b = arm();
    a.reset(&[0.0, 0.0]).unwrap();
    b.reset(&[0.0, 0.0]).unwrap();
    let mut u = [0.0; DU];
    u[1] = 1e4;
    a.step(&u).unwrap();
    u[1] = 100.0;
    b.step(&u).unwrap();
    assert!(observe(&a).map(f64::to_bits) == observe(&b).map(f64::to_bits));
}

#[test]
fn the_environment_can_move_to_another_thread() {
    fn assert_send<T: Send>() {}
    assert_send::<PegArm>();
    let mut env = arm();
    env.reset(&[0.0, 0.0]).unwrap();
    let x = std::thread::spawn(move || {
        env.step(&[1.0; DU]).unwrap();
        observe(&env)
    })
    .join()
    .unwrap();
    assert!(x[layout::QD] > 0.0);
}

#[test]
fn validate_rejects_out_of_range_values_naming_the_key() {
    let ok = PegParams::default();
    ok.validate().unwrap();
    assert_eq!(ok.control_dt(), 0.05);
    let cases: Vec<(&str, PegParams)> = vec![
        (
            "physics_dt",
            PegParams {
                physics_dt: 0.0,
                ..ok.clone()
            },
        ),
        (
            "substeps",
            PegParams {
                substeps: 0,
                ..ok.clone()
            },
        ),
        ("torque_limit[3]", {
            let mut p = ok.clone();
            p.torque_limit[3] = -1.0;
            p
        }),
        ("damping[2]", {
            let mut p = ok.clone();
            p.damping[2] = f64::NAN;
            p
        }),
        ("joint_ranges[1]", {
            let mut p = ok.clone();
            p.joint_ranges[1] = [1.0, 0.0];
            p
        }),
        ("joint_ranges[4]", {
            let mut p = ok.clone();
            p.joint_ranges[4] = [0.0, f64::INFINITY];
            p
        }),
        ("x0_q[3]", {
            let mut p = ok.clone();
            p.x0_q[3] = 0.5;
            p
        }),
        ("link_masses[5]", {
            let mut p = ok.clone();
            p.link_masses[5] = 0.0;
            p
        }),
        ("link_inertias[6][1]", {
            let mut p = ok.clone();
            p.link_inertias[6][1] = -1.0;
            p
        }),
        (
            "upper_arm_length",
            PegParams {
                upper_arm_length: -0.4,
                ..ok.clone()
            },
        ),
        (
            "hole_half_width",
            PegParams {
                hole_half_width: 0.0,
                ..ok.clone()
            },
        ),
        (
            "peg_radius",
            PegParams {
                peg_radius: 0.031,
                ..ok.clone()
            },
        ),
        (
            "hole_floor_z",
            PegParams {
                hole_floor_z: -0.3,
                ..ok.clone()
            },
        ),
        (
            "success_threshold",
            PegParams {
                success_threshold: 0.0,
                ..ok.clone()
            },
        ),
        ("conditions[1][0]", {
            let mut p = ok.clone();
            p.conditions[1][0] = f64::INFINITY;
            p
        }),
        (
            "conditions",
            PegParams {
                conditions: vec![],
                ..ok.clone()
            },
        ),
    ];
    for (key, p) in cases {
        let err = p.validate().expect_err(key);
        assert_eq!(err.key, key, "{err}");
        let err = PegArm::new(p).err().expect("new validates");
        assert_eq!(err.key, key);
    }
}

/// The reference's guide strips (`guide_tilt`, with its wider hole): a scripted insertion still
/// reaches the floor, and full-torque sideways pushes at the floor keep the peg's bottom end
/// within the gap the strips leave there (1.5 mm each side), where the same hole without them
/// lets it go to its walls (5 mm).
#[test]
fn guide_strips_narrow_the_hole_towards_its_floor() {
    let bottom_offset = |guides: bool| {
        let p = PegParams {
            hole_half_width: 0.033,
            guide_tilt: if guides { 0.05 } else { 0.0 },
            ..PegParams::default()
        };
        let mut env = PegArm::new(p.clone()).expect("valid");
        let base = p.conditions[0];
        let (x, _) = scripted_insertion(&mut env, base);
        assert!(env.is_success(&x), "guides {guides}: insertion failed");
        let (q_in, qd_in) = (q_of(&x), qd_of(&x));
        let [hx, hy] = p.hole_center;
        let mut worst: f64 = 0.0;
        for dir in [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]] {
            env.reset_to_joints(&base, &q_in, &qd_in).unwrap();
            for _ in 0..40 {
                let u = push_torques(&p, base, &observe(&env), [dir[0], dir[1], -0.5], 1.0);
                env.step(&u).unwrap();
                let b = &observe(&env)[layout::EE..layout::EE + 3];
                worst = worst.max((b[0] - hx).abs().max((b[1] - hy).abs()));
            }
        }
        (worst, p)
    };
    let (with, p) = bottom_offset(true);
    let (without, _) = bottom_offset(false);
    let gap = p.guide_gap_at_floor() - p.peg_radius;
    println!(
        "bottom end off the hole's centre under pushes: {:.2} mm with guides (gap {:.2} mm), {:.2} mm without",
        with * 1e3,
        gap * 1e3,
        without * 1e3
    );
    assert!((gap - 0.0015).abs() < 2e-4, "the reference's 1.5 mm: {gap}");
    assert!(with <= gap + 1e-3, "{with} past the guides' gap {gap}");
    assert!(
        without > gap + 2e-3,
        "without guides the push should reach further: {without}"
    );
}

#[test]
fn a_guide_tilt_that_closes_the_hole_is_refused() {
    let p = PegParams {
        guide_tilt: 0.2,
        ..PegParams::default()
    };
    let e = PegArm::new(p).err().expect("refused").to_string();
    assert!(e.contains("guide_tilt") && e.contains("peg_radius"), "{e}");
}
