//! What a scene looks like: every object as a box or a ball at its world pose at rest,
//! how it moves with its joint coordinate and when it appears. Plain data for viewers —
//! the recording's `/scene` channel and `strata render` (strata-launch) draw it.
//!
//! An object that collides is drawn as its collider: the pose and size come from the
//! same function the physics builds it with (the layouts in [`scene`](crate::scene)), so
//! a picture cannot drift from the simulation. The flexible surface is a ball of
//! `radius_m` (only its cap in front of the robot is ever touched), a table or paper a
//! box `thickness` deep behind its face, an obstacle its box (from `appear_at_s` on).
//!
//! Doors and drawers have no collider (the tool holds the handle through a spring), so
//! they get boxes of their own, for the eye only ([`SceneShape::visual_only`]):
//! - a door is a leaf from the hinge to [`DOOR_LEAF_PAST_HANDLE_M`] past the handle,
//!   [`DOOR_LEAF_THICKNESS_M`] thick and [`DOOR_LEAF_HEIGHT_M`] high (along the hinge
//!   axis), centred on the handle in thickness and height: the handle lies in the
//!   leaf's mid-plane, 5 cm in from its far edge, at every opening angle;
//! - a drawer is a box of [`DRAWER_BOX_M`] (depth along the opening axis × width ×
//!   height, the drawer frame's x, y, z) behind the handle: its front face is centred on
//!   the handle and moves with it.
//!
//! Not shapes: the paper scene's pen (a collider on the tool, part of the arm) and a
//! person's push (a force on a link).
//!
//! Motion: an object with a joint moves with Truth's `ObjectJointTruth.position` for its
//! name ([`SceneShape::pose_at`]): the flexible surface slides along base x (m, positive
//! when pressed in), a door turns about its hinge (rad, positive opening), a drawer
//! slides along its axis (m, positive opening).

use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3};

use crate::scene::{Layout, SceneConfig};
use crate::SimError;

/// How far the door leaf reaches past the handle, m.
pub const DOOR_LEAF_PAST_HANDLE_M: f64 = 0.05;
/// Thickness of the door leaf, m.
pub const DOOR_LEAF_THICKNESS_M: f64 = 0.02;
/// Height of the door leaf along the hinge axis, m.
pub const DOOR_LEAF_HEIGHT_M: f64 = 0.6;
/// The drawer's box: depth (along the opening axis, behind the handle), width and
/// height, m.
pub const DRAWER_BOX_M: [f64; 3] = [0.3, 0.4, 0.15];

/// A shape, centred on its pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Primitive {
    /// A box of these half extents along the pose's x, y, z, m.
    Cuboid { half_extents: Vector3<f64> },
    /// A ball of this radius, m.
    Ball { radius: f64 },
}

/// How a shape moves with its object's joint position (Truth's `ObjectJointTruth`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Motion {
    /// It does not.
    None,
    /// About the line through `point` along the unit `axis` (world), by the position in
    /// rad (right-handed about `axis`).
    Revolute { point: Vector3<f64>, axis: Vector3<f64> },
    /// Along the unit `axis` (world), by the position in m.
    Prismatic { axis: Vector3<f64> },
}

/// One shape of a scene.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneShape {
    /// The object's name, as in Truth's contacts and objects.
    pub object: String,
    pub primitive: Primitive,
    /// World pose of the shape's centre at joint position 0.
    pub pose: Isometry3<f64>,
    pub motion: Motion,
    /// Simulated time from which it is there (an obstacle); `None`: always.
    pub appears_at: Option<f64>,
    /// No collider in the simulation (door leaf, drawer box): drawn only.
    pub visual_only: bool,
}

impl SceneShape {
    /// World pose of the shape at joint position `position` (rad or m, Truth's
    /// `ObjectJointTruth.position` for [`SceneShape::object`]).
    pub fn pose_at(&self, position: f64) -> Isometry3<f64> {
        match self.motion {
            Motion::None => self.pose,
            Motion::Revolute { point, axis } => {
                let r = UnitQuaternion::from_axis_angle(&Unit::new_normalize(axis), position);
                Translation3::from(point) * r * Translation3::from(-point) * self.pose
            }
            Motion::Prismatic { axis } => Translation3::from(axis * position) * self.pose,
        }
    }

    /// Whether it is there at simulated time `t`.
    pub fn present_at(&self, t: f64) -> bool {
        self.appears_at.is_none_or(|at| t >= at)
    }
}

