//! The simulated KUKA LWR-IV: a rapier multibody driven by the robot's built-in joint
//! impedance controller (IFC), eq. 4 of the paper,
//!
//! ```text
//! τ_c = K (q_v − q) − D q̇ + ĝ(q)
//! ```
//!
//! with the paper's settings of section VI-A as defaults (500 Hz, K = 400·I₇ Nm/rad).
//!
//! This crate is the physics core only: no networking, no clocks, no threads. One call to
//! [`LwrSim::step`] is one controller tick: the IFC samples q and q̇, computes τ_c once,
//! holds it (zero-order hold, as a sampled controller does) over `substeps` rapier steps,
//! and reports the new state.
//!
//! Two models live here on purpose:
//! * the **plant** is rapier's multibody built from the URDF (plus the model-mismatch
//!   switches of [`SimConfig`]: an unmodelled tool mass and joint friction);
//! * the **controller's model** is strata-core's [`RobotModel`] of the same URDF, which
//!   gives ĝ(q) and the joint inertias used to scale the damping. The controller never
//!   reads rapier's model, so a mismatch between the two shows up as it would on the arm.
//!
//! Everything is deterministic: the same configuration and the same sequence of q_v give
//! bit-identical results (no wall clock, no randomness, single-threaded rapier).

pub mod config;
pub mod node;
pub mod scene;
pub mod visual;

pub use scene::{SceneConfig, SceneTruth};

use nalgebra::{DMatrix, DVector, Isometry3, Translation3, UnitQuaternion, Vector3};
use rapier3d::prelude::*;
use rapier3d_urdf::{UrdfLoaderOptions, UrdfMultibodyOptions, UrdfRobot};
use serde::Deserialize;
use std::fmt;
use strata_core::kinematics::{forward_kinematics, gravity_torques, joint_space_inertia, Placements};
use strata_core::model::{JointKind, RobotModel};
pub use strata_runtime::Problem;

/// Number of joints of the LWR-IV.
pub const LWR_DOF: usize = 7;

/// Default reflected rotor inertia (armature) per joint, kg m².
///
/// No published figure for the LWR-IV was found; these are an assumption, sized by two
/// arguments (see the crate README):
/// * physical order of magnitude: a harmonic drive of ratio N ≈ 100–160 reflects a rotor
///   inertia J_m of 1e-6–1e-5 kg m² (frameless motors of this size) as N²·J_m ≈ 0.01–0.3
///   kg m², larger on the big proximal drives than on the wrist;
/// * stability of the explicit, sampled loop: with B ≥ 0.05 kg m² the fastest joint mode
///   at K = 2000 Nm/rad stays below ω = √(K/B) = 200 rad/s, so ω·T ≤ 0.4 at 500 Hz
///   (T = 2 ms). Without armature the wrist (M̂₇₇ ≈ 1.1e-4 kg m² in this URDF) has ω·T ≈ 4 at K = 400 and
///   the loop diverges (`examples/no_armature.rs` shows it).
pub const DEFAULT_ARMATURE: [f64; LWR_DOF] = [0.2, 0.2, 0.1, 0.1, 0.05, 0.05, 0.05];

/// Default damping ratio ζ of the IFC, per joint.
///
/// KUKA's IFC takes its joint damping as a normalised damping ratio (0.7 is the value
/// commonly used with FRI); D_i is then scaled online with the joint inertia,
/// D_i = 2 ζ √(K_i (M̂_ii(q) + B_i)), see [`LwrSim::damping_gains`].
pub const DEFAULT_DAMPING_RATIO: f64 = 0.7;

/// Pose of the robot base in the world, as a URDF-style origin: translation (m) and
/// fixed-axis roll, pitch, yaw (rad).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MountPose {
    pub xyz: [f64; 3],
    pub rpy: [f64; 3],
}

impl Default for MountPose {
    fn default() -> Self {
        MountPose { xyz: [0.0; 3], rpy: [0.0; 3] }
    }
}

impl MountPose {
    /// The pose as an isometry (R = Rz(yaw) Ry(pitch) Rx(roll), as in URDF).
    pub fn isometry(&self) -> Isometry3<f64> {
        let [x, y, z] = self.xyz;
        let [r, p, w] = self.rpy;
        Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::from_euler_angles(r, p, w))
    }
}

