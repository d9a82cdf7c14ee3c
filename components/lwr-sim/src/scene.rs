//! Scenes: the environment of the simulated arm, its contact sensing and ground truth.
//!
//! A [`SceneConfig`] (plain data, from a deploy file) is built by [`LwrSim::new`] into a
//! [`Scene`] of a few simple rapier objects, each with a name. Positions and directions in
//! a [`SceneConfig`] are in the **robot base frame** (the URDF root, x forward, z up); the
//! scene maps them into the world with `SimConfig::base_pose`, so the paper's task frames
//! (force along base x, motion in the base y-z plane, Tables II-IV) hold whatever the
//! mount. With the default mount (identity) world and base coincide.
//!
//! Contact surfaces face −x in front of the robot. The default placements are reachable
//! from [`SceneConfig::suggested_q0`], which puts the flange 0.55 m in front of the base
//! at a height of 0.6 m with the tool z axis along +x (see [`Q0_FRONT`]).
//!
//! Wrench convention (the F/T-sensor one): every wrench this module reports is the wrench
//! **exerted by the robot on the environment**, world frame, `[f; m]`. Pressing into a
//! surface along +x reads f_x > 0, which is what the wrench task σ = J^{T+} K (q_v − q)
//! predicts.
//!
//! [`LwrSim::new`]: crate::LwrSim::new

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rapier3d::dynamics::CoefficientCombineRule;
use rapier3d::geometry::NEW_CONTACT_BIT;
use rapier3d::prelude::*;
use rapier3d::utils::OrthonormalBasis;
use serde::{Deserialize, Serialize};

use crate::visual::Primitive;
use crate::SimError;
use strata_runtime::Problem;

/// A start configuration for the front scenes: flange at (0.55, 0, 0.6) m in the base
/// frame, tool z axis along +x (q2 = −13.7°, q4 = 91.0°, q6 = 14.7°; the elbow up).
pub const Q0_FRONT: [f64; 7] = [0.0, -0.2393, 0.0, 1.5884, 0.0, 0.2569, 0.0];

/// A start configuration for the paper scene: flange at (0.45, 0, 0.6) m, tool along +x,
/// so that a 0.1 m pen reaches x = 0.55 m.
pub const Q0_PEN: [f64; 7] = [0.0, 0.005, 0.0, 1.8631, 0.0, 0.2873, 0.0];

fn default_friction() -> f64 {
    0.3
}

/// The environment of the arm. `{"kind": "free_space"}` is the default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum SceneConfig {
    /// Nothing but the arm (and gravity).
    #[default]
    FreeSpace,
    /// A curved plate on a spring, stiffness unknown to the controller.
    FlexibleSurface(FlexibleSurface),
    /// A rigid plane to wipe.
    Table(Plane),
    /// A plane to draw on, and a pen on the tool.
    Paper(Paper),
    /// A box that appears in the path at a given time, and optionally a surface.
    Obstacle(Obstacle),
    /// A spring-loaded revolute door whose handle the tool holds from the start.
    Door(Door),
    /// A prismatic drawer with dry friction whose handle the tool holds from the start.
    Drawer(Drawer),
    /// A person pushing one link with a force profile.
    PersonPush(PersonPush),
}

impl SceneConfig {
    /// A start configuration from which the scene's default placement is reachable:
    /// [`Q0_PEN`] for the paper, [`Q0_FRONT`] otherwise (flange 0.55 m in front, 0.6 m
    /// high, tool along +x). Door and drawer put their handle at the tool's start pose,
    /// so any q0 works for them.
    pub fn suggested_q0(&self) -> [f64; 7] {
        match self {
            SceneConfig::Paper(_) => Q0_PEN,
            _ => Q0_FRONT,
        }
    }

    /// The scene's name for logs ("free_space", "door", ...).
    pub fn kind(&self) -> &'static str {
        match self {
            SceneConfig::FreeSpace => "free_space",
            SceneConfig::FlexibleSurface(_) => "flexible_surface",
            SceneConfig::Table(_) => "table",
            SceneConfig::Paper(_) => "paper",
            SceneConfig::Obstacle(_) => "obstacle",
            SceneConfig::Door(_) => "door",
            SceneConfig::Drawer(_) => "drawer",
            SceneConfig::PersonPush(_) => "person_push",
        }
    }
}

/// A curved plate (a sphere cap of large radius, convex towards the robot)
/// on a prismatic joint along base x, held by a spring: pressed by δ it pushes back with
/// k·δ (a ForceBased, hence implicit, spring motor of rapier) plus c·δ̇.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FlexibleSurface {
    /// Object name (Truth).
    pub name: String,
    /// The apex of the surface at rest (the point nearest the robot), base frame, m.
    pub position: [f64; 3],
    /// Spring stiffness k along base x, N/m (the controller does not know it).
    pub stiffness_n_per_m: f64,
    /// Spring damping c, N·s/m.
    pub damping_n_s_per_m: f64,
    /// Mass of the plate, kg.
    pub mass_kg: f64,
    /// Radius of curvature, m: the surface is a sphere cap of this radius (only the cap
    /// in front of the robot is ever touched), curved along base y and z alike.
    pub radius_m: f64,
    /// Contact friction coefficient μ.
    pub friction: f64,
}

impl Default for FlexibleSurface {
    fn default() -> Self {
        FlexibleSurface {
            name: "surface".into(),
            position: [0.6, 0.0, 0.6],
            stiffness_n_per_m: 2000.0,
            damping_n_s_per_m: 40.0,
            mass_kg: 1.0,
            radius_m: 1.0,
            friction: default_friction(),
        }
    }
}

/// A rigid, fixed plane (a thin box) whose front face passes through `position` with
/// outward normal `normal`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Plane {
    /// Object name (Truth).
    pub name: String,
    /// Centre of the front face, base frame, m.
    pub position: [f64; 3],
    /// Outward normal of the front face, base frame (normalised here). Default −x: the
    /// face looks at the robot and the force is along +x (Table III).
    pub normal: [f64; 3],
    /// Extent of the face, m (along base y and z for the default normal).
    pub size: [f64; 2],
    /// Thickness behind the face, m.
    pub thickness: f64,
    /// Contact friction coefficient μ.
    pub friction: f64,
}

impl Default for Plane {
    fn default() -> Self {
        Plane { name: "table".into(), position: [0.6, 0.0, 0.6], normal: [-1.0, 0.0, 0.0], size: [0.8, 0.8], thickness: 0.04, friction: default_friction() }
    }
}

/// A plane to draw on and a pen fixed to the tool along its z axis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Paper {
    /// The drawing plane (default name "paper", face at x = 0.57 m: 2 cm in front of the
    /// pen tip at [`Q0_PEN`]).
    pub plane: Plane,
    /// Pen length from the flange to the tip, m (a capsule collider on the tool link).
    pub pen_length: f64,
    /// Pen radius (= radius of its rounded tip), m.
    pub pen_radius: f64,
}

