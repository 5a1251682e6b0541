//! Every number of the peg-insertion environment (docs/design.md §3 and §8), with validation.
//!
//! Units: metres, radians, seconds, kilograms, newton-metres. The world frame has z up; the arm
//! base sits at [`PegParams::base_position`] plus the condition's `[x, y]` offset; the hole is a
//! square pocket in a table whose top is at [`PegParams::table_top_z`].

use serde::{Deserialize, Serialize};

use crate::params::{ParamError, finite, non_negative, positive};

/// Number of arm joints (and of action entries).
pub const NUM_JOINTS: usize = 7;

/// Half extents of a guide strip (`PegParams::guide_tilt`) across the wall, along it and
/// upwards, m: 3 mm thick, 2 cm wide, 10 cm tall.
pub const GUIDE_HALF_EXTENTS: [f64; 3] = [0.003, 0.01, 0.05];
/// Distance of a guide strip's centre from the hole's centre, m.
pub const GUIDE_OFFSET: f64 = 0.034;
/// Height of a guide strip's centre above the hole's floor, m.
pub const GUIDE_HEIGHT: f64 = 0.03;

/// All parameters of [`super::PegArm`]: the `[env]` of a peg config. [`Default`] holds the
/// docs/design.md numbers, which a key left out takes; unknown keys are an error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PegParams {
    // --- time discretisation and solver ---
    /// Physics substep in seconds (0.01, the [GPS] MuJoCo model step).
    pub physics_dt: f64,
    /// Physics substeps per control step (5, so the control step is 0.05 s).
    pub substeps: usize,
    /// Episode length T in control steps (100).
    pub horizon: usize,
    /// Velocity solver iterations of rapier per substep (4).
    pub solver_iterations: usize,
    /// Natural frequency (Hz) of contacts against the fixed table (200). Stiffer than rapier's
    /// default (60 Hz) so that a full-torque push cannot open the 3 mm clearance of the hole.
    pub contact_natural_frequency: f64,
    /// Damping ratio of contacts against the fixed table (1, critically damped).
    pub contact_damping_ratio: f64,
    /// Whether rapier may reuse contact points of pairs that moved little (false: contacts are
    /// recomputed every substep, which keeps the peg from slipping into a wall).
    pub contact_recycling: bool,
    /// Gravity in m/s² (zero, as in the [GPS] peg model).
    pub gravity: [f64; 3],

    // --- arm ---
    /// World position of the shoulder-pan joint for a zero condition offset. The default
    /// y = -0.188 is the PR2's right shoulder; with it x0 puts the peg's bottom end at about
    /// (0.37, 0.38, -0.13), as measured in docs/design.md §8.
    pub base_position: [f64; 3],
    /// Initial joint angles x0 (zero initial velocity).
    pub x0_q: [f64; NUM_JOINTS],
    /// Viscous joint damping per joint, N·m·s/rad.
    pub damping: [f64; NUM_JOINTS],
    /// Armature (reflected rotor inertia) added to every joint's diagonal of the mass
    /// matrix, kg·m².
    pub armature: f64,
    /// Actuator torque limit per joint, N·m: commanded torques are clipped to ±limit.
    pub torque_limit: [f64; NUM_JOINTS],
    /// Joint ranges `[lower, upper]` in radians; `[-inf, inf]` (TOML `-inf`, `inf`) for an
    /// unlimited joint (the forearm and wrist rolls).
    pub joint_ranges: [[f64; 2]; NUM_JOINTS],
    /// Distance from the shoulder-pan axis to the shoulder-lift joint along the pan link's x.
    pub shoulder_offset: f64,
    /// Upper-arm length (shoulder to elbow).
    pub upper_arm_length: f64,
    /// Forearm length (elbow to wrist).
    pub forearm_length: f64,
    /// Distance from the wrist to the peg's centre along the wrist-roll link's x.
    pub tool_length: f64,
    /// Link masses in kg (carried without colliders; the peg's mass comes on top of link 7's).
    pub link_masses: [f64; NUM_JOINTS],
    /// Centre of mass of each link in its own frame (the frame of the joint that moves it).
    pub link_coms: [[f64; 3]; NUM_JOINTS],
    /// Principal moments of inertia of each link about its centre of mass, along the link
    /// frame's x, y, z axes, kg·m².
    pub link_inertias: [[f64; 3]; NUM_JOINTS],

    // --- peg and hole ---
    /// Peg (cylinder along the tool frame's z axis) length; the end-effector points are its
    /// two ends, ±length/2 along the tool z axis.
    pub peg_length: f64,
    /// Peg radius.
    pub peg_radius: f64,
    /// Peg density, kg/m³ (its mass is added to link 7).
    pub peg_density: f64,
    /// Radius of the rounding of the peg's two circular edges (0 for a sharp cylinder). A
    /// small rounding (2 mm) keeps contacts robust: with rapier's sharp cylinder (whose caps
    /// the contact generator approximates by squares) a full-torque push drove the peg up to
    /// 25 mm into the hole's floor; with the rounding the peg stays within 1 mm.
    pub peg_edge_radius: f64,
    /// Centre `[x, y]` of the square hole.
    pub hole_center: [f64; 2],
    /// Inner half-width of the square hole (the clearance is this minus the peg radius).
    pub hole_half_width: f64,
    /// Tilt (rad) of four guide strips inside the hole, as the GPS reference's `pr2_arm3d.xml`
    /// has them (g1–g4; [`GUIDE_HALF_EXTENTS`], their centres [`GUIDE_OFFSET`] from the hole's
    /// centre and [`GUIDE_HEIGHT`] above its floor), each leaning outward at its top so that the
    /// hole narrows towards the floor (the reference: 0.05 with `hole_half_width` 0.033). 0, the
    /// default: no guides, straight walls.
    pub guide_tilt: f64,
    /// Height of the table top.
    pub table_top_z: f64,
    /// Height of the hole's floor (the hole is `table_top_z - hole_floor_z` deep).
    pub hole_floor_z: f64,
    /// Half of the table's side length (the table is a square centred on the hole). Larger
    /// than the arm's reach (2 m), so the peg cannot be pushed around the table's edge.
    pub table_half_extent: f64,

    // --- task ---
    /// Targets of the two end-effector points: the peg's bottom end at the hole floor and its
    /// top end 0.3 m above.
    pub targets: [[f64; 3]; 2],
    /// Success when the norm of the stacked 6-vector (points − targets) is below this, m.
    pub success_threshold: f64,
    /// Base offsets `[x, y]` of the training conditions (Table I).
    pub conditions: Vec<[f64; 2]>,
}

