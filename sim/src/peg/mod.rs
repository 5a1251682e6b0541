//! The 7-DOF peg-insertion arm (docs/design.md §3, §8): a torque-controlled PR2-like arm in
//! rapier3d that must bring a peg from its initial pose into a hole in a table.
//!
//! - [`params`]: [`PegParams`], every number of the environment, with validation.
//! - [`kinematics`]: analytic forward kinematics of the end-effector points (f64, no rapier)
//!   with Jacobian and Hessian, for costs and for checking the simulator.
//! - `build`: the rapier scene (multibody chain, peg collider, table with a hole).
//!
//! State x (dX = 26): `[q (7), q̇ (7), p (6), ṗ (6)]`, where p stacks the peg's bottom end
//! (point 0, target `[0, 0.3, -0.5]`) and top end (point 1, target `[0, 0.3, -0.2]`) in world
//! coordinates. q and q̇ are read from the simulator; p and ṗ = J(q) q̇ are computed from them
//! with [`kinematics`] in f64 (they agree with the simulated body poses to f32 precision).
//! Action u (dU = 7): joint torques in N·m, clipped to ±[`PegParams::torque_limit`].
//! Condition: the arm base's `[x, y]` offset in metres.
//!
//! Physics: gravity 0; 5 substeps of 0.01 s per control step; revolute multibody joints (a
//! reduced-coordinate chain) with per-DoF damping and armature from the parameters; the
//! torques act as real joint torques (+τ·axis on the child link, −τ·axis on the parent, forces
//! and torques cleared every substep). Only the peg collides, frictionlessly, with a table whose
//! square hole is built from cuboids; contacts against it use `contact_natural_frequency` /
//! `contact_damping_ratio` and no contact recycling, so that a full-torque push keeps the peg
//! within the 3 mm clearance (to < 1 mm, see `sim/tests/peg.rs`).
//!
//! Choices beyond docs/design.md: the base sits at `base_position` (default y = -0.188, the PR2's
//! right shoulder, which reproduces the measured x0 peg position of §8); the peg's edges are
//! rounded by `peg_edge_radius` (2 mm) because rapier's sharp cylinder let full-torque pushes
//! sink it up to 25 mm into the hole's floor; the table (4 m square) is wider than the arm's
//! reach, so the peg cannot be pushed round its edge. Every reset rebuilds the rapier world, so
//! nothing of an earlier episode (contacts, warm starts) leaks into the next.

mod build;
pub mod kinematics;
pub mod params;

pub use params::{NUM_JOINTS, PegParams};

use crate::env::{Dims, Environment, SimError, check_action, check_condition, check_state_len};
use crate::params::ParamError;
use build::Scene;

/// State dimension dX.
pub const DX: usize = 26;
/// Action dimension dU.
pub const DU: usize = NUM_JOINTS;

/// Offsets of the blocks of the state vector.
pub mod layout {
    /// Joint angles, 7 entries.
    pub const Q: usize = 0;
    /// Joint velocities, 7 entries.
    pub const QD: usize = 7;
    /// End-effector points (bottom end, top end), 6 entries.
    pub const EE: usize = 14;
    /// End-effector point velocities, 6 entries.
    pub const EE_VEL: usize = 20;
}

/// A rigid-body pose as plain numbers: translation and row-major rotation matrix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyPose {
    /// World position of the body frame's origin.
    pub translation: [f64; 3],
    /// Rotation matrix; its columns are the body's x, y, z axes in world coordinates.
    pub rotation: [[f64; 3]; 3],
}

impl BodyPose {
    fn from_rapier(p: &rapier3d::math::Pose) -> Self {
        let m = rapier3d::glamx::Mat3::from_quat(p.rotation);
        let mut rotation = [[0.0; 3]; 3];
        for (c, col) in [m.x_axis, m.y_axis, m.z_axis].iter().enumerate() {
            rotation[0][c] = f64::from(col.x);
            rotation[1][c] = f64::from(col.y);
            rotation[2][c] = f64::from(col.z);
        }
        Self {
            translation: [
                f64::from(p.translation.x),
                f64::from(p.translation.y),
                f64::from(p.translation.z),
            ],
            rotation,
        }
    }
}

/// The peg-insertion arm environment. [`Environment::reset`] rebuilds the rapier world from
/// scratch, so the same condition and actions give a bitwise identical trajectory whatever ran
/// before.
pub struct PegArm {
    params: PegParams,
    scene: Option<Scene>,
    base: [f64; 2],
    state: [f64; DX],
}

impl PegArm {
    /// Creates the environment after validating `params` (the only failure). The arm is not
    /// placed yet: call [`Environment::reset`] before stepping or observing.
    pub fn new(params: PegParams) -> Result<PegArm, ParamError> {
        params.validate()?;
        Ok(PegArm {
            params,
            scene: None,
            base: [0.0; 2],
            state: [0.0; DX],
        })
    }

    /// The parameters this environment was built with.
    pub fn params(&self) -> &PegParams {
        &self.params
    }

    /// The training conditions of the parameters (Table I base offsets).
    pub fn conditions(&self) -> &[[f64; 2]] {
        &self.params.conditions
    }