impl Default for Paper {
    fn default() -> Self {
        Paper { plane: Plane { name: "paper".into(), position: [0.57, 0.0, 0.6], ..Plane::default() }, pen_length: 0.1, pen_radius: 0.005 }
    }
}

/// A fixed box that is not there before `appear_at_s` and collides from then on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Obstacle {
    /// Object name (Truth).
    pub name: String,
    /// Simulated time at which it appears, s.
    pub appear_at_s: f64,
    /// Centre of the box, base frame, m. Default: 0.12 m to the +y side of the flange at
    /// [`Q0_FRONT`], in the path of a motion along +y.
    pub position: [f64; 3],
    /// Half extents along base x, y, z, m.
    pub half_extents: [f64; 3],
    /// Contact friction coefficient μ.
    pub friction: f64,
    /// The surface the tracking runs on, if any (e.g. a table).
    pub surface: Option<Plane>,
    /// Or a flexible surface (surface tracking with an obstacle, section VI-B a).
    pub flexible_surface: Option<FlexibleSurface>,
}

impl Default for Obstacle {
    fn default() -> Self {
        Obstacle {
            name: "obstacle".into(),
            appear_at_s: 1.0,
            position: [0.55, 0.15, 0.6],
            half_extents: [0.05, 0.03, 0.1],
            friction: default_friction(),
            surface: None,
            flexible_surface: None,
        }
    }
}

/// How the tool holds a handle: a stiff 6-axis spring (a compliant gripper), implicit in
/// rapier (ForceBased motors on all six axes of a free joint), so that its wrench is
/// known exactly: f = k_lin δp + d_lin δv, m = k_ang δθ + d_ang δω (δ = tool − handle).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Grasp {
    /// Linear stiffness, N/m.
    pub linear_stiffness: f64,
    /// Linear damping, N·s/m.
    pub linear_damping: f64,
    /// Angular stiffness, N·m/rad.
    pub angular_stiffness: f64,
    /// Angular damping, N·m·s/rad.
    pub angular_damping: f64,
    /// The handle turns freely in the gripper about the tool y axis (a bar held across
    /// the fingers: the paper's Table VI leaves this rotation free "as the gripper
    /// geometry allows rotation around y_ee when grasping a handle"): no stiffness about
    /// it, only `angular_damping`.
    pub free_about_tool_y: bool,
}

impl Default for Grasp {
    fn default() -> Self {
        Grasp { linear_stiffness: 2.0e4, linear_damping: 100.0, angular_stiffness: 200.0, angular_damping: 2.0, free_about_tool_y: false }
    }
}

/// Which side of the handle the hinge is on, seen from the robot (looking along +x).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HingeSide {
    /// Hinge at +y of the handle.
    Left,
    /// Hinge at −y of the handle.
    Right,
}

/// A door on a revolute joint with a torsion spring, its handle held by the tool.
///
/// The handle is at the tool's pose at q0 (grasped from the start); the hinge is
/// `radius_m` to the `hinge_side` of it (± base y). The door opens towards the robot
/// (the handle moves along −x at first): joint position 0 = closed (a stop), positive =
/// open. Allowed motion of the handle: the circle about the hinge axis; orthogonal: the
/// radial (y) and axial (z) directions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Door {
    /// Object name (Truth).
    pub name: String,
    /// Hinge axis, base frame (normalised; must be orthogonal to base y).
    pub hinge_axis: [f64; 3],
    /// Distance from the hinge axis to the handle, m.
    pub radius_m: f64,
    /// Side of the hinge.
    pub hinge_side: HingeSide,
    /// Torsion spring, N·m/rad (towards closed).
    pub stiffness_nm_per_rad: f64,
    /// Hinge damping, N·m·s/rad.
    pub damping_nm_s_per_rad: f64,
    /// Opening limit, rad.
    pub max_angle_rad: f64,
    /// Mass of the door leaf, kg (a uniform leaf from hinge to handle).
    pub mass_kg: f64,
    /// Optional check: where the handle should be (base frame); if given, the tool at q0
    /// must be within 5 mm of it.
    pub handle_position: Option<[f64; 3]>,
    /// The grasp.
    pub grasp: Grasp,
}

/// A door's hinge in the world: see [`Door::hinge`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hinge {
    /// A point on the hinge axis.
    pub point: Vector3<f64>,
    /// The axis, oriented so that opening is a positive rotation.
    pub axis: Vector3<f64>,
    /// Unit vector from the hinge towards the handle.
    pub towards_handle: Vector3<f64>,
}

impl Door {
    /// The hinge for a handle at `handle` (world) and a base rotation `rot`: a point on
    /// the axis, the axis oriented so that opening (the handle towards base −x) is a
    /// positive rotation, and the unit vector from the hinge towards the handle.
    pub fn hinge(&self, rot: &UnitQuaternion<f64>, handle: &Vector3<f64>) -> Result<Hinge, SimError> {
        let axis = rot * unit(self.hinge_axis, "hinge_axis")?;
        let y = rot * Vector3::y();
        let side = match self.hinge_side {
            HingeSide::Left => y,
            HingeSide::Right => -y,
        };
        let hinge = handle + side * self.radius_m;
        // The door frame: origin at the hinge, x = the hinge axis, y towards the handle.
        // Opening (handle towards −x) is then a positive rotation about x when
        // (axis × (handle − hinge)) points along −x.
        let towards = -side;
        let mut ax = axis;
        if ax.cross(&towards).dot(&(rot * Vector3::x())) > 0.0 {
            ax = -ax;
        }
        Ok(Hinge { point: hinge, axis: ax, towards_handle: towards })
    }
}

/// The true allowed motion of a grasped door or drawer, world frame: what the
/// controller does not know and an evaluation compares the estimate with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Mechanism {
    /// A hinge through `hinge` about the unit `axis` (positive = opening); the handle at
    /// rest at `handle`.
    Revolute { hinge: Vector3<f64>, axis: Vector3<f64>, handle: Vector3<f64> },
    /// A slide along the unit `axis` (positive = opening) from `handle`.
    Prismatic { axis: Vector3<f64>, handle: Vector3<f64> },
}

