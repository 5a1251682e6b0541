//! The rapier3d scene: a fixed base, seven dynamic links joined by revolute multibody joints
//! (a reduced-coordinate chain), the peg collider on the last link, and a fixed table with a
//! square hole built from cuboid colliders (four walls and a floor).
//!
//! Only the peg and the table have colliders: the links carry their mass as additional mass
//! properties, the peg collides only with the table (interaction groups), and all contacts are
//! frictionless (MuJoCo `condim=1` in the [GPS] model).

use rapier3d::prelude::*;

use nalgebra::Rotation3;

use super::kinematics::{self, JOINT_AXES};
use super::params::{GUIDE_HALF_EXTENTS, GUIDE_HEIGHT, GUIDE_OFFSET, NUM_JOINTS, PegParams};

/// Collision group of the peg.
const PEG_GROUP: Group = Group::GROUP_1;
/// Collision group of the table (walls and floor of the hole).
const TABLE_GROUP: Group = Group::GROUP_2;
/// Thickness of the table slab under the hole floor, m.
const FLOOR_THICKNESS: f64 = 0.1;

fn v3(v: impl Into<[f64; 3]>) -> Vector {
    let v: [f64; 3] = v.into();
    Vector::new(v[0] as f32, v[1] as f32, v[2] as f32)
}

/// A rotation matrix (columns = frame axes) as a quaternion.
fn quat(r: &Rotation3<f64>) -> Rotation {
    let m = r.matrix();
    let col = |c: usize| glamx::Vec3::new(m[(0, c)] as f32, m[(1, c)] as f32, m[(2, c)] as f32);
    let cols = glamx::Mat3::from_cols(col(0), col(1), col(2));
    Rotation::from_mat3(&cols).normalize()
}

/// The simulated world and the handles into it.
pub(crate) struct Scene {
    pub world: PhysicsWorld,
    /// The links, in joint order (link i is moved by joint i).
    pub links: [RigidBodyHandle; NUM_JOINTS],
    /// The multibody joints (handle i joins link i-1, or the base, to link i).
    pub joints: [MultibodyJointHandle; NUM_JOINTS],
    /// Index of each joint's link inside the multibody.
    pub link_ids: [usize; NUM_JOINTS],
    /// Index of each joint's degree of freedom in the multibody's generalized vectors.
    pub dofs: [usize; NUM_JOINTS],
    /// The peg collider (on link 7).
    pub peg: ColliderHandle,
    /// Joint axes in the link frames, f32.
    axes: [Vector; NUM_JOINTS],
}

impl Scene {
    /// Builds the world with the arm base at condition offset `base` and the joints at angles
    /// `q` with velocities `qd`. The parameters must have been validated.
    pub fn build(
        params: &PegParams,
        base: [f64; 2],
        q: &[f64; NUM_JOINTS],
        qd: &[f64; NUM_JOINTS],
    ) -> Scene {
        let mut world = new_world(params);
        build_table(params, &mut world);
        let (links, joints) = build_arm(params, base, q, &mut world);
        let peg = attach_peg(params, links[NUM_JOINTS - 1], &mut world);
        let (link_ids, dofs) = init_joints(params, joints[0], q, qd, &mut world);
        Scene {
            world,
            links,
            joints,
            link_ids,
            dofs,
            peg,
            axes: JOINT_AXES.map(v3),
        }
    }

    /// Advances one physics substep with joint torques `tau` (already clipped): +τ·axis on
    /// each joint's child link and −τ·axis on its parent, so the multibody maps exactly τ onto
    /// that joint's DoF. Forces and torques are cleared first (rapier keeps them otherwise).
    pub fn substep(&mut self, tau: &[f32; NUM_JOINTS]) {
        let bodies = &mut self.world.bodies;
        for &h in &self.links {
            let rb = &mut bodies[h];
            rb.reset_forces(false);
            rb.reset_torques(false);
        }
        for i in 0..NUM_JOINTS {
            let child = &mut bodies[self.links[i]];
            let torque = (*child.rotation() * self.axes[i]) * tau[i];
            child.add_torque(torque, true);
            if i > 0 {
                bodies[self.links[i - 1]].add_torque(-torque, true);
            }
        }
        self.world.step();
    }