    /// Resets to condition `condition` (base offset `[x, y]`) with arbitrary joint angles `q`
    /// and velocities `qd` instead of x0 (for tests, scripted starts and evaluation from a
    /// given state). Non-finite entries are a `NonFiniteCondition` error whose index counts
    /// on from the condition (2 + i for `q[i]`, 9 + i for `qd[i]`). Angles outside a joint's
    /// range are accepted; the (soft) joint limit then pushes them back.
    pub fn reset_to_joints(
        &mut self,
        condition: &[f64],
        q: &[f64; NUM_JOINTS],
        qd: &[f64; NUM_JOINTS],
    ) -> Result<(), SimError> {
        check_condition(condition, 2, "base offset [x, y] in metres")?;
        let joint_state = q.iter().chain(qd.iter());
        if let Some((i, &value)) = joint_state.enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(SimError::NonFiniteCondition {
                index: 2 + i,
                value,
            });
        }
        let base = [condition[0], condition[1]];
        self.scene = Some(Scene::build(&self.params, base, q, qd));
        self.base = base;
        self.refresh_state()
    }

    /// World poses of the seven link bodies as the simulator holds them (f32 precision), in
    /// the frames of [`kinematics::link_frames`]. `None` before the first reset.
    pub fn link_poses(&self) -> Option<[BodyPose; NUM_JOINTS]> {
        let scene = self.scene.as_ref()?;
        Some(std::array::from_fn(|i| {
            BodyPose::from_rapier(&scene.link_pose(i))
        }))
    }

    /// World pose of the peg collider as the simulator holds it; its local y axis is the peg
    /// axis (parry cylinders lie along y), pointing from the bottom end to the top end.
    pub fn peg_pose(&self) -> Option<BodyPose> {
        let scene = self.scene.as_ref()?;
        Some(BodyPose::from_rapier(&scene.peg_pose()))
    }

    /// The simulator's mass of each link body, kg (link 7 includes the peg). Valid after the
    /// first step (rapier computes mass properties lazily).
    pub fn link_masses(&self) -> Option<[f64; NUM_JOINTS]> {
        let scene = self.scene.as_ref()?;
        Some(std::array::from_fn(|i| f64::from(scene.link_mass(i))))
    }

    /// Euclidean norm of the stacked 6-vector (end-effector points − targets) of state `x`.
    fn distance(&self, x: &[f64]) -> f64 {
        let t = &self.params.targets;
        let mut sq = 0.0;
        for k in 0..6 {
            let d = x[layout::EE + k] - t[k / 3][k % 3];
            sq += d * d;
        }
        sq.sqrt()
    }

    /// Reads q, q̇ from the simulator and recomputes the cached state vector.
    fn refresh_state(&mut self) -> Result<(), SimError> {
        let scene = self.scene.as_ref().ok_or(SimError::NotReset)?;
        let mut q = [0.0; NUM_JOINTS];
        let mut qd = [0.0; NUM_JOINTS];
        scene.joint_state(&mut q, &mut qd);
        let (points, jac) = kinematics::points_and_jacobian(&self.params, self.base, &q);
        let mut x = [0.0; DX];
        x[layout::Q..layout::Q + NUM_JOINTS].copy_from_slice(&q);
        x[layout::QD..layout::QD + NUM_JOINTS].copy_from_slice(&qd);
        x[layout::EE..layout::EE + 6].copy_from_slice(&points);
        for (r, row) in jac.iter().enumerate() {
            x[layout::EE_VEL + r] = row.iter().zip(&qd).map(|(j, v)| j * v).sum();
        }
        if let Some((index, &value)) = x.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            // A blown-up world is useless: require a reset.
            self.scene = None;
            return Err(SimError::NonFiniteState { index, value });
        }
        self.state = x;
        Ok(())
    }
}

impl Environment for PegArm {
    fn dims(&self) -> Dims {
        Dims {
            dx: DX,
            du: DU,
            horizon: self.params.horizon,
            dt: self.params.control_dt(),
        }
    }

    fn condition_len(&self) -> usize {
        2
    }

    /// Rebuilds the world with the base at `condition = [x, y]` and the arm at x0, at rest.
    fn reset(&mut self, condition: &[f64]) -> Result<(), SimError> {
        let q0 = self.params.x0_q;
        self.reset_to_joints(condition, &q0, &[0.0; NUM_JOINTS])
    }

    /// One control step: `substeps` physics steps with the clipped torques held constant.
    /// A wrong-length or non-finite `u` is an error and leaves the state unchanged. A
    /// non-finite simulated state is an error after which the environment needs a reset.
    fn step(&mut self, u: &[f64]) -> Result<(), SimError> {
        check_action(u, DU)?;
        let scene = self.scene.as_mut().ok_or(SimError::NotReset)?;
        let mut tau = [0.0f32; NUM_JOINTS];
        for i in 0..NUM_JOINTS {
            let lim = self.params.torque_limit[i];
            tau[i] = u[i].clamp(-lim, lim) as f32;
        }
        for _ in 0..self.params.substeps {
            scene.substep(&tau);
        }
        crate::counter::count_step();
        self.refresh_state()
    }

    /// Writes the state; `NotReset` before the first reset (or after a blow-up).
    fn observe(&self, x: &mut [f64]) -> Result<(), SimError> {
        check_state_len(x, DX)?;
        if self.scene.is_none() {
            return Err(SimError::NotReset);
        }
        x.copy_from_slice(&self.state);
        Ok(())
    }

    /// `goal_error(x) < success_threshold` (false for a state of the wrong length).
    fn is_success(&self, x: &[f64]) -> bool {
        x.len() == DX && self.distance(x) < self.params.success_threshold
    }

    /// Norm of the stacked 6-vector (end-effector points − targets), metres; NaN for a state
    /// of the wrong length.
    fn goal_error(&self, x: &[f64]) -> f64 {
        if x.len() != DX {
            return f64::NAN;
        }
        self.distance(x)
    }
}