/// Joint friction of the plant, unknown to the controller (a model-mismatch switch).
///
/// Simulated implicitly by rapier (dry friction as a bounded constraint impulse, MuJoCo's
/// `frictionloss`; viscous friction as implicit joint damping), so it cannot destabilise
/// the loop however large it is.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointFriction {
    /// Coulomb (dry) friction torque per joint, Nm.
    pub coulomb: Vec<f64>,
    /// Viscous friction per joint, Nm·s/rad.
    pub viscous: Vec<f64>,
}

/// Configuration of the simulated arm. Plain data; every field has a default, so an empty
/// JSON/TOML object is the paper's setup.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// Controller rate, Hz (paper VI-A: 500; the LWR-IV also runs at 1 kHz).
    pub rate_hz: f64,
    /// Physics steps per controller tick (τ_c is held over them).
    pub substeps: usize,
    /// Joint stiffness K_i, Nm/rad (paper VI-A: 400 on every joint).
    pub stiffness: Vec<f64>,
    /// Damping ratio ζ_i of the IFC; D_i = 2 ζ_i √(K_i (M̂_ii(q) + B_i)).
    pub damping_ratio: Vec<f64>,
    /// Fixed damping D_i in Nm·s/rad; when given it replaces `damping_ratio`.
    pub damping: Option<Vec<f64>>,
    /// Reflected rotor inertia B_i, kg m² (see [`DEFAULT_ARMATURE`]). Part of the plant
    /// and known to the controller (it is the drive's own datum).
    pub armature: Vec<f64>,
    /// Pose of the base in the world.
    pub base_pose: MountPose,
    /// Gravity in the world frame, m/s².
    pub gravity: [f64; 3],
    /// Unmodelled point mass at the flange (origin of the tool frame), kg. The plant
    /// carries it, the controller's ĝ does not. 0 = off.
    pub tool_mass_kg: f64,
    /// Unmodelled joint friction of the plant. None = off.
    pub joint_friction: Option<JointFriction>,
    /// Relative error of the controller's link masses (a model-mismatch switch): the IFC
    /// compensates (1 + e)·ĝ(q) instead of ĝ(q) (ĝ is linear in the masses). CAD-derived
    /// masses of an arm are typically off by a few per cent; 0 = off. The unbalanced
    /// e·ĝ(q) loads K (q_v − q) like a wrench and enters identity (15) (section VI-B a).
    pub gravity_model_error: f64,
    /// Velocity iterations of rapier's solver per physics step (rapier's default: 4).
    pub solver_iterations: usize,
    /// The environment (see [`scene`]); default free space.
    pub scene: SceneConfig,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            rate_hz: 500.0,
            substeps: 2,
            stiffness: vec![400.0; LWR_DOF],
            damping_ratio: vec![DEFAULT_DAMPING_RATIO; LWR_DOF],
            damping: None,
            armature: DEFAULT_ARMATURE.to_vec(),
            base_pose: MountPose::default(),
            gravity: [0.0, 0.0, -9.81],
            tool_mass_kg: 0.0,
            joint_friction: None,
            gravity_model_error: 0.0,
            solver_iterations: 4,
            scene: SceneConfig::FreeSpace,
        }
    }
}

impl SimConfig {
    /// The controller period T = 1 / rate_hz, s.
    pub fn period(&self) -> f64 {
        1.0 / self.rate_hz
    }