impl Mechanism {
    /// The handle at joint position `position` (rad or m; Truth's `ObjectJointTruth`).
    pub fn handle(&self, position: f64) -> Vector3<f64> {
        match *self {
            Mechanism::Revolute { hinge, axis, handle } => {
                let r = UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), position);
                hinge + r * (handle - hinge)
            }
            Mechanism::Prismatic { axis, handle } => handle + axis * position,
        }
    }

    /// Unit direction in which the handle can move (opening) at `position`.
    pub fn direction(&self, position: f64) -> Vector3<f64> {
        match *self {
            Mechanism::Revolute { hinge, axis, .. } => axis.cross(&(self.handle(position) - hinge)).normalize(),
            Mechanism::Prismatic { axis, .. } => axis,
        }
    }

    /// Path length of the handle from rest to `position`, m.
    pub fn travel(&self, position: f64) -> f64 {
        match *self {
            Mechanism::Revolute { hinge, handle, .. } => (handle - hinge).norm() * position,
            Mechanism::Prismatic { .. } => position,
        }
    }
}

impl SceneConfig {
    /// The door's or drawer's [`Mechanism`] for a base pose `mount` and the tool position
    /// at q0 in the world (where the scene puts the handle); `None` for other scenes.
    pub fn mechanism(&self, mount: &Isometry3<f64>, tool_at_q0: &Vector3<f64>) -> Result<Option<Mechanism>, SimError> {
        Ok(match self {
            SceneConfig::Door(d) => {
                let Hinge { point: hinge, axis, .. } = d.hinge(&mount.rotation, tool_at_q0)?;
                Some(Mechanism::Revolute { hinge, axis, handle: *tool_at_q0 })
            }
            SceneConfig::Drawer(d) => Some(Mechanism::Prismatic { axis: d.frame(&mount.rotation, tool_at_q0)?.1, handle: *tool_at_q0 }),
            _ => None,
        })
    }
}

impl Default for Door {
    fn default() -> Self {
        Door {
            name: "door".into(),
            hinge_axis: [0.0, 0.0, 1.0],
            radius_m: 0.5,
            hinge_side: HingeSide::Left,
            stiffness_nm_per_rad: 5.0,
            damping_nm_s_per_rad: 2.0,
            max_angle_rad: 1.6,
            mass_kg: 4.0,
            handle_position: None,
            grasp: Grasp::default(),
        }
    }
}

/// A drawer on a prismatic joint with dry friction, its handle held by the tool (at the
/// tool's pose at q0). Joint position 0 = closed (a stop), positive = pulled out along
/// `axis`, up to `travel_m`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Drawer {
    /// Object name (Truth).
    pub name: String,
    /// Opening direction, base frame (normalised). Default: towards the robot, 30° from
    /// base −x in the x-y plane, (−cos 30°, sin 30°, 0).
    pub axis: [f64; 3],
    /// Travel limit, m.
    pub travel_m: f64,
    /// Dry (Coulomb) friction force of the slide, N (a velocity motor whose force is
    /// capped at this value: stiction below it, sliding at it).
    pub friction_n: f64,
    /// Viscous friction of the slide, N·s/m.
    pub damping_n_s_per_m: f64,
    /// Mass of the drawer, kg.
    pub mass_kg: f64,
    /// Optional check of the handle position, as for [`Door`].
    pub handle_position: Option<[f64; 3]>,
    /// The grasp.
    pub grasp: Grasp,
}

impl Default for Drawer {
    fn default() -> Self {
        Drawer {
            name: "drawer".into(),
            axis: [-(30f64.to_radians().cos()), 30f64.to_radians().sin(), 0.0],
            travel_m: 0.3,
            friction_n: 3.0,
            damping_n_s_per_m: 5.0,
            mass_kg: 2.0,
            handle_position: None,
            grasp: Grasp::default(),
        }
    }
}

/// A person pushing a link: force `magnitude_n · direction` on link `link` at `point`,
/// from `start_s` for `duration_s`, ramped up and down linearly over `ramp_s` (0 = a
/// step). Optionally on a surface scene as well.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PersonPush {
    /// Name (Truth: the force the robot exerts on the person, −f).
    pub name: String,
    /// Link index 1..=7 (7 = the flange link).
    pub link: usize,
    /// Point of application in the link frame, m.
    pub point: [f64; 3],
    /// Direction, base frame (normalised).
    pub direction: [f64; 3],
    /// Force magnitude, N.
    pub magnitude_n: f64,
    /// Start, s.
    pub start_s: f64,
    /// Duration (including the ramps), s.
    pub duration_s: f64,
    /// Ramp time, s.
    pub ramp_s: f64,
}

impl Default for PersonPush {
    fn default() -> Self {
        PersonPush {
            name: "person".into(),
            link: 4,
            point: [0.0, 0.0, 0.0],
            direction: [0.0, 1.0, 0.0],
            magnitude_n: 10.0,
            start_s: 1.0,
            duration_s: 3.0,
            ramp_s: 0.2,
        }
    }
}

impl PersonPush {
    /// The profile's scale factor in [0, 1] at time `t`.
    pub fn profile(&self, t: f64) -> f64 {
        let tau = t - self.start_s;
        if tau < 0.0 || tau > self.duration_s {
            return 0.0;
        }
        if self.ramp_s <= 0.0 {
            return 1.0;
        }
        (tau / self.ramp_s).min((self.duration_s - tau) / self.ramp_s).clamp(0.0, 1.0)
    }
}

/// The contact wrench on one environment object (maps to strata-schemas `ContactTruth`).
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectContact {
    pub object: String,
    /// Force exerted on the object by the robot, world frame, N (averaged over the tick).
    pub force: [f64; 3],
    /// Torque exerted on the object by the robot about the object's origin (its body
    /// frame: the plate's sphere centre, the box centre, the door's hinge point, the
    /// drawer's handle at rest), world frame, N·m.
    pub torque: [f64; 3],
}

/// The joint coordinate of one articulated object (maps to `ObjectJointTruth`).
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectJoint {
    pub object: String,
    /// rad (door) or m (drawer, flexible surface: displacement along +x, pressed in > 0).
    pub position: f64,
    /// rad/s or m/s.
    pub velocity: f64,
}

/// Ground truth of the scene (maps to strata-schemas `Truth`, with seq = tick).
#[derive(Debug, Clone, PartialEq)]
pub struct SceneTruth {
    pub tick: u64,
    pub time: f64,
    /// True tool pose in the world.
    pub tool_pose: Isometry3<f64>,
    /// One entry per contact object of the scene, always present (zero when untouched).
    pub contacts: Vec<ObjectContact>,
    /// One entry per articulated object (flexible surface, door, drawer).
    pub objects: Vec<ObjectJoint>,
}

#[derive(Debug, Clone, Copy)]
enum JointKind {
    /// Displacement along the axis.
    Prismatic,
    /// Rotation about the axis.
    Revolute,
}

/// An articulated object's joint, read from the body poses.
#[derive(Debug, Clone)]
struct ObjJoint {
    kind: JointKind,
    /// World axis.
    axis: Vector3<f64>,
    /// Body pose at rest.
    rest: Isometry3<f64>,
}

