//! Analytic forward kinematics of the arm in f64, written from the joint axes and link offsets
//! alone (no rapier), so that tests can check it against the simulator's body poses.
//!
//! Frames: link i (i = 0..7, joint i moves it) has its origin at joint i and its rotation
//! `R_i = R_{i-1} · Rot(a_i, q_i)`, where `a_i` is the joint's axis in the parent frame
//! ([`JOINT_AXES`]: pan z, lift y, upper-arm roll x, elbow flex y, forearm roll x, wrist flex y,
//! wrist roll x); at q = 0 every link frame is aligned with the world. Joint i's origin is
//! `o_i = o_{i-1} + R_{i-1} · d_i` with the offsets of [`joint_offsets`]. The peg's centre (the
//! tool point) is `o_6 + R_6 · (tool_length, 0, 0)` and the peg runs along `R_6`'s z axis;
//! end-effector point 0 is its bottom end (local z = -peg_length/2), point 1 its top end.

use nalgebra::{Matrix3, Rotation3, Vector3};

use super::params::{NUM_JOINTS, PegParams};

/// 3-vector.
pub type Vec3 = Vector3<f64>;
/// 3 × 3 matrix (indexed `m[(row, column)]`).
pub type Mat3 = Matrix3<f64>;

/// Joint axes in the parent link's frame (also in the link's own frame).
pub const JOINT_AXES: [[f64; 3]; NUM_JOINTS] = [
    [0.0, 0.0, 1.0],
    [0.0, 1.0, 0.0],
    [1.0, 0.0, 0.0],
    [0.0, 1.0, 0.0],
    [1.0, 0.0, 0.0],
    [0.0, 1.0, 0.0],
    [1.0, 0.0, 0.0],
];

/// Offset of joint i's origin in the frame of link i-1 (joint 0's offset is relative to the
/// base position).
pub fn joint_offsets(p: &PegParams) -> [Vec3; NUM_JOINTS] {
    [
        Vec3::zeros(),
        Vec3::new(p.shoulder_offset, 0.0, 0.0),
        Vec3::zeros(),
        Vec3::new(p.upper_arm_length, 0.0, 0.0),
        Vec3::zeros(),
        Vec3::new(p.forearm_length, 0.0, 0.0),
        Vec3::zeros(),
    ]
}

/// World position of the arm base (the shoulder-pan joint) for condition offset `base`.
pub fn base_world(p: &PegParams, base: [f64; 2]) -> Vec3 {
    Vec3::new(
        p.base_position[0] + base[0],
        p.base_position[1] + base[1],
        p.base_position[2],
    )
}

/// Poses of every link frame in world coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkFrames {
    /// Origin of link i (the position of joint i).
    pub origins: [Vec3; NUM_JOINTS],
    /// Rotation of link i (columns are the link's x, y, z axes in world coordinates).
    pub rotations: [Rotation3<f64>; NUM_JOINTS],
    /// World direction of joint i's axis.
    pub axes: [Vec3; NUM_JOINTS],
    /// World position of the peg's centre (the tool point).
    pub tool: Vec3,
}

/// The two end-effector points (peg bottom, peg top), stacked, with derivatives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EePoints {
    /// `[p0x, p0y, p0z, p1x, p1y, p1z]` in world coordinates.
    pub points: [f64; 6],
    /// `jac[i][j] = ∂ points[i] / ∂ q_j`.
    pub jac: [[f64; NUM_JOINTS]; 6],
    /// `hess[i][j][k] = ∂² points[i] / ∂q_j ∂q_k` (symmetric in j, k).
    pub hess: [[[f64; NUM_JOINTS]; NUM_JOINTS]; 6],
}

/// Rotation by `angle` about the unit vector `axis` (Rodrigues' formula, written out so that
/// every entry is the same sum of products as before nalgebra).
pub fn axis_angle(axis: [f64; 3], angle: f64) -> Mat3 {
    let [x, y, z] = axis;
    let (s, c) = angle.sin_cos();
    let t = 1.0 - c;
    Mat3::new(
        c + x * x * t,
        x * y * t - z * s,
        x * z * t + y * s,
        y * x * t + z * s,
        c + y * y * t,
        y * z * t - x * s,
        z * x * t - y * s,
        z * y * t + x * s,
        c + z * z * t,
    )
}