    /// What the simulator refuses in a configuration for a robot of `n` joints, the scene
    /// included (its keys under `scene.`); [`LwrSim::from_urdf`] refuses the same.
    pub fn check(&self, n: usize) -> Result<(), Problem> {
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0) {
            return Err(Problem::new("rate_hz", format!("must be a positive number of Hz, got {}", self.rate_hz)));
        }
        if self.substeps == 0 {
            return Err(Problem::new("substeps", "must be at least 1"));
        }
        let mut vectors: Vec<(&str, &[f64])> = vec![("stiffness", &self.stiffness), ("damping_ratio", &self.damping_ratio), ("armature", &self.armature)];
        if let Some(d) = &self.damping {
            vectors.push(("damping", d));
        }
        if let Some(f) = &self.joint_friction {
            vectors.push(("joint_friction.coulomb", &f.coulomb));
            vectors.push(("joint_friction.viscous", &f.viscous));
        }
        for (name, v) in vectors {
            if v.len() != n {
                return Err(Problem::new(name, format!("has {} entries, the robot {n} joints", v.len())));
            }
            if let Some((i, x)) = v.iter().enumerate().find(|(_, x)| !(x.is_finite() && **x >= 0.0)) {
                return Err(Problem::new(name, format!("entry {i}: {x} is not a finite number ≥ 0")));
            }
        }
        if !(self.gravity_model_error.is_finite() && self.gravity_model_error > -1.0) {
            return Err(Problem::new("gravity_model_error", format!("must be finite and above -1, got {}", self.gravity_model_error)));
        }
        if !(self.tool_mass_kg.is_finite() && self.tool_mass_kg >= 0.0) {
            return Err(Problem::new("tool_mass_kg", format!("must be finite and non-negative, got {}", self.tool_mass_kg)));
        }
        for (name, v) in [("gravity", &self.gravity), ("base_pose.xyz", &self.base_pose.xyz), ("base_pose.rpy", &self.base_pose.rpy)] {
            if v.iter().any(|x| !x.is_finite()) {
                return Err(Problem::new(name, format!("must be finite, got {v:?}")));
            }
        }
        self.scene.check(n).map_err(|p| p.under("scene"))
    }
}

/// What the simulator refuses in a start configuration `q0` of a robot of `n` joints.
pub fn check_q0(q0: &[f64], n: usize) -> Result<(), Problem> {
    if q0.len() != n {
        return Err(Problem::new("q0", format!("has {} entries, the robot {n} joints", q0.len())));
    }
    match q0.iter().enumerate().find(|(_, x)| !x.is_finite()) {
        Some((i, x)) => Err(Problem::new("q0", format!("entry {i}: {x} is not a finite number"))),
        None => Ok(()),
    }
}

/// What the simulator refuses in a robot: any joint but a revolute one.
pub fn check_joints(model: &RobotModel) -> Result<(), Problem> {
    match model.joints.iter().find(|j| j.kind != JointKind::Revolute) {
        Some(j) => Err(Problem::new("urdf", format!("joint {} is not revolute: only revolute joints are simulated", j.name))),
        None => Ok(()),
    }
}

/// Why a simulation could not be built.
#[derive(Debug, Clone, PartialEq)]
pub struct SimError(pub String);

impl fmt::Display for SimError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for SimError {}

impl From<Problem> for SimError {
    fn from(p: Problem) -> Self {
        SimError(p.to_string())
    }
}

/// What one controller tick produced: the state at the end of the tick.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// Ticks completed so far (1 after the first step).
    pub tick: u64,
    /// Simulated time at the end of the tick, s.
    pub time: f64,
    /// Joint positions, rad.
    pub q: Vec<f64>,
    /// Joint velocities, rad/s.
    pub qdot: Vec<f64>,
    /// The q_v the IFC applied during this tick.
    pub q_v: Vec<f64>,
    /// The commanded motor torque τ_c of eq. 4 during this tick, after clamping, Nm.
    pub tau_cmd: Vec<f64>,
    /// Which joints hit their URDF torque limit this tick.
    pub saturated: Vec<bool>,
    /// What the joint torque sensors read, Nm (see [`LwrSim::step`]).
    pub tau_measured: Vec<f64>,
    /// World pose of the tool frame, from the plant (rapier).
    pub tool_pose: Isometry3<f64>,
    /// The F/T wrench at the tool origin, averaged over the tick: the wrench **exerted by
    /// the robot on the environment** (pressing along +x reads f_x > 0), world frame,
    /// [f; m] in N and N·m, from the contacts on the tool link's colliders (normal and
    /// friction impulses) and from a grasped handle (door, drawer). See [`scene`].
    pub tool_wrench: [f64; 6],
}