    /// The joint angles and velocities.
    pub fn joint_state(&self, q: &mut [f64; NUM_JOINTS], qd: &mut [f64; NUM_JOINTS]) {
        let (mb, _) = self
            .world
            .multibody_joints
            .get(self.joints[0])
            // Invariant: the joints are never removed.
            .expect("joint 0 exists");
        let vel = mb.generalized_velocity();
        for i in 0..NUM_JOINTS {
            // Invariant: link ids were read from this multibody at build time.
            let link = mb.link(self.link_ids[i]).expect("link exists");
            // A revolute joint's free coordinate is its angular x (index 3 of 6).
            q[i] = f64::from(link.joint().coords()[3]);
            qd[i] = f64::from(vel[self.dofs[i]]);
        }
    }

    /// World pose of link i's rigid body.
    pub fn link_pose(&self, i: usize) -> Pose {
        *self.world.bodies[self.links[i]].position()
    }

    /// World pose of the peg collider (its local y axis is the peg axis).
    pub fn peg_pose(&self) -> Pose {
        *self.world.colliders[self.peg].position()
    }

    /// Mass of link i's rigid body as rapier sees it (valid after the first substep).
    pub fn link_mass(&self, i: usize) -> f32 {
        self.world.bodies[self.links[i]].mass()
    }
}

/// Mass properties of the peg as the nominal solid cylinder (density × π r² L), in the
/// collider's frame (axis along y). Set explicitly because parry computes a round cylinder's
/// mass from its core only.
fn peg_mass_properties(params: &PegParams) -> MassProperties {
    let (r, l) = (params.peg_radius, params.peg_length);
    let m = params.peg_density * std::f64::consts::PI * r * r * l;
    let axial = 0.5 * m * r * r;
    let perp = m * (3.0 * r * r + l * l) / 12.0;
    MassProperties::new(
        Vector::ZERO,
        m as f32,
        Vector::new(perp as f32, axial as f32, perp as f32),
    )
}

/// An empty world with the parameters' substep, solver iterations, contact softness and
/// recycling, and gravity.
fn new_world(params: &PegParams) -> PhysicsWorld {
    let integration_parameters = IntegrationParameters {
        dt: params.physics_dt as f32,
        num_solver_iterations: params.solver_iterations,
        static_contact_softness: SpringCoefficients::new(
            params.contact_natural_frequency as f32,
            params.contact_damping_ratio as f32,
        ),
        contact_recycling: params.contact_recycling,
        ..IntegrationParameters::default()
    };
    PhysicsWorld {
        gravity: v3(params.gravity),
        integration_parameters,
        ..PhysicsWorld::default()
    }
}