#[derive(Debug, Clone)]
struct GraspState {
    /// Handle frame on the object body (local): where the tool origin sits at rest.
    local: Isometry3<f64>,
    cfg: Grasp,
}

#[derive(Debug, Clone)]
struct Object {
    name: String,
    body: RigidBodyHandle,
    colliders: Vec<ColliderHandle>,
    joint: Option<ObjJoint>,
    grasp: Option<GraspState>,
    /// Appears at this time (collider disabled before).
    appear_at: Option<f64>,
    /// Force and torque impulse on the object by the robot over the current tick.
    impulse: [f64; 6],
    /// The wrench averaged over the last tick.
    wrench: [f64; 6],
}

/// A built scene: the objects in the rapier world and the per-tick sensing.
#[derive(Debug, Clone)]
pub struct Scene {
    config: SceneConfig,
    objects: Vec<Object>,
    robot_bodies: Vec<RigidBodyHandle>,
    tool: RigidBodyHandle,
    push: Option<(PersonPush, RigidBodyHandle, Vector3<f64>)>,
    /// Tool wrench impulse over the current tick, about the tool origin.
    tool_impulse: [f64; 6],
    tool_wrench: [f64; 6],
    push_wrench: [f64; 3],
}

fn v3(a: [f64; 3]) -> Vector3<f64> {
    Vector3::new(a[0], a[1], a[2])
}

fn to_rapier(v: &Vector3<f64>) -> Vector {
    Vector::new(v.x as Real, v.y as Real, v.z as Real)
}

fn from_rapier(v: Vector) -> Vector3<f64> {
    Vector3::new(v.x as f64, v.y as f64, v.z as f64)
}

fn unit(a: [f64; 3], key: &str) -> Result<Vector3<f64>, Problem> {
    let v = v3(a);
    let n = v.norm();
    if !(n.is_finite() && n > 1e-9) {
        return Err(Problem::new(key, format!("must be a non-zero finite vector, got {a:?}")));
    }
    Ok(v / n)
}

fn positive(x: f64, key: &str) -> Result<(), Problem> {
    if x.is_finite() && x > 0.0 {
        Ok(())
    } else {
        Err(Problem::new(key, format!("must be positive, got {x}")))
    }
}

fn non_negative(x: f64, key: &str) -> Result<(), Problem> {
    if x.is_finite() && x >= 0.0 {
        Ok(())
    } else {
        Err(Problem::new(key, format!("must be finite and non-negative, got {x}")))
    }
}

fn finite(v: &[f64], key: &str) -> Result<(), Problem> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(Problem::new(key, format!("must be finite, got {v:?}")))
    }
}

impl SceneConfig {
    /// What the scene refuses in its config for a robot of `n` links (keys relative to the
    /// `[scene]` table). Building it ([`LwrSim::from_urdf`]) checks this first; the one
    /// fact that needs the arm at its start, where a handle is, is
    /// [`SceneConfig::check_start`].
    ///
    /// [`LwrSim::from_urdf`]: crate::LwrSim::from_urdf
    pub fn check(&self, n: usize) -> Result<(), Problem> {
        match self {
            SceneConfig::FreeSpace => Ok(()),
            SceneConfig::FlexibleSurface(c) => c.check(),
            SceneConfig::Table(p) => p.check(),
            SceneConfig::Paper(p) => {
                positive(p.pen_length, "pen_length")?;
                positive(p.pen_radius, "pen_radius")?;
                if p.pen_radius * 2.0 > p.pen_length {
                    return Err(Problem::new("pen_length", "must exceed the pen's diameter"));
                }
                p.plane.check().map_err(|e| e.under("plane"))
            }
            SceneConfig::Obstacle(o) => {
                for x in o.half_extents {
                    positive(x, "half_extents")?;
                }
                non_negative(o.friction, "friction")?;
                finite(&[o.appear_at_s], "appear_at_s")?;
                if let Some(s) = &o.surface {
                    if s.name == o.name {
                        return Err(Problem::new("surface.name", "the obstacle and its surface need different names"));
                    }
                    s.check().map_err(|e| e.under("surface"))?;
                }
                if let Some(f) = &o.flexible_surface {
                    if f.name == o.name || o.surface.as_ref().is_some_and(|s| s.name == f.name) {
                        return Err(Problem::new("flexible_surface.name", "the obstacle and its surfaces need different names"));
                    }
                    f.check().map_err(|e| e.under("flexible_surface"))?;
                }
                Ok(())
            }
            SceneConfig::Door(d) => {
                if unit(d.hinge_axis, "hinge_axis")?.dot(&Vector3::y()).abs() > 1e-6 {
                    return Err(Problem::new("hinge_axis", "must be orthogonal to base y"));
                }
                positive(d.radius_m, "radius_m")?;
                non_negative(d.stiffness_nm_per_rad, "stiffness_nm_per_rad")?;
                non_negative(d.damping_nm_s_per_rad, "damping_nm_s_per_rad")?;
                positive(d.max_angle_rad, "max_angle_rad")?;
                positive(d.mass_kg, "mass_kg")?;
                finite(&d.handle_position.unwrap_or_default(), "handle_position")?;
                d.grasp.check().map_err(|e| e.under("grasp"))
            }
            SceneConfig::Drawer(d) => {
                unit(d.axis, "axis")?;
                positive(d.travel_m, "travel_m")?;
                non_negative(d.friction_n, "friction_n")?;
                non_negative(d.damping_n_s_per_m, "damping_n_s_per_m")?;
                positive(d.mass_kg, "mass_kg")?;
                finite(&d.handle_position.unwrap_or_default(), "handle_position")?;
                d.grasp.check().map_err(|e| e.under("grasp"))
            }
            SceneConfig::PersonPush(p) => {
                if !(1..=n).contains(&p.link) {
                    return Err(Problem::new("link", format!("must be 1..={n}, got {}", p.link)));
                }
                unit(p.direction, "direction")?;
                non_negative(p.magnitude_n, "magnitude_n")?;
                non_negative(p.duration_s, "duration_s")?;
                non_negative(p.ramp_s, "ramp_s")?;
                finite(&[p.start_s], "start_s")?;
                finite(&p.point, "point")
            }
        }
    }

    /// What the scene refuses in the arm's start: a door's or drawer's `handle_position`
    /// more than 5 mm from the tool at q0 (`tool`, world frame; `mount` the base pose).
    pub fn check_start(&self, mount: &Isometry3<f64>, tool: &Isometry3<f64>) -> Result<(), Problem> {
        let expected = match self {
            SceneConfig::Door(d) => d.handle_position,
            SceneConfig::Drawer(d) => d.handle_position,
            _ => None,
        };
        if let Some(h) = expected {
            let p = mount * nalgebra::Point3::from(v3(h));
            let d = (p.coords - tool.translation.vector).norm();
            if d.is_nan() || d > 5e-3 {
                return Err(Problem::new("handle_position", format!("{h:?} is {d:.3} m from the tool at q0: the handle must be grasped at the start")));
            }
        }
        Ok(())
    }
}