/// The simulated arm and its IFC.
pub struct LwrSim {
    config: SimConfig,
    /// The controller's model (strata-core): ĝ and M̂_ii.
    model: RobotModel,
    /// Gravity expressed in the robot base frame, for ĝ.
    gravity_base: Vector3<f64>,
    /// Torque limits from the URDF, Nm.
    effort: Vec<f64>,
    world: PhysicsWorld,
    /// Multibody handle of each chain joint, in chain order.
    joints: Vec<MultibodyJointHandle>,
    /// Child and parent rigid body of each chain joint.
    child: Vec<RigidBodyHandle>,
    parent: Vec<RigidBodyHandle>,
    /// Joint axis in the child body's frame (rapier's joint frame x axis).
    local_axis: Vec<Vector>,
    tool: RigidBodyHandle,
    /// The environment and its sensing.
    scene: scene::Scene,
    tick: u64,
    q: Vec<f64>,
    qdot: Vec<f64>,
}

fn to_pose(iso: &Isometry3<f64>) -> Pose {
    iso.cast::<f32>().into()
}

fn from_pose(pose: &Pose) -> Isometry3<f64> {
    let iso: nalgebra::Isometry3<f32> = (*pose).into();
    iso.cast::<f64>()
}

impl LwrSim {
    /// The LWR-IV Strata ships (strata-robots: deploy/robots/kuka_lwr4.urdf, tool link
    /// `lwr_tool_link`) at configuration `q0`, at rest. A convenience for tests, examples
    /// and benches; the hardware node builds the robot its config names with
    /// [`LwrSim::from_urdf`].
    pub fn new(config: SimConfig, q0: &[f64]) -> Result<Self, SimError> {
        Self::from_urdf(strata_robots::KUKA_LWR4_URDF, strata_robots::KUKA_LWR4_TOOL, config, q0)
    }

    /// Any serial revolute arm from a URDF string; `tool` names the tool link.
    pub fn from_urdf(urdf: &str, tool: &str, config: SimConfig, q0: &[f64]) -> Result<Self, SimError> {
        let model = RobotModel::from_urdf_str(urdf, None, Some(tool)).map_err(|e| SimError(e.to_string()))?;
        let n = model.dof();
        config.check(n)?;
        check_q0(q0, n)?;
        check_joints(&model)?;
        let mount = config.base_pose.isometry();
        let gravity_world = Vector3::from(config.gravity);
        let gravity_base = mount.rotation.inverse() * gravity_world;

        let options = UrdfLoaderOptions {
            // The base is bolted to the world at the mounting pose.
            make_roots_fixed: true,
            shift: to_pose(&mount),
            // A robot holding still must not be put to sleep by the island manager.
            rigid_body_blueprint: RigidBodyBuilder::dynamic().can_sleep(false),
            ..UrdfLoaderOptions::default()
        };
        let (robot, urdf_robot) = UrdfRobot::from_str(urdf, options, std::path::Path::new(".")).map_err(|e| SimError(e.to_string()))?;
        // Names of the rapier joints and links, before `insert` consumes them.
        let joint_names: Vec<String> = robot.joints.iter().map(|j| urdf_robot.joints[j.source_urdf_joint_index()].name.clone()).collect();
        let link_names: Vec<String> = robot.links.iter().map(|l| urdf_robot.links[l.urdf_link_index].name.clone()).collect();
        let local_frames: Vec<Pose> = robot.joints.iter().map(|j| j.joint.local_frame2).collect();

        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(config.gravity[0] as Real, config.gravity[1] as Real, config.gravity[2] as Real);
        world.integration_parameters.dt = (config.period() / config.substeps as f64) as Real;
        world.integration_parameters.num_solver_iterations = config.solver_iterations.max(1);
        // rapier recycles a contact pair's points until the pair has moved 5 cm: a tool
        // sliding on a surface then keeps stale points and, at the next full update, loses
        // the contact for a step (a force drop-out and a re-impact spike were measured).
        // With a handful of contacts the full update costs nothing.
        world.integration_parameters.contact_recycling = false;
        let handles = robot.insert_using_multibody_joints(&mut world.bodies, &mut world.colliders, &mut world.multibody_joints, UrdfMultibodyOptions::empty());

        let mut joints = Vec::with_capacity(n);
        let mut child = Vec::with_capacity(n);
        let mut parent = Vec::with_capacity(n);
        let mut local_axis = Vec::with_capacity(n);
        for cj in &model.joints {
            let k = joint_names
                .iter()
                .position(|name| *name == cj.name)
                .ok_or_else(|| SimError(format!("rapier has no joint named {}", cj.name)))?;
            let h = &handles.joints[k];
            joints.push(h.joint.ok_or_else(|| SimError(format!("joint {} was not inserted", cj.name)))?);
            child.push(h.link2);
            parent.push(h.link1);
            // The revolute joint turns about the x axis of its frame on the child body.
            local_axis.push(local_frames[k].rotation * Vector::X);
        }
        let tool_index = link_names
            .iter()
            .position(|name| name == tool)
            .ok_or_else(|| SimError(format!("rapier has no link named {tool}")))?;
        let tool_body = handles.links[tool_index].body;
        let robot_bodies: Vec<RigidBodyHandle> = handles.links.iter().map(|l| l.body).collect();

        if config.tool_mass_kg > 0.0 {
            // A point mass at the tool frame origin; rapier wants a non-zero inertia, so
            // give it that of a 1 cm solid sphere (2/5 m r²), negligible about any joint.
            let m = config.tool_mass_kg as Real;
            let i = 0.4 * m * 0.01 * 0.01;
            world.bodies[tool_body].set_additional_mass_properties(MassProperties::new(Vector::ZERO, m, Vector::splat(i)), true);
        }

        let effort = model.limits().iter().map(|l| l.effort).collect();
        let mut sim = LwrSim {
            config,
            model,
            gravity_base,
            effort,
            world,
            joints,
            child,
            parent,
            local_axis,
            tool: tool_body,
            scene: scene::Scene::empty(tool_body),
            tick: 0,
            q: q0.to_vec(),
            qdot: vec![0.0; n],
        };
        sim.setup_multibody(q0);
        sim.read_state();
        // Objects go in once the arm stands at q0 (handles are grasped where the tool is).
        let links = sim.child.clone();
        sim.scene = scene::Scene::build(&sim.config.scene, &mut sim.world, &mount, robot_bodies, tool_body, &links)?;
        Ok(sim)
    }