/// Inertia of a solid cylinder of mass `m`, radius `r` and length `l` whose axis is the link
/// frame's axis `axis` (0 = x, 1 = y, 2 = z): the MuJoCo-like approximation of a capsule link.
fn cylinder_inertia(m: f64, r: f64, l: f64, axis: usize) -> [f64; 3] {
    let perp = m * (3.0 * r * r + l * l) / 12.0;
    let mut out = [perp; 3];
    out[axis] = 0.5 * m * r * r;
    out
}

impl Default for PegParams {
    // The joint ranges are the [GPS] model's numbers verbatim (-0.5236 is not quite -π/6).
    #[allow(clippy::approx_constant)]
    fn default() -> Self {
        let inf = f64::INFINITY;
        // Masses of the MuJoCo model's capsules at density 1000 (docs/design.md §8); inertia from
        // the main capsule of each link taken as a solid cylinder.
        let link_masses = [24.3, 10.5, 5.71, 1.36, 3.33, 0.017, 2.46];
        let link_coms = [
            [0.0, 0.0, -0.1],
            [0.0, 0.0, 0.0],
            [0.19, 0.0, 0.0],
            [0.0, 0.0, 0.0],
            [0.147, 0.0, 0.0],
            [0.0, 0.0, 0.0],
            [0.026, 0.0, 0.0],
        ];
        let link_inertias = [
            cylinder_inertia(link_masses[0], 0.1, 0.6, 2),
            cylinder_inertia(link_masses[1], 0.1, 0.2, 1),
            cylinder_inertia(link_masses[2], 0.06, 0.4, 0),
            cylinder_inertia(link_masses[3], 0.06, 0.04, 1),
            cylinder_inertia(link_masses[4], 0.05, 0.321, 0),
            cylinder_inertia(link_masses[5], 0.01, 0.04, 1),
            cylinder_inertia(link_masses[6], 0.05, 0.2, 1),
        ];
        Self {
            physics_dt: 0.01,
            substeps: 5,
            horizon: 100,
            solver_iterations: 4,
            contact_natural_frequency: 200.0,
            contact_damping_ratio: 1.0,
            contact_recycling: false,
            gravity: [0.0, 0.0, 0.0],
            base_position: [0.0, -0.188, 0.0],
            x0_q: [0.1, 0.1, -1.54, -1.7, 1.54, -0.2, 0.0],
            damping: [10.0, 10.0, 0.1, 1.0, 0.1, 0.1, 0.1],
            armature: 0.04,
            torque_limit: [100.0; NUM_JOINTS],
            joint_ranges: [
                [-2.2854, 1.7146],
                [-0.5236, 1.3963],
                [-3.9, 0.8],
                [-2.3213, 0.0],
                [-inf, inf],
                [-2.094, 0.0],
                [-inf, inf],
            ],
            shoulder_offset: 0.1,
            upper_arm_length: 0.4,
            forearm_length: 0.321,
            tool_length: 0.18,
            link_masses,
            link_coms,
            link_inertias,
            peg_length: 0.3,
            peg_radius: 0.028,
            peg_density: 2000.0,
            peg_edge_radius: 0.002,
            hole_center: [0.0, 0.3],
            hole_half_width: 0.031,
            guide_tilt: 0.0,
            table_top_z: -0.4,
            hole_floor_z: -0.5,
            table_half_extent: 2.0,
            targets: [[0.0, 0.3, -0.5], [0.0, 0.3, -0.2]],
            success_threshold: 0.06,
            conditions: vec![[-0.12, -0.12], [-0.12, 0.08], [0.12, 0.08], [0.12, -0.12]],
        }
    }
}