/// The arm: a fixed base at condition offset `base` and the seven links joined by revolute
/// multibody joints, placed at the pose of the angles `q` (the multibody's forward kinematics
/// in [`init_joints`] overwrites these poses with the same values).
fn build_arm(
    params: &PegParams,
    base: [f64; 2],
    q: &[f64; NUM_JOINTS],
    world: &mut PhysicsWorld,
) -> (
    [RigidBodyHandle; NUM_JOINTS],
    [MultibodyJointHandle; NUM_JOINTS],
) {
    let frames = kinematics::link_frames(params, base, q);
    let base_body = world
        .bodies
        .insert(RigidBodyBuilder::fixed().translation(v3(kinematics::base_world(params, base))));
    let offsets = kinematics::joint_offsets(params);
    let mut links = [base_body; NUM_JOINTS];
    let mut joints = Vec::with_capacity(NUM_JOINTS);
    let mut parent = base_body;
    for i in 0..NUM_JOINTS {
        let mprops = MassProperties::new(
            v3(params.link_coms[i]),
            params.link_masses[i] as f32,
            v3(params.link_inertias[i]),
        );
        let body = RigidBodyBuilder::dynamic()
            .pose(Pose::from_parts(
                v3(frames.origins[i]),
                quat(&frames.rotations[i]),
            ))
            .additional_mass_properties(mprops)
            .can_sleep(false);
        let link = world.bodies.insert(body);
        let mut joint = RevoluteJointBuilder::new(v3(JOINT_AXES[i]))
            .local_anchor1(v3(offsets[i]))
            .local_anchor2(Vector::ZERO)
            .contacts_enabled(false);
        if params.is_limited(i) {
            let [lo, hi] = params.joint_ranges[i];
            joint = joint.limits([lo as f32, hi as f32]);
        }
        let handle = world
            .multibody_joints
            .insert(parent, link, joint, true)
            // Invariant: `link` is a fresh body, so the chain never closes a loop.
            .expect("a fresh link always joins the chain");
        joints.push(handle);
        links[i] = link;
        parent = link;
    }
    // Invariant: exactly NUM_JOINTS joints were pushed above.
    let joints: [MultibodyJointHandle; NUM_JOINTS] = joints.try_into().expect("7 joints");
    (links, joints)
}

/// The peg collider on link `last`: a cylinder (parry's cylinders lie along y) turned onto the
/// tool z axis, its edges rounded by `peg_edge_radius` (outer length and radius stay the
/// nominal ones).
fn attach_peg(
    params: &PegParams,
    last: RigidBodyHandle,
    world: &mut PhysicsWorld,
) -> ColliderHandle {
    let peg_pose = Pose::from_parts(
        Vector::new(params.tool_length as f32, 0.0, 0.0),
        Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2),
    );
    let half = (0.5 * params.peg_length) as f32;
    let radius = params.peg_radius as f32;
    let edge = params.peg_edge_radius as f32;
    let peg_shape = if edge > 0.0 {
        ColliderBuilder::round_cylinder(half - edge, radius - edge, edge)
    } else {
        ColliderBuilder::cylinder(half, radius)
    };
    world.colliders.insert_with_parent(
        contact(
            peg_shape
                .position(peg_pose)
                .mass_properties(peg_mass_properties(params)),
            PEG_GROUP,
            TABLE_GROUP,
        ),
        last,
        &mut world.bodies,
    )
}

/// Fixes the multibody's root (`first` is its first joint), sets the joint angles `q`,
/// velocities `qd`, damping and armature, and updates the link poses. Returns each joint's
/// link index inside the multibody and its degree of freedom.
fn init_joints(
    params: &PegParams,
    first: MultibodyJointHandle,
    q: &[f64; NUM_JOINTS],
    qd: &[f64; NUM_JOINTS],
    world: &mut PhysicsWorld,
) -> ([usize; NUM_JOINTS], [usize; NUM_JOINTS]) {
    let mut link_ids = [0; NUM_JOINTS];
    let mut dofs = [0; NUM_JOINTS];
    let (mb, _) = world
        .multibody_joints
        .get_mut(first)
        // Invariant: the handle was just returned by `insert`.
        .expect("joint 0 exists");
    // Resolves the fixed root (until then the multibody counts 6 extra free DoFs).
    mb.forward_kinematics(&world.bodies, true);
    debug_assert_eq!(mb.ndofs(), NUM_JOINTS);
    for (i, link) in mb.links().skip(1).enumerate() {
        link_ids[i] = link.link_id();
        dofs[i] = link.assembly_id();
    }
    let mut disp = [0.0f32; NUM_JOINTS];
    for i in 0..NUM_JOINTS {
        disp[dofs[i]] = q[i] as f32;
    }
    mb.apply_displacements(&disp);
    for i in 0..NUM_JOINTS {
        mb.damping_mut()[dofs[i]] = params.damping[i] as f32;
        mb.armature_mut()[dofs[i]] = params.armature as f32;
        mb.generalized_velocity_mut()[dofs[i]] = qd[i] as f32;
    }
    mb.forward_kinematics(&world.bodies, true);
    mb.update_rigid_bodies(&mut world.bodies, true);
    (link_ids, dofs)
}