    /// Sets armature, damping, friction and the initial pose of the rapier multibody.
    fn setup_multibody(&mut self, q0: &[f64]) {
        let (mb, _) = self.world.multibody_joints.get_mut(self.joints[0]).expect("multibody");
        // rapier gives every multibody joint a damping of 0.1 by default: the real joint
        // has none beyond what `joint_friction` adds (the IFC's D is applied as torque).
        mb.damping_mut().fill(0.0);
        mb.frictions_mut().fill(0.0);
        mb.generalized_velocity_mut().fill(0.0);
        for (i, h) in self.joints.iter().enumerate() {
            let (mb, link_id) = self.world.multibody_joints.get_mut(*h).expect("multibody");
            let dof = mb.link(link_id).expect("link").assembly_id();
            mb.armature_mut()[dof] = self.config.armature[i] as Real;
            if let Some(f) = &self.config.joint_friction {
                mb.frictions_mut()[dof] = f.coulomb[i] as Real;
                mb.damping_mut()[dof] = f.viscous[i] as Real;
            }
            // Links start at coordinate 0 (rapier-urdf resets them): displace to q0.
            mb.link_mut(link_id).expect("link").joint.apply_displacement(&[q0[i] as Real]);
        }
        let (mb, _) = self.world.multibody_joints.get_mut(self.joints[0]).expect("multibody");
        mb.forward_kinematics(&self.world.bodies, true);
        mb.update_rigid_bodies(&mut self.world.bodies, true);
        // One zero-length step lets rapier refresh world mass properties and contacts at
        // the new pose without moving anything.
        let dt = self.world.integration_parameters.dt;
        self.world.integration_parameters.dt = 0.0;
        self.world.step();
        self.world.integration_parameters.dt = dt;
        let (mb, _) = self.world.multibody_joints.get_mut(self.joints[0]).expect("multibody");
        mb.generalized_velocity_mut().fill(0.0);
    }

    fn read_state(&mut self) {
        for (i, h) in self.joints.iter().enumerate() {
            let (mb, link_id) = self.world.multibody_joints.get(*h).expect("multibody");
            let link = mb.link(link_id).expect("link");
            // A revolute joint's angle is its 4th spatial coordinate (rotation about x).
            self.q[i] = link.joint.coords()[3] as f64;
            self.qdot[i] = mb.generalized_velocity()[link.assembly_id()] as f64;
        }
    }