impl FlexibleSurface {
    fn check(&self) -> Result<(), Problem> {
        positive(self.stiffness_n_per_m, "stiffness_n_per_m")?;
        non_negative(self.damping_n_s_per_m, "damping_n_s_per_m")?;
        positive(self.mass_kg, "mass_kg")?;
        positive(self.radius_m, "radius_m")?;
        non_negative(self.friction, "friction")?;
        finite(&self.position, "position")
    }
}

impl Plane {
    fn check(&self) -> Result<(), Problem> {
        unit(self.normal, "normal")?;
        positive(self.size[0], "size")?;
        positive(self.size[1], "size")?;
        positive(self.thickness, "thickness")?;
        non_negative(self.friction, "friction")?;
        finite(&self.position, "position")
    }
}

impl Grasp {
    fn check(&self) -> Result<(), Problem> {
        positive(self.linear_stiffness, "linear_stiffness")?;
        positive(self.angular_stiffness, "angular_stiffness")?;
        non_negative(self.linear_damping, "linear_damping")?;
        non_negative(self.angular_damping, "angular_damping")
    }
}

/// The rotation taking `from` onto `to`, well defined when antiparallel.
pub fn rotation_between(from: &Vector3<f64>, to: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::rotation_between(from, to).unwrap_or_else(|| {
        // Antiparallel: half a turn about any axis orthogonal to `from`.
        let ortho = if from.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
        let axis = nalgebra::Unit::new_normalize(from.cross(&ortho));
        UnitQuaternion::from_axis_angle(&axis, std::f64::consts::PI)
    })
}

/// Where a scene object's body sits at rest and its collider: the one place for these
/// numbers, read by the physics ([`Scene::build`]) and the picture
/// ([`SceneConfig::shapes`]) alike.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Layout {
    /// The body's world pose at rest.
    pub body: Isometry3<f64>,
    /// Its collider.
    pub collider: Part,
}

/// A collider on a body: its pose in the body frame and its shape.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Part {
    pub local: Isometry3<f64>,
    pub primitive: Primitive,
}

impl Part {
    /// The rapier collider of this shape at its place on the body.
    fn builder(&self) -> ColliderBuilder {
        let b = match self.primitive {
            Primitive::Cuboid { half_extents: h } => ColliderBuilder::cuboid(h.x as Real, h.y as Real, h.z as Real),
            Primitive::Ball { radius } => ColliderBuilder::ball(radius as Real),
        };
        b.position(to_pose(&self.local))
    }

    /// The collider's world pose when its body is at `body`.
    pub fn world(&self, body: &Isometry3<f64>) -> Isometry3<f64> {
        body * self.local
    }
}

impl FlexibleSurface {
    /// The plate: its body frame has its origin at the sphere's centre, `radius_m` behind
    /// the apex along base x, and the base axes; the collider is that ball.
    pub(crate) fn layout(&self, mount: &Isometry3<f64>) -> Layout {
        let x = mount.rotation * Vector3::x();
        let centre = (mount * nalgebra::Point3::from(v3(self.position))).coords + x * self.radius_m;
        Layout {
            body: Isometry3::from_parts(Translation3::from(centre), mount.rotation),
            collider: Part { local: Isometry3::identity(), primitive: Primitive::Ball { radius: self.radius_m } },
        }
    }
}

impl Plane {
    /// The plane: body frame at the face centre with local −x = the outward normal; the
    /// collider a box `thickness` deep behind the face, `size` across it.
    pub(crate) fn layout(&self, mount: &Isometry3<f64>) -> Result<Layout, SimError> {
        let n = mount.rotation * unit(self.normal, "normal")?;
        let r = rotation_between(&-Vector3::x(), &n);
        let centre = mount * nalgebra::Point3::from(v3(self.position));
        let half_extents = Vector3::new(self.thickness / 2.0, self.size[0] / 2.0, self.size[1] / 2.0);
        Ok(Layout {
            body: Isometry3::from_parts(Translation3::from(centre.coords), r),
            collider: Part { local: Isometry3::translation(self.thickness / 2.0, 0.0, 0.0), primitive: Primitive::Cuboid { half_extents } },
        })
    }
}

impl Obstacle {
    /// The box: body frame at its centre with the base axes, the collider that box.
    pub(crate) fn layout(&self, mount: &Isometry3<f64>) -> Layout {
        let centre = mount * nalgebra::Point3::from(v3(self.position));
        Layout {
            body: Isometry3::from_parts(Translation3::from(centre.coords), mount.rotation),
            collider: Part { local: Isometry3::identity(), primitive: Primitive::Cuboid { half_extents: v3(self.half_extents) } },
        }
    }
}

impl Door {
    /// The door's body frame for a handle at `handle` (world) and a base rotation `rot`:
    /// origin at the hinge, x = the hinge axis (opening positive), y towards the handle,
    /// z = x × y (the way the handle moves as the door opens); and the hinge.
    pub(crate) fn frame(&self, rot: &UnitQuaternion<f64>, handle: &Vector3<f64>) -> Result<(Isometry3<f64>, Hinge), SimError> {
        let hinge = self.hinge(rot, handle)?;
        let (ax, towards) = (hinge.axis, hinge.towards_handle);
        let frame = nalgebra::Rotation3::from_basis_unchecked(&[ax, towards, ax.cross(&towards)]);
        Ok((Isometry3::from_parts(Translation3::from(hinge.point), UnitQuaternion::from_rotation_matrix(&frame)), hinge))
    }
}

impl Drawer {
    /// The drawer's body frame for a handle at `handle` (world) and a base rotation
    /// `rot`: origin at the handle at rest, x = the opening direction (the rotation from
    /// x onto it); and that direction, world frame.
    pub(crate) fn frame(&self, rot: &UnitQuaternion<f64>, handle: &Vector3<f64>) -> Result<(Isometry3<f64>, Vector3<f64>), SimError> {
        let axis = rot * unit(self.axis, "axis")?;
        Ok((Isometry3::from_parts(Translation3::from(*handle), rotation_between(&Vector3::x(), &axis)), axis))
    }
}

fn pose_of(world: &PhysicsWorld, h: RigidBodyHandle) -> Isometry3<f64> {
    let iso: nalgebra::Isometry3<f32> = (*world.bodies[h].position()).into();
    iso.cast::<f64>()
}

fn to_pose(iso: &Isometry3<f64>) -> Pose {
    iso.cast::<f32>().into()
}