/// A shape from a collider's layout; it moves with its body's joint along or about the
/// body's x axis (the axis every scene joint is built on).
fn collider_shape(object: &str, layout: &Layout, motion: Option<bool>, appears_at: Option<f64>) -> SceneShape {
    let x = layout.body.rotation * Vector3::x();
    let motion = match motion {
        None => Motion::None,
        Some(true) => Motion::Revolute { point: layout.body.translation.vector, axis: x },
        Some(false) => Motion::Prismatic { axis: x },
    };
    SceneShape {
        object: object.to_owned(),
        primitive: layout.collider.primitive,
        pose: layout.collider.world(&layout.body),
        motion,
        appears_at,
        visual_only: false,
    }
}

impl SceneConfig {
    /// Every shape of the scene (see the [module docs](self)) for a base pose `mount`
    /// and the tool's world pose at q0 (where a door's or drawer's handle is). Refuses
    /// what building the scene refuses of its directions (a zero normal or axis); the
    /// rest of [`SceneConfig::check`] is the builder's.
    pub fn shapes(&self, mount: &Isometry3<f64>, tool_at_q0: &Isometry3<f64>) -> Result<Vec<SceneShape>, SimError> {
        let handle = tool_at_q0.translation.vector;
        let mut out = Vec::new();
        match self {
            SceneConfig::FreeSpace | SceneConfig::PersonPush(_) => {}
            SceneConfig::FlexibleSurface(c) => out.push(collider_shape(&c.name, &c.layout(mount), Some(false), None)),
            SceneConfig::Table(p) => out.push(collider_shape(&p.name, &p.layout(mount)?, None, None)),
            SceneConfig::Paper(p) => out.push(collider_shape(&p.plane.name, &p.plane.layout(mount)?, None, None)),
            SceneConfig::Obstacle(o) => {
                out.push(collider_shape(&o.name, &o.layout(mount), None, Some(o.appear_at_s)));
                if let Some(s) = &o.surface {
                    out.push(collider_shape(&s.name, &s.layout(mount)?, None, None));
                }
                if let Some(f) = &o.flexible_surface {
                    out.push(collider_shape(&f.name, &f.layout(mount), Some(false), None));
                }
            }
            SceneConfig::Door(d) => {
                let (frame, hinge) = d.frame(&mount.rotation, &handle)?;
                // Door frame: x the hinge axis (height), y towards the handle (width), z
                // the opening direction (thickness).
                let width = d.radius_m + DOOR_LEAF_PAST_HANDLE_M;
                let half_extents = Vector3::new(DOOR_LEAF_HEIGHT_M / 2.0, width / 2.0, DOOR_LEAF_THICKNESS_M / 2.0);
                out.push(SceneShape {
                    object: d.name.clone(),
                    primitive: Primitive::Cuboid { half_extents },
                    pose: frame * Translation3::new(0.0, width / 2.0, 0.0),
                    motion: Motion::Revolute { point: hinge.point, axis: hinge.axis },
                    appears_at: None,
                    visual_only: true,
                });
            }
            SceneConfig::Drawer(d) => {
                let (frame, axis) = d.frame(&mount.rotation, &handle)?;
                let [depth, width, height] = DRAWER_BOX_M;
                out.push(SceneShape {
                    object: d.name.clone(),
                    primitive: Primitive::Cuboid { half_extents: Vector3::new(depth / 2.0, width / 2.0, height / 2.0) },
                    pose: frame * Translation3::new(-depth / 2.0, 0.0, 0.0),
                    motion: Motion::Prismatic { axis },
                    appears_at: None,
                    visual_only: true,
                });
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Door, Drawer, FlexibleSurface, HingeSide, Mechanism, Obstacle, Paper, PersonPush, Plane};
    use crate::{LwrSim, MountPose, SimConfig};

    /// A mount off the origin and turned, so that base and world differ.
    fn mount() -> MountPose {
        MountPose { xyz: [0.1, -0.05, 0.2], rpy: [0.02, -0.03, 0.3] }
    }

    fn sim(scene: SceneConfig) -> LwrSim {
        let q0 = scene.suggested_q0();
        LwrSim::new(SimConfig { scene, base_pose: mount(), ..SimConfig::default() }, &q0).expect("sim")
    }

    fn all_kinds() -> Vec<SceneConfig> {
        vec![
            SceneConfig::FreeSpace,
            SceneConfig::FlexibleSurface(FlexibleSurface::default()),
            SceneConfig::Table(Plane { normal: [-1.0, 0.2, 0.1], ..Plane::default() }),
            SceneConfig::Paper(Paper::default()),
            SceneConfig::Obstacle(Obstacle::default()),
            SceneConfig::Obstacle(Obstacle {
                surface: Some(Plane { position: [0.65, 0.0, 0.6], ..Plane::default() }),
                flexible_surface: Some(FlexibleSurface { position: [0.7, 0.0, 0.3], ..FlexibleSurface::default() }),
                ..Obstacle::default()
            }),
            SceneConfig::Door(Door::default()),
            SceneConfig::Door(Door { hinge_side: HingeSide::Right, hinge_axis: [0.0, 0.0, -1.0], ..Door::default() }),
            SceneConfig::Drawer(Drawer::default()),
            SceneConfig::PersonPush(PersonPush::default()),
        ]
    }

    /// Rotation angle between two orientations, rad.
    fn angle(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
        a.angle_to(b)
    }

    #[test]
    fn every_collider_is_the_shape_drawn_for_it() {
        for config in all_kinds() {
            let kind = config.kind();
            let sim = sim(config.clone());
            let mount = sim.config().base_pose.isometry();
            let shapes = config.shapes(&mount, &sim.tool_pose()).unwrap();
            let world = sim.world();
            let colliders = sim.scene.object_colliders();
            // Every collider of the environment belongs to an object (nothing built
            // beside the objects but the pen, which is on the arm).
            let environment = world
                .colliders
                .iter()
                .filter(|(_, c)| c.parent().is_none_or(|b| !sim.scene.is_robot_body(b)))
                .count();
            assert_eq!(environment, colliders.len(), "{kind}: colliders outside the objects");
            assert_eq!(shapes.iter().filter(|s| !s.visual_only).count(), colliders.len(), "{kind}: {shapes:?}");
            for (name, handle) in &colliders {
                let shape = shapes
                    .iter()
                    .find(|s| &s.object == name && !s.visual_only)
                    .unwrap_or_else(|| panic!("{kind}: no shape for {name}"));
                let c = &world.colliders[*handle];
                let iso: nalgebra::Isometry3<f32> = (*c.position()).into();
                let pose = iso.cast::<f64>();
                let dp = (pose.translation.vector - shape.pose.translation.vector).norm();
                assert!(dp < 2e-6, "{kind} {name}: collider at {:?}, shape at {:?}", pose.translation, shape.pose.translation);
                assert!(angle(&pose.rotation, &shape.pose.rotation) < 2e-6, "{kind} {name}: orientation");
                match shape.primitive {
                    Primitive::Cuboid { half_extents } => {
                        let h = c.shape().as_cuboid().unwrap_or_else(|| panic!("{kind} {name}: not a cuboid")).half_extents;
                        let h = Vector3::new(h.x as f64, h.y as f64, h.z as f64);
                        assert!((h - half_extents).norm() < 1e-6, "{kind} {name}: {h} vs {half_extents}");
                    }
                    Primitive::Ball { radius } => {
                        let r = c.shape().as_ball().unwrap_or_else(|| panic!("{kind} {name}: not a ball")).radius as f64;
                        assert!((r - radius).abs() < 1e-6, "{kind} {name}: {r} vs {radius}");
                    }
                }
            }
            for s in &shapes {
                assert!(sim.truth().contacts.iter().any(|c| c.object == s.object), "{kind}: {} is not in Truth", s.object);
                if s.motion != Motion::None {
                    assert!(sim.truth().objects.iter().any(|o| o.object == s.object), "{kind}: {} moves without a Truth joint", s.object);
                }
            }
        }
    }

    #[test]
    fn the_obstacle_appears_when_its_collider_does() {
        let o = Obstacle { appear_at_s: 0.5, ..Obstacle::default() };
        let shapes = SceneConfig::Obstacle(o).shapes(&Isometry3::identity(), &Isometry3::identity()).unwrap();
        assert_eq!(shapes[0].appears_at, Some(0.5));
        assert!(!shapes[0].present_at(0.499) && shapes[0].present_at(0.5));
    }

    #[test]
    fn the_door_leaf_holds_the_handle_at_every_opening() {
        let mount = mount().isometry();
        for side in [HingeSide::Left, HingeSide::Right] {
            for axis in [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.3, 0.0, 1.0]] {
                let door = Door { hinge_side: side, hinge_axis: axis, radius_m: 0.4, ..Door::default() };
                let config = SceneConfig::Door(door.clone());
                let tool = Isometry3::translation(0.6, 0.1, 0.5);
                let shapes = config.shapes(&mount, &tool).unwrap();
                assert_eq!(shapes.len(), 1);
                let leaf = &shapes[0];
                assert!(leaf.visual_only);
                let Primitive::Cuboid { half_extents: h } = leaf.primitive else { panic!("the leaf is a box") };
                assert!((h.x * 2.0 - DOOR_LEAF_HEIGHT_M).abs() < 1e-12 && (h.z * 2.0 - DOOR_LEAF_THICKNESS_M).abs() < 1e-12);
                assert!((h.y * 2.0 - (0.4 + DOOR_LEAF_PAST_HANDLE_M)).abs() < 1e-12);
                let mechanism = config.mechanism(&mount, &tool.translation.vector).unwrap().unwrap();
                let Mechanism::Revolute { hinge, .. } = mechanism else { panic!("a door turns") };
                for k in 0..=16 {
                    let theta = door.max_angle_rad * k as f64 / 16.0;
                    let pose = leaf.pose_at(theta);
                    let handle = mechanism.handle(theta);
                    // The handle, in the leaf's frame: in its mid-plane (thickness z) and
                    // mid-height (x), 5 cm in from the far edge (y).
                    let local = pose.inverse() * nalgebra::Point3::from(handle);
                    assert!(local.x.abs() < 1e-9 && local.z.abs() < 1e-9, "{side:?} {axis:?} θ = {theta}: handle off the leaf's mid-plane: {local}");
                    assert!((local.y - (h.y - DOOR_LEAF_PAST_HANDLE_M)).abs() < 1e-9, "θ = {theta}: {local}");
                    // The far edge is on the line from the hinge through the handle.
                    let far = pose * nalgebra::Point3::new(0.0, h.y, 0.0);
                    let radial = handle - hinge;
                    let expected = handle + radial.normalize() * DOOR_LEAF_PAST_HANDLE_M;
                    assert!((far.coords - expected).norm() < 1e-9, "θ = {theta}: far edge at {far}, expected {expected}");
                    // The near edge stays on the hinge.
                    let near = pose * nalgebra::Point3::new(0.0, -h.y, 0.0);
                    assert!((near.coords - hinge).norm() < 1e-9, "θ = {theta}: near edge {near} off the hinge {hinge}");
                }
            }
        }
    }

    #[test]
    fn the_drawer_front_moves_with_the_handle() {
        let mount = mount().isometry();
        for axis in [Drawer::default().axis, [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]] {
            let drawer = Drawer { axis, ..Drawer::default() };
            let config = SceneConfig::Drawer(drawer.clone());
            let tool = Isometry3::translation(0.55, -0.1, 0.45);
            let shapes = config.shapes(&mount, &tool).unwrap();
            let bx = &shapes[0];
            let Primitive::Cuboid { half_extents: h } = bx.primitive else { panic!("the drawer is a box") };
            assert_eq!([h.x * 2.0, h.y * 2.0, h.z * 2.0], DRAWER_BOX_M);
            let mechanism = config.mechanism(&mount, &tool.translation.vector).unwrap().unwrap();
            let Mechanism::Prismatic { axis: opening, .. } = mechanism else { panic!("a drawer slides") };
            for k in 0..=10 {
                let s = drawer.travel_m * k as f64 / 10.0;
                let pose = bx.pose_at(s);
                let front = pose * nalgebra::Point3::new(h.x, 0.0, 0.0);
                assert!((front.coords - mechanism.handle(s)).norm() < 1e-9, "{axis:?} s = {s}: front at {front}, handle at {}", mechanism.handle(s));
                // The front faces the way the drawer opens; the box is behind it.
                assert!((pose.rotation * Vector3::x() - opening).norm() < 1e-9);
                assert!((pose.translation.vector - mechanism.handle(s) + opening * h.x).norm() < 1e-9);
            }
        }
    }

    #[test]
    fn the_surface_slides_along_base_x_with_its_truth() {
        let m = mount().isometry();
        let shapes = SceneConfig::FlexibleSurface(FlexibleSurface::default()).shapes(&m, &Isometry3::identity()).unwrap();
        let s = &shapes[0];
        assert_eq!(s.primitive, Primitive::Ball { radius: 1.0 });
        let moved = s.pose_at(0.01).translation.vector - s.pose.translation.vector;
        assert!((moved - m.rotation * Vector3::new(0.01, 0.0, 0.0)).norm() < 1e-12, "{moved}");
        // Its apex (nearest the robot) is the configured position.
        let apex = s.pose * nalgebra::Point3::new(-1.0, 0.0, 0.0);
        assert!((apex - m * nalgebra::Point3::new(0.6, 0.0, 0.6)).norm() < 1e-12);
    }
}