    /// The configuration in use.
    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    /// The controller's model (strata-core), the one the IFC uses for ĝ.
    pub fn model(&self) -> &RobotModel {
        &self.model
    }

    /// Number of joints.
    pub fn dof(&self) -> usize {
        self.q.len()
    }

    /// Joint positions now, rad.
    pub fn q(&self) -> &[f64] {
        &self.q
    }

    /// Joint velocities now, rad/s.
    pub fn qdot(&self) -> &[f64] {
        &self.qdot
    }

    /// Simulated time now, s (ticks × T; no wall clock).
    pub fn time(&self) -> f64 {
        self.tick as f64 * self.config.period()
    }

    /// Ticks completed.
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// World pose of the tool frame, from the plant.
    pub fn tool_pose(&self) -> Isometry3<f64> {
        from_pose(self.world.bodies[self.tool].position())
    }

    /// The rapier world, for scenes that add objects (read and write with care: the IFC
    /// owns the torques on the robot's bodies).
    pub fn world_mut(&mut self) -> &mut PhysicsWorld {
        &mut self.world
    }

    /// The rapier world, read-only.
    pub fn world(&self) -> &PhysicsWorld {
        &self.world
    }

    /// The controller's gravity torques ĝ(q) (strata-core model, gravity in base frame),
    /// as the IFC compensates them: times (1 + `gravity_model_error`).
    pub fn gravity_model(&self, q: &[f64]) -> DVector<f64> {
        gravity_torques(&self.model, &forward_kinematics(&self.model, q), &self.gravity_base) * (1.0 + self.config.gravity_model_error)
    }

    /// Diagonal of the controller's joint-space inertia M̂(q), kg m² (link inertia only,
    /// no armature): M̂_ii = Σ_{b after i} m_b |z_i × (c_b − p_i)|² + z_iᵀ I_b z_i, the
    /// kinetic energy of a unit velocity of joint i alone.
    pub fn link_inertia_diagonal(&self, q: &[f64]) -> Vec<f64> {
        inertia_diagonal(&self.model, &forward_kinematics(&self.model, q))
    }

    /// The controller's joint-space inertia M̂(q), kg m² (links only, no armature).
    pub fn link_inertia_matrix(&self, q: &[f64]) -> DMatrix<f64> {
        joint_space_inertia(&self.model, &forward_kinematics(&self.model, q))
    }

    /// Diagonal of the plant's inverse joint-space inertia, diag((M + B)⁻¹), from rapier
    /// at the current configuration (for checking the controller's model against the
    /// plant; re-runs rapier's forward kinematics, so not for every tick).
    pub fn plant_inverse_inertia_diagonal(&mut self) -> Vec<f64> {
        let (mb, _) = self.world.multibody_joints.get_mut(self.joints[0]).expect("multibody");
        let inv = mb.dof_inverse_inertia(&self.world.bodies);
        self.joints
            .iter()
            .map(|h| {
                let (mb, link_id) = self.world.multibody_joints.get(*h).expect("multibody");
                inv[mb.link(link_id).expect("link").assembly_id()] as f64
            })
            .collect()
    }

    /// The damping gains D_i the IFC uses at configuration `q`, Nm·s/rad.
    pub fn damping_gains(&self, q: &[f64]) -> Vec<f64> {
        self.damping_at(&forward_kinematics(&self.model, q))
    }

    /// D_i = 2 ζ_i √(K_i (M̂_ii + B_i)): critical damping scaled by ζ for the joint's own
    /// inertia, as if the other joints were locked. Or the fixed `damping` when given.
    fn damping_at(&self, placements: &Placements) -> Vec<f64> {
        if let Some(d) = &self.config.damping {
            return d.clone();
        }
        let m = inertia_diagonal(&self.model, placements);
        let c = &self.config;
        (0..self.dof())
            .map(|i| 2.0 * c.damping_ratio[i] * (c.stiffness[i] * (m[i] + c.armature[i])).sqrt())
            .collect()
    }