impl Scene {
    /// No objects (a placeholder until [`Scene::build`] runs).
    pub(crate) fn empty(tool: RigidBodyHandle) -> Scene {
        Scene {
            config: SceneConfig::FreeSpace,
            objects: Vec::new(),
            robot_bodies: Vec::new(),
            tool,
            push: None,
            tool_impulse: [0.0; 6],
            tool_wrench: [0.0; 6],
            push_wrench: [0.0; 3],
        }
    }

    /// Builds `config` into `world`. `mount` is the base pose, `robot_bodies` every body
    /// of the arm, `tool` the tool link's body, `links[i]` the body of link i + 1. Refuses what
    /// [`SceneConfig::check`] and [`SceneConfig::check_start`] refuse.
    pub(crate) fn build(
        config: &SceneConfig,
        world: &mut PhysicsWorld,
        mount: &Isometry3<f64>,
        robot_bodies: Vec<RigidBodyHandle>,
        tool: RigidBodyHandle,
        links: &[RigidBodyHandle],
    ) -> Result<Scene, SimError> {
        config.check(links.len())?;
        let mut scene = Scene {
            config: config.clone(),
            objects: Vec::new(),
            robot_bodies,
            tool,
            push: None,
            tool_impulse: [0.0; 6],
            tool_wrench: [0.0; 6],
            push_wrench: [0.0; 3],
        };
        let rot = mount.rotation;
        match config {
            SceneConfig::FreeSpace => {}
            SceneConfig::FlexibleSurface(c) => scene.add_flexible_surface(world, mount, c)?,
            SceneConfig::Table(p) => scene.add_plane(world, mount, p)?,
            SceneConfig::Paper(p) => {
                scene.add_plane(world, mount, &p.plane)?;
                // A massless capsule along the tool z axis, its rounded tip at pen_length.
                let half = p.pen_length / 2.0 - p.pen_radius;
                let pen = ColliderBuilder::capsule_z(half as Real, p.pen_radius as Real)
                    .position(to_pose(&Isometry3::translation(0.0, 0.0, p.pen_length / 2.0)))
                    .density(0.0)
                    .friction(1.0);
                world.colliders.insert_with_parent(pen, tool, &mut world.bodies);
            }
            SceneConfig::Obstacle(o) => {
                let layout = o.layout(mount);
                let body = world.bodies.insert(RigidBodyBuilder::fixed().pose(to_pose(&layout.body)));
                let collider = layout
                    .collider
                    .builder()
                    .friction(o.friction as Real)
                    .friction_combine_rule(CoefficientCombineRule::Multiply)
                    .enabled(o.appear_at_s <= 0.0);
                let ch = world.colliders.insert_with_parent(collider, body, &mut world.bodies);
                let mut obj = Object::new(&o.name, body, vec![ch], None);
                obj.appear_at = Some(o.appear_at_s);
                scene.objects.push(obj);
                if let Some(s) = &o.surface {
                    scene.add_plane(world, mount, s)?;
                }
                if let Some(f) = &o.flexible_surface {
                    scene.add_flexible_surface(world, mount, f)?;
                }
            }
            SceneConfig::Door(d) => {
                let tool_pose = pose_of(world, tool);
                config.check_start(mount, &tool_pose)?;
                let (door_pose, Hinge { axis: ax, .. }) = d.frame(&rot, &tool_pose.translation.vector)?;
                // A uniform leaf from hinge to handle: COM at r/2, I about the hinge m r²/3.
                let r = d.radius_m;
                let m = d.mass_kg;
                let i_com = m * r * r / 12.0;
                let body = world
                    .bodies
                    .insert(
                        RigidBodyBuilder::dynamic()
                            .pose(to_pose(&door_pose))
                            .can_sleep(false)
                            .additional_mass_properties(MassProperties::new(
                                Vector::new(0.0, (r / 2.0) as Real, 0.0),
                                m as Real,
                                Vector::new(i_com as Real, (m * 0.01) as Real, i_com as Real),
                            )),
                    );
                let ground = world.bodies.insert(RigidBodyBuilder::fixed().pose(to_pose(&door_pose)));
                let joint = RevoluteJointBuilder::new(Vector::X)
                    .motor_model(MotorModel::ForceBased)
                    .motor_position(0.0, d.stiffness_nm_per_rad as Real, d.damping_nm_s_per_rad as Real)
                    .limits([0.0, d.max_angle_rad as Real])
                    .contacts_enabled(false);
                world.impulse_joints.insert(ground, body, joint, true);
                let local = door_pose.inverse() * tool_pose;
                scene.add_grasp(world, &d.name, body, door_pose, JointKind::Revolute, ax, local, &d.grasp)?;
            }
            SceneConfig::Drawer(d) => {
                let tool_pose = pose_of(world, tool);
                config.check_start(mount, &tool_pose)?;
                let (pose, axis) = d.frame(&rot, &tool_pose.translation.vector)?;
                let m = d.mass_kg;
                let body = world.bodies.insert(
                    RigidBodyBuilder::dynamic()
                        .pose(to_pose(&pose))
                        .can_sleep(false)
                        .additional_mass_properties(MassProperties::new(Vector::ZERO, m as Real, Vector::splat((m * 0.02) as Real))),
                );
                let ground = world.bodies.insert(RigidBodyBuilder::fixed().pose(to_pose(&pose)));
                // Dry friction: a velocity motor (target 0) with a damping large enough to
                // stop the slide within a step, its force capped at friction_n; the
                // viscous part goes in the joint's own damping via a second motor term.
                let dt = world.integration_parameters.dt as f64;
                let stiction = if d.friction_n > 0.0 { (50.0 * m / dt).max(1e3) } else { 0.0 };
                let joint = PrismaticJointBuilder::new(Vector::X)
                    .motor_model(MotorModel::ForceBased)
                    .motor_velocity(0.0, (stiction + d.damping_n_s_per_m) as Real)
                    .motor_max_force(if d.friction_n > 0.0 { d.friction_n as Real } else { Real::MAX })
                    .limits([0.0, d.travel_m as Real])
                    .contacts_enabled(false);
                world.impulse_joints.insert(ground, body, joint, true);
                let local = pose.inverse() * tool_pose;
                scene.add_grasp(world, &d.name, body, pose, JointKind::Prismatic, axis, local, &d.grasp)?;
            }
            SceneConfig::PersonPush(p) => {
                let dir = rot * unit(p.direction, "direction")?;
                scene.push = Some((p.clone(), links[p.link - 1], dir));
            }
        }
        if !scene.objects.is_empty() {
            // Contact friction is the object's μ: objects combine by Multiply (which wins
            // over rapier's default Average), the arm's colliders carry μ = 1.
            for &b in &scene.robot_bodies {
                for &c in world.bodies[b].colliders().to_vec().iter() {
                    world.colliders[c].set_friction(1.0);
                }
            }
        }
        Ok(scene)
    }