/// The table: a floor slab under the hole and four walls around it, all on one fixed body,
/// and with `guide_tilt` > 0 four guide strips inside the hole, one at the middle of each wall,
/// their tops leaning outward by the tilt (the reference's g1–g4).
fn build_table(params: &PegParams, world: &mut PhysicsWorld) {
    let table = world.bodies.insert(RigidBodyBuilder::fixed());
    let [cx, cy] = params.hole_center;
    let w = params.hole_half_width;
    let e = params.table_half_extent;
    let depth = params.table_top_z - params.hole_floor_z;
    let wall_z = 0.5 * (params.table_top_z + params.hole_floor_z);
    // (centre, half extents) of each box.
    let boxes: [([f64; 3], [f64; 3]); 5] = [
        // floor
        (
            [cx, cy, params.hole_floor_z - 0.5 * FLOOR_THICKNESS],
            [e, e, 0.5 * FLOOR_THICKNESS],
        ),
        // walls at +x and -x, spanning the whole table in y
        (
            [cx + 0.5 * (w + e), cy, wall_z],
            [0.5 * (e - w), e, 0.5 * depth],
        ),
        (
            [cx - 0.5 * (w + e), cy, wall_z],
            [0.5 * (e - w), e, 0.5 * depth],
        ),
        // walls at +y and -y, between the x walls
        (
            [cx, cy + 0.5 * (w + e), wall_z],
            [w, 0.5 * (e - w), 0.5 * depth],
        ),
        (
            [cx, cy - 0.5 * (w + e), wall_z],
            [w, 0.5 * (e - w), 0.5 * depth],
        ),
    ];
    let mut place = |centre: [f64; 3], half: [f64; 3], rotation: Rotation| {
        world.colliders.insert_with_parent(
            contact(
                ColliderBuilder::cuboid(half[0] as f32, half[1] as f32, half[2] as f32)
                    .position(Pose::from_parts(v3(centre), rotation)),
                TABLE_GROUP,
                PEG_GROUP,
            ),
            table,
            &mut world.bodies,
        );
    };
    for (centre, half) in boxes {
        place(centre, half, Rotation::IDENTITY);
    }
    let tilt = params.guide_tilt as f32;
    if tilt > 0.0 {
        let ([a, b, c], z) = (GUIDE_HALF_EXTENTS, params.hole_floor_z + GUIDE_HEIGHT);
        let o = GUIDE_OFFSET;
        // A rotation about y by +tilt moves a strip's top towards +x, about x by −tilt towards
        // +y: each strip's top leans away from the hole's centre.
        place([cx + o, cy, z], [a, b, c], Rotation::from_rotation_y(tilt));
        place([cx - o, cy, z], [a, b, c], Rotation::from_rotation_y(-tilt));
        place([cx, cy + o, z], [b, a, c], Rotation::from_rotation_x(-tilt));
        place([cx, cy - o, z], [b, a, c], Rotation::from_rotation_x(tilt));
    }
}

/// `collider` as the peg and the table touch: frictionless (the smaller coefficient of a pair
/// wins, so the other side's cannot add any), without restitution, and colliding with `filter`
/// only, as a member of `group`.
fn contact(collider: ColliderBuilder, group: Group, filter: Group) -> ColliderBuilder {
    collider
        .friction(0.0)
        .friction_combine_rule(CoefficientCombineRule::Min)
        .restitution(0.0)
        .collision_groups(InteractionGroups::new(
            group,
            filter,
            InteractionTestMode::And,
        ))
}