fn at_least_one(key: &str, value: usize) -> Result<(), ParamError> {
    if value >= 1 {
        Ok(())
    } else {
        Err(ParamError::new(key, value, "must be an integer >= 1"))
    }
}

impl PegParams {
    /// Where the guide strips' inner faces are at the hole's floor, from its centre (m): the
    /// narrowest the hole gets with `guide_tilt` > 0.
    pub fn guide_gap_at_floor(&self) -> f64 {
        // The inner face: through the centre − thick (cos a, 0, −sin a) along (sin a, 0, cos a),
        // met at GUIDE_HEIGHT below the centre.
        let (a, [thick, _, _]) = (self.guide_tilt, GUIDE_HALF_EXTENTS);
        GUIDE_OFFSET - thick / a.cos() - GUIDE_HEIGHT * a.tan()
    }

    /// The control step in seconds, `physics_dt * substeps`.
    pub fn control_dt(&self) -> f64 {
        self.physics_dt * self.substeps as f64
    }

    /// Whether joint `i` has a range (both bounds finite); rolls are unlimited.
    pub fn is_limited(&self, i: usize) -> bool {
        self.joint_ranges[i].iter().all(|b| b.is_finite())
    }

    /// Checks every parameter; the error names the offending key as written in a config
    /// (`torque_limit[3]`, `joint_ranges[1]`, `hole_half_width`, ...).
    pub fn validate(&self) -> Result<(), ParamError> {
        self.validate_solver()?;
        self.validate_arm()?;
        self.validate_peg_and_hole()?;
        self.validate_task()
    }

    /// The time discretisation, the solver and contact settings, and gravity.
    fn validate_solver(&self) -> Result<(), ParamError> {
        positive("physics_dt", self.physics_dt)?;
        at_least_one("substeps", self.substeps)?;
        at_least_one("horizon", self.horizon)?;
        at_least_one("solver_iterations", self.solver_iterations)?;
        positive("contact_natural_frequency", self.contact_natural_frequency)?;
        non_negative("contact_damping_ratio", self.contact_damping_ratio)?;
        for (i, g) in self.gravity.iter().enumerate() {
            finite(&format!("gravity[{i}]"), *g)?;
        }
        Ok(())
    }

    /// The base position, every joint and link, the armature and the arm's lengths.
    fn validate_arm(&self) -> Result<(), ParamError> {
        for (i, b) in self.base_position.iter().enumerate() {
            finite(&format!("base_position[{i}]"), *b)?;
        }
        for i in 0..NUM_JOINTS {
            self.validate_joint(i)?;
        }
        non_negative("armature", self.armature)?;
        positive("shoulder_offset", self.shoulder_offset)?;
        positive("upper_arm_length", self.upper_arm_length)?;
        positive("forearm_length", self.forearm_length)?;
        positive("tool_length", self.tool_length)
    }