    fn add_flexible_surface(&mut self, world: &mut PhysicsWorld, mount: &Isometry3<f64>, c: &FlexibleSurface) -> Result<(), SimError> {
        let layout = c.layout(mount);
        let body_pose = layout.body;
        // The spring's axis: the body's x (base x), as the joint below is built.
        let x = body_pose.rotation * Vector3::x();
        let body = world.bodies.insert(
            RigidBodyBuilder::dynamic()
                .pose(to_pose(&body_pose))
                .can_sleep(false)
                .additional_mass_properties(MassProperties::new(Vector::ZERO, c.mass_kg as Real, Vector::splat((c.mass_kg * 0.1) as Real))),
        );
        // A ball: ball-ball contacts are analytic in parry (a ball-cylinder pair
        // goes through GJK, whose contact was seen to drop out for single steps).
        let collider = layout
            .collider
            .builder()
            .density(0.0)
            .friction(c.friction as Real)
            .friction_combine_rule(CoefficientCombineRule::Multiply);
        let ch = world.colliders.insert_with_parent(collider, body, &mut world.bodies);
        let ground = world.bodies.insert(RigidBodyBuilder::fixed().pose(to_pose(&body_pose)));
        let joint = PrismaticJointBuilder::new(Vector::X)
            .motor_model(MotorModel::ForceBased)
            .motor_position(0.0, c.stiffness_n_per_m as Real, c.damping_n_s_per_m as Real)
            .contacts_enabled(false);
        world.impulse_joints.insert(ground, body, joint, true);
        self.objects
            .push(Object::new(&c.name, body, vec![ch], Some(ObjJoint { kind: JointKind::Prismatic, axis: x, rest: body_pose })));
        Ok(())
    }

    fn add_plane(&mut self, world: &mut PhysicsWorld, mount: &Isometry3<f64>, p: &Plane) -> Result<(), SimError> {
        let layout = p.layout(mount)?;
        let body = world.bodies.insert(RigidBodyBuilder::fixed().pose(to_pose(&layout.body)));
        let collider = layout
            .collider
            .builder()
            .friction(p.friction as Real)
            .friction_combine_rule(CoefficientCombineRule::Multiply);
        let ch = world.colliders.insert_with_parent(collider, body, &mut world.bodies);
        self.objects.push(Object::new(&p.name, body, vec![ch], None));
        Ok(())
    }

    #[allow(clippy::too_many_arguments)]
    fn add_grasp(
        &mut self,
        world: &mut PhysicsWorld,
        name: &str,
        body: RigidBodyHandle,
        rest: Isometry3<f64>,
        kind: JointKind,
        axis: Vector3<f64>,
        local: Isometry3<f64>,
        g: &Grasp,
    ) -> Result<(), SimError> {
        let mut b = GenericJointBuilder::new(JointAxesMask::empty())
            .local_frame1(to_pose(&local))
            .local_frame2(Pose::IDENTITY)
            .contacts_enabled(false);
        for (axis, k, d) in [
            (JointAxis::LinX, g.linear_stiffness, g.linear_damping),
            (JointAxis::LinY, g.linear_stiffness, g.linear_damping),
            (JointAxis::LinZ, g.linear_stiffness, g.linear_damping),
            (JointAxis::AngX, g.angular_stiffness, g.angular_damping),
            (JointAxis::AngY, if g.free_about_tool_y { 0.0 } else { g.angular_stiffness }, g.angular_damping),
            (JointAxis::AngZ, g.angular_stiffness, g.angular_damping),
        ] {
            b = b.motor_model(axis, MotorModel::ForceBased).motor_position(axis, 0.0, k as Real, d as Real);
        }
        world.impulse_joints.insert(body, self.tool, b.build(), true);
        let mut obj = Object::new(name, body, Vec::new(), Some(ObjJoint { kind, axis, rest }));
        obj.grasp = Some(GraspState { local, cfg: g.clone() });
        self.objects.push(obj);
        Ok(())
    }

    /// The configuration it was built from.
    pub fn config(&self) -> &SceneConfig {
        &self.config
    }

    /// Names of the objects, in Truth order.
    pub fn object_names(&self) -> Vec<String> {
        self.objects.iter().map(|o| o.name.clone()).collect()
    }

    /// Every object's colliders by object name (what the picture's shapes are checked
    /// against).
    #[cfg(test)]
    pub(crate) fn object_colliders(&self) -> Vec<(String, ColliderHandle)> {
        self.objects.iter().flat_map(|o| o.colliders.iter().map(|c| (o.name.clone(), *c))).collect()
    }

    /// Whether `body` is one of the arm's.
    #[cfg(test)]
    pub(crate) fn is_robot_body(&self, body: RigidBodyHandle) -> bool {
        self.robot_bodies.contains(&body)
    }

    /// Before each physics step at simulated time `t`: obstacles appear, the person pushes.
    pub(crate) fn before_substep(&mut self, world: &mut PhysicsWorld, t: f64) {
        for o in &self.objects {
            if let Some(at) = o.appear_at {
                let on = t >= at;
                for &c in &o.colliders {
                    if world.colliders[c].is_enabled() != on {
                        world.colliders[c].set_enabled(on);
                    }
                }
            }
        }
        if let Some((p, body, dir)) = &self.push {
            let f = dir * (p.magnitude_n * p.profile(t));
            let rb = &mut world.bodies[*body];
            rb.reset_forces(false);
            let at = pose_of_rb(rb) * nalgebra::Point3::from(v3(p.point));
            rb.add_force_at_point(to_rapier(&f), to_rapier(&at.coords), true);
            self.push_wrench = [-f.x, -f.y, -f.z];
        }
    }