    /// One controller tick with set point `q_v` (eq. 4, section VI-A).
    ///
    /// 1. The IFC samples q, q̇ and computes τ_c = K(q_v − q) − D q̇ + ĝ(q), ĝ and D from
    ///    the controller's model, then clamps each τ_c,i to ±(URDF effort limit).
    /// 2. τ_c is held for `substeps` physics steps, applied as +τ·axis on the joint's
    ///    child body and −τ·axis on its parent (rapier has no generalised-force API).
    /// 3. The new state is read. The joint torque sensor sits between gearbox and link,
    ///    so it reads the motor torque minus what the rotor inertia and the gear's viscous
    ///    friction take: τ_meas = τ_c − B q̈ − d_v q̇ with q̈ averaged over the tick. (The
    ///    Coulomb part of `joint_friction` is not subtracted: rapier does not report it.)
    ///
    /// # Panics
    /// If `q_v` does not have one finite entry per joint: validating commands is the
    /// node's job, never the physics'.
    pub fn step(&mut self, q_v: &[f64]) -> Step {
        let n = self.dof();
        assert!(q_v.len() == n && q_v.iter().all(|x| x.is_finite()), "q_v must hold {n} finite values");
        let q = self.q.clone();
        let qdot = self.qdot.clone();

        let placements = forward_kinematics(&self.model, &q);
        let g_hat = gravity_torques(&self.model, &placements, &self.gravity_base) * (1.0 + self.config.gravity_model_error);
        let d = self.damping_at(&placements);
        let mut tau = vec![0.0; n];
        let mut saturated = vec![false; n];
        for i in 0..n {
            let t = self.config.stiffness[i] * (q_v[i] - q[i]) - d[i] * qdot[i] + g_hat[i];
            let limit = self.effort[i];
            saturated[i] = t.abs() > limit;
            tau[i] = t.clamp(-limit, limit);
        }

        let h = self.world.integration_parameters.dt as f64;
        let t0 = self.time();
        for s in 0..self.config.substeps {
            self.apply_torques(&tau);
            self.scene.before_substep(&mut self.world, t0 + s as f64 * h);
            self.world.step();
            self.scene.after_substep(&self.world, h);
        }
        self.scene.end_tick(self.config.period());
        self.tick += 1;
        self.read_state();

        let dt = self.config.period();
        let viscous = self.config.joint_friction.as_ref().map(|f| f.viscous.clone()).unwrap_or_else(|| vec![0.0; n]);
        let tau_measured = (0..n)
            .map(|i| {
                let qddot = (self.qdot[i] - qdot[i]) / dt;
                tau[i] - self.config.armature[i] * qddot - viscous[i] * self.qdot[i]
            })
            .collect();

        Step {
            tick: self.tick,
            time: self.time(),
            q: self.q.clone(),
            qdot: self.qdot.clone(),
            q_v: q_v.to_vec(),
            tau_cmd: tau,
            saturated,
            tau_measured,
            tool_pose: self.tool_pose(),
            tool_wrench: self.scene.tool_wrench(),
        }
    }

    /// The F/T wrench of the last tick (see [`Step::tool_wrench`]).
    pub fn tool_wrench(&self) -> [f64; 6] {
        self.scene.tool_wrench()
    }

    /// Ground truth of the scene now: per-object contact wrench over the last tick,
    /// articulated objects' joint positions and velocities, the tool pose.
    pub fn truth(&self) -> SceneTruth {
        self.scene.truth(&self.world, self.tick, self.time())
    }

    /// The built scene.
    pub fn scene(&self) -> &scene::Scene {
        &self.scene
    }

    /// Replaces the user torques on the robot's bodies by the joint torques `tau`, about
    /// each joint's current world axis. rapier keeps user torques until reset, so every
    /// substep resets first.
    fn apply_torques(&mut self, tau: &[f64]) {
        for &h in self.child.iter().chain(self.parent.iter()) {
            self.world.bodies[h].reset_torques(false);
        }
        for (i, &t) in tau.iter().enumerate() {
            let rot = self.world.bodies[self.child[i]].position().rotation;
            let torque = (rot * self.local_axis[i]) * t as Real;
            self.world.bodies[self.child[i]].add_torque(torque, false);
            // The reaction on the parent; ignored by rapier when the parent is the fixed base.
            self.world.bodies[self.parent[i]].add_torque(-torque, false);
        }
    }
}

fn inertia_diagonal(model: &RobotModel, placements: &Placements) -> Vec<f64> {
    joint_space_inertia(model, placements).diagonal().iter().copied().collect()
}