    /// Joint `i`'s damping, torque limit, range and initial angle, and its link's mass, centre
    /// of mass and inertia.
    fn validate_joint(&self, i: usize) -> Result<(), ParamError> {
        non_negative(&format!("damping[{i}]"), self.damping[i])?;
        positive(&format!("torque_limit[{i}]"), self.torque_limit[i])?;
        let [lo, hi] = self.joint_ranges[i];
        for (j, b) in [lo, hi].iter().enumerate() {
            if b.is_nan() {
                return Err(ParamError::new(
                    format!("joint_ranges[{i}][{j}]"),
                    b,
                    "must be a number (use -inf and inf for an unlimited joint)",
                ));
            }
        }
        let unlimited = lo == f64::NEG_INFINITY && hi == f64::INFINITY;
        if !unlimited && (!lo.is_finite() || !hi.is_finite()) {
            return Err(ParamError::new(
                format!("joint_ranges[{i}]"),
                format!("[{lo}, {hi}]"),
                "must be two finite bounds, or [-inf, inf] for an unlimited joint",
            ));
        }
        if lo > hi {
            return Err(ParamError::new(
                format!("joint_ranges[{i}]"),
                format!("[{lo}, {hi}]"),
                "lower bound must be <= upper bound",
            ));
        }
        let q = self.x0_q[i];
        finite(&format!("x0_q[{i}]"), q)?;
        if q < lo || q > hi {
            return Err(ParamError::new(
                format!("x0_q[{i}]"),
                q,
                format!("must lie in joint_ranges[{i}] = [{lo}, {hi}]"),
            ));
        }
        positive(&format!("link_masses[{i}]"), self.link_masses[i])?;
        for k in 0..3 {
            finite(&format!("link_coms[{i}][{k}]"), self.link_coms[i][k])?;
            positive(
                &format!("link_inertias[{i}][{k}]"),
                self.link_inertias[i][k],
            )?;
        }
        Ok(())
    }

    /// The peg's size, density and edge rounding, and the hole and table around it.
    fn validate_peg_and_hole(&self) -> Result<(), ParamError> {
        positive("peg_length", self.peg_length)?;
        positive("peg_radius", self.peg_radius)?;
        positive("peg_density", self.peg_density)?;
        non_negative("peg_edge_radius", self.peg_edge_radius)?;
        if self.peg_edge_radius >= self.peg_radius.min(0.5 * self.peg_length) {
            return Err(ParamError::new(
                "peg_edge_radius",
                self.peg_edge_radius,
                "must be < peg_radius and < peg_length / 2",
            ));
        }
        for (i, c) in self.hole_center.iter().enumerate() {
            finite(&format!("hole_center[{i}]"), *c)?;
        }
        positive("hole_half_width", self.hole_half_width)?;
        non_negative("guide_tilt", self.guide_tilt)?;
        if self.guide_tilt > 0.3 {
            return Err(ParamError::new(
                "guide_tilt",
                self.guide_tilt,
                "must be at most 0.3 rad (the reference's guides lean 0.05)",
            ));
        }
        if self.guide_tilt > 0.0 && self.guide_gap_at_floor() <= self.peg_radius {
            return Err(ParamError::new(
                "guide_tilt",
                self.guide_tilt,
                format!(
                    "leaves the guides {:.4} m from the hole's centre at its floor, not more than peg_radius = {}",
                    self.guide_gap_at_floor(),
                    self.peg_radius
                ),
            ));
        }
        if self.peg_radius >= self.hole_half_width {
            return Err(ParamError::new(
                "peg_radius",
                self.peg_radius,
                format!(
                    "must be < hole_half_width = {} (the peg must fit the hole)",
                    self.hole_half_width
                ),
            ));
        }
        finite("table_top_z", self.table_top_z)?;
        finite("hole_floor_z", self.hole_floor_z)?;
        if self.hole_floor_z >= self.table_top_z {
            return Err(ParamError::new(
                "hole_floor_z",
                self.hole_floor_z,
                format!("must be < table_top_z = {}", self.table_top_z),
            ));
        }
        positive("table_half_extent", self.table_half_extent)?;
        if self.table_half_extent <= self.hole_half_width {
            return Err(ParamError::new(
                "table_half_extent",
                self.table_half_extent,
                format!("must be > hole_half_width = {}", self.hole_half_width),
            ));
        }
        Ok(())
    }

    /// The targets, the success threshold and the training conditions.
    fn validate_task(&self) -> Result<(), ParamError> {
        for (p, t) in self.targets.iter().enumerate() {
            for (k, v) in t.iter().enumerate() {
                finite(&format!("targets[{p}][{k}]"), *v)?;
            }
        }
        positive("success_threshold", self.success_threshold)?;
        if self.conditions.is_empty() {
            return Err(ParamError::new(
                "conditions",
                "[]",
                "must list at least one base offset [x, y]",
            ));
        }
        for (c, xy) in self.conditions.iter().enumerate() {
            for (k, v) in xy.iter().enumerate() {
                finite(&format!("conditions[{c}][{k}]"), *v)?;
            }
        }
        Ok(())
    }
}