/// World poses of all link frames, the joint axes and the tool point at joint angles `q`.
pub fn link_frames(params: &PegParams, base: [f64; 2], q: &[f64; NUM_JOINTS]) -> LinkFrames {
    let offsets = joint_offsets(params);
    let mut rot = Mat3::identity();
    let mut origin = base_world(params, base);
    let mut frames = LinkFrames {
        origins: [Vec3::zeros(); NUM_JOINTS],
        rotations: [Rotation3::identity(); NUM_JOINTS],
        axes: [Vec3::zeros(); NUM_JOINTS],
        tool: Vec3::zeros(),
    };
    for i in 0..NUM_JOINTS {
        origin += rot * offsets[i];
        frames.axes[i] = rot * Vec3::from(JOINT_AXES[i]);
        rot *= axis_angle(JOINT_AXES[i], q[i]);
        frames.origins[i] = origin;
        frames.rotations[i] = Rotation3::from_matrix_unchecked(rot);
    }
    frames.tool = origin + rot * Vec3::new(params.tool_length, 0.0, 0.0);
    frames
}

/// The two peg end points from the link frames: `[bottom, top]`.
pub fn peg_ends(params: &PegParams, frames: &LinkFrames) -> [Vec3; 2] {
    let z: Vec3 = frames.rotations[NUM_JOINTS - 1].matrix().column(2).into();
    let h = 0.5 * params.peg_length;
    [frames.tool - z * h, frames.tool + z * h]
}

/// Points and Jacobian only (what the environment needs every step).
pub(crate) fn points_and_jacobian(
    params: &PegParams,
    base: [f64; 2],
    q: &[f64; NUM_JOINTS],
) -> ([f64; 6], [[f64; NUM_JOINTS]; 6]) {
    let frames = link_frames(params, base, q);
    let ends = peg_ends(params, &frames);
    let mut points = [0.0; 6];
    let mut jac = [[0.0; NUM_JOINTS]; 6];
    for (m, p) in ends.iter().enumerate() {
        points[3 * m..3 * m + 3].copy_from_slice(p.as_slice());
        for (j, (axis, origin)) in frames.axes.iter().zip(&frames.origins).enumerate() {
            let col = axis.cross(&(p - origin));
            for (row, v) in jac[3 * m..3 * m + 3].iter_mut().zip(col.iter()) {
                row[j] = *v;
            }
        }
    }
    (points, jac)
}

/// Forward kinematics of the two end-effector points for joint angles `q` and condition base
/// offset `base`, with the Jacobian and the Hessian.
///
/// For a revolute chain `∂p/∂q_j = a_j × (p − o_j)` and, for j ≤ k,
/// `∂²p/∂q_j∂q_k = a_j × (a_k × (p − o_k))` (axes `a`, joint origins `o`, world frame).
pub fn ee_points(params: &PegParams, base: [f64; 2], q: &[f64; NUM_JOINTS]) -> EePoints {
    let frames = link_frames(params, base, q);
    let ends = peg_ends(params, &frames);
    let mut out = EePoints {
        points: [0.0; 6],
        jac: [[0.0; NUM_JOINTS]; 6],
        hess: [[[0.0; NUM_JOINTS]; NUM_JOINTS]; 6],
    };
    for (m, p) in ends.iter().enumerate() {
        out.points[3 * m..3 * m + 3].copy_from_slice(p.as_slice());
        for k in 0..NUM_JOINTS {
            let lever = p - frames.origins[k];
            let col = frames.axes[k].cross(&lever);
            for (row, v) in out.jac[3 * m..3 * m + 3].iter_mut().zip(col.iter()) {
                row[k] = *v;
            }
            for (j, axis) in frames.axes.iter().enumerate().take(k + 1) {
                let h = axis.cross(&col);
                for (block, v) in out.hess[3 * m..3 * m + 3].iter_mut().zip(h.iter()) {
                    block[j][k] = *v;
                    block[k][j] = *v;
                }
            }
        }
    }
    out
}