    /// After each physics step of length `dt`: accumulates the impulses of the step.
    pub(crate) fn after_substep(&mut self, world: &PhysicsWorld, dt: f64) {
        let tool_pose = pose_of(world, self.tool);
        let tool_origin = tool_pose.translation.vector;
        let tool_colliders: Vec<ColliderHandle> = world.bodies[self.tool].colliders().to_vec();
        // Contacts on the tool colliders: the robot-on-environment wrench about the
        // tool origin.
        for &tc in &tool_colliders {
            for pair in world.contact_pairs_with(tc) {
                let tool_is_1 = pair.collider1 == tc;
                for (p, f) in pair_forces(pair, world) {
                    // `f` acts on collider1's body; on the environment it is −f when the
                    // tool is collider1, +f otherwise.
                    let on_env = if tool_is_1 { -f } else { f };
                    let m = (p - tool_origin).cross(&on_env);
                    add6(&mut self.tool_impulse, &on_env, &m, dt);
                }
            }
        }
        for o in &mut self.objects {
            let origin = pose_of(world, o.body).translation.vector;
            for &oc in &o.colliders {
                for pair in world.contact_pairs_with(oc) {
                    let other = if pair.collider1 == oc { pair.collider2 } else { pair.collider1 };
                    let other_body = world.colliders.get(other).and_then(|c| c.parent());
                    if !other_body.is_some_and(|b| self.robot_bodies.contains(&b)) {
                        continue;
                    }
                    let obj_is_1 = pair.collider1 == oc;
                    for (p, f) in pair_forces(pair, world) {
                        let on_obj = if obj_is_1 { f } else { -f };
                        let m = (p - origin).cross(&on_obj);
                        add6(&mut o.impulse, &on_obj, &m, dt);
                    }
                }
            }
            if let Some(g) = &o.grasp {
                // The spring between the handle frame and the tool frame pulls the handle
                // towards the tool: the force the tool exerts on the handle is k δp + d δv
                // with δ = tool − handle, the torque k_ang δθ + d_ang δω (δθ the rotation
                // vector from the handle's to the tool's orientation), at the handle point.
                let handle = pose_of(world, o.body) * g.local;
                let dp = tool_origin - handle.translation.vector;
                let dth = (tool_pose.rotation * handle.rotation.inverse()).scaled_axis();
                let rb_o = &world.bodies[o.body];
                let rb_t = &world.bodies[self.tool];
                let hp = to_rapier(&handle.translation.vector);
                let dv = from_rapier(rb_t.velocity_at_point(hp)) - from_rapier(rb_o.velocity_at_point(hp));
                let dw = from_rapier(rb_t.angvel()) - from_rapier(rb_o.angvel());
                let f = dp * g.cfg.linear_stiffness + dv * g.cfg.linear_damping;
                let mut sprung = dth;
                if g.cfg.free_about_tool_y {
                    let y = tool_pose.rotation * Vector3::y();
                    sprung -= y * dth.dot(&y);
                }
                let m_tool = sprung * g.cfg.angular_stiffness + dw * g.cfg.angular_damping;
                // Wrench at the handle point ≈ tool origin; shift to the tool origin
                // exactly, and to the object's origin for Truth.
                let m_at_tool = m_tool + (handle.translation.vector - tool_origin).cross(&f);
                add6(&mut self.tool_impulse, &f, &m_at_tool, dt);
                let m_obj = m_tool + (handle.translation.vector - origin).cross(&f);
                add6(&mut o.impulse, &f, &m_obj, dt);
            }
        }
    }

    /// At the end of a tick of length `period`: the averages of the tick.
    pub(crate) fn end_tick(&mut self, period: f64) {
        for i in 0..6 {
            self.tool_wrench[i] = self.tool_impulse[i] / period;
            self.tool_impulse[i] = 0.0;
        }
        for o in &mut self.objects {
            for i in 0..6 {
                o.wrench[i] = o.impulse[i] / period;
                o.impulse[i] = 0.0;
            }
        }
    }

    /// The F/T wrench at the tool origin over the last tick (robot on environment, world
    /// frame, [f; m]).
    pub fn tool_wrench(&self) -> [f64; 6] {
        self.tool_wrench
    }

    pub(crate) fn truth(&self, world: &PhysicsWorld, tick: u64, time: f64) -> SceneTruth {
        let mut contacts: Vec<ObjectContact> = self
            .objects
            .iter()
            .map(|o| ObjectContact { object: o.name.clone(), force: [o.wrench[0], o.wrench[1], o.wrench[2]], torque: [o.wrench[3], o.wrench[4], o.wrench[5]] })
            .collect();
        if let Some((p, _, _)) = &self.push {
            contacts.push(ObjectContact { object: p.name.clone(), force: self.push_wrench, torque: [0.0; 3] });
        }
        let objects = self
            .objects
            .iter()
            .filter_map(|o| {
                let j = o.joint.as_ref()?;
                let pose = pose_of(world, o.body);
                let rb = &world.bodies[o.body];
                let (position, velocity) = match j.kind {
                    JointKind::Prismatic => ((pose.translation.vector - j.rest.translation.vector).dot(&j.axis), from_rapier(rb.linvel()).dot(&j.axis)),
                    JointKind::Revolute => ((pose.rotation * j.rest.rotation.inverse()).scaled_axis().dot(&j.axis), from_rapier(rb.angvel()).dot(&j.axis)),
                };
                Some(ObjectJoint { object: o.name.clone(), position, velocity })
            })
            .collect();
        SceneTruth { tick, time, tool_pose: pose_of(world, self.tool), contacts, objects }
    }
}

impl Object {
    fn new(name: &str, body: RigidBodyHandle, colliders: Vec<ColliderHandle>, joint: Option<ObjJoint>) -> Self {
        Object { name: name.to_string(), body, colliders, joint, grasp: None, appear_at: None, impulse: [0.0; 6], wrench: [0.0; 6] }
    }
}

fn pose_of_rb(rb: &RigidBody) -> Isometry3<f64> {
    let iso: nalgebra::Isometry3<f32> = (*rb.position()).into();
    iso.cast::<f64>()
}

fn add6(acc: &mut [f64; 6], f: &Vector3<f64>, m: &Vector3<f64>, dt: f64) {
    acc[0] += f.x * dt;
    acc[1] += f.y * dt;
    acc[2] += f.z * dt;
    acc[3] += m.x * dt;
    acc[4] += m.y * dt;
    acc[5] += m.z * dt;
}

/// The contact forces of one pair over the last physics step, as (world point, force on
/// collider1's body): normal and friction impulses of the solver's contacts, divided by
/// the step length. rapier applies `impulse · d` to body 1 with d = −normal, and the
/// friction impulse along its deterministic tangent basis (t1 = d.orthonormal_vector(),
/// t2 = d × t1, as `compute_tangent_contact_directions` builds it).
fn pair_forces(pair: &ContactPair, world: &PhysicsWorld) -> Vec<(Vector3<f64>, Vector3<f64>)> {
    let dt = world.integration_parameters.dt as f64;
    let mut out = Vec::new();
    if dt <= 0.0 {
        return out;
    }
    for manifold in pair.solver_manifolds() {
        let d = -manifold.data.normal;
        let t1 = d.orthonormal_vector();
        let t2 = d.cross(t1);
        for sc in &manifold.data.solver_contacts {
            let cid = (sc.contact_id[0] & !NEW_CONTACT_BIT) as usize;
            let Some(point) = manifold.points.get(cid) else {
                continue;
            };
            let data = &point.data;
            let imp = d * data.impulse + t1 * data.tangent_impulse.x + t2 * data.tangent_impulse.y;
            let (p1, p2) = manifold.data.solver_contact_world_points(sc, &world.bodies);
            let p = (from_rapier(p1) + from_rapier(p2)) * 0.5;
            out.push((p, from_rapier(imp) / dt));
        }
    }
    out
}
