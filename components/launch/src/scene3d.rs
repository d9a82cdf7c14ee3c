//! The simulated scene in 3D, for Foxglove's 3D panel: `foxglove.SceneUpdate` messages in
//! JSON, written by the recorder on [`SCENE_TOPIC`] ([`crate::record`]).
//!
//! Every message holds one entity per scene object (id = the object's name, as in Truth),
//! at its current pose: the shapes of [`strata_lwr_sim::visual`] (a collider's box or
//! ball, or a door's or drawer's visual-only box) moved by the object's joint position in
//! Truth; an obstacle only once it has appeared. And one entity [`CONTACT_FORCES_ID`]
//! with an arrow per contact whose force exceeds [`ARROW_MIN_N`]: from the tool position
//! (Truth's `tool_pose`) along the force **on the object** (the robot pushing it),
//! [`ARROW_M_PER_N`] long per newton, at most [`ARROW_MAX_M`] — 1 cm per N: 8 N of
//! surface tracking is an 8 cm arrow. The arrow primitive points along its pose's +x,
//! so the pose's orientation is the rotation taking +x onto the force.
//!
//! Entities are stamped with the recording's log time of the Truth they show (ns since
//! the Unix epoch, as the `/tf` transforms of [`crate::record_ros`], so that Foxglove finds
//! the transforms at the entities' time whatever its display frame); the simulated time
//! is in every entity's metadata as `sim_time_s`. They are in the frame [`FRAME_ID`] (the world of the simulation; the robot base is
//! `Model.base_pose` in it). Entities replace those of the same id, so the arrows of the
//! last message are the ones shown.

use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use serde_json::{json, Value};
use strata_lwr_sim::visual::{Primitive, SceneShape};
use strata_schemas::Truth;

/// The recording's channel of scene updates.
pub const SCENE_TOPIC: &str = "/scene";
/// Its schema name (Foxglove recognises the message by it).
pub const SCENE_SCHEMA_NAME: &str = "foxglove.SceneUpdate";
/// The frame of every entity.
pub const FRAME_ID: &str = "world";
/// The id of the entity that holds the force arrows.
pub const CONTACT_FORCES_ID: &str = "contact_forces";
/// Arrow length per newton of contact force, m/N.
pub const ARROW_M_PER_N: f64 = 0.01;
/// The longest arrow, m (50 N and above).
pub const ARROW_MAX_M: f64 = 0.5;
/// Forces up to this are not drawn, N.
pub const ARROW_MIN_N: f64 = 0.5;
/// The recorder writes a scene update at most once per this much simulated time, s.
pub const SCENE_PERIOD_S: f64 = 0.05;

const ARROW_SHAFT_DIAMETER_M: f64 = 0.008;
const ARROW_HEAD_DIAMETER_M: f64 = 0.02;

/// Colours (r, g, b, a in 0..1): what collides blue, what appears (an obstacle) grey, a
/// door's or drawer's visual-only box light grey-blue, force arrows red.
const SURFACE_COLOUR: [f64; 4] = [0.30, 0.50, 0.80, 0.6];
const OBSTACLE_COLOUR: [f64; 4] = [0.50, 0.50, 0.55, 0.85];
const VISUAL_ONLY_COLOUR: [f64; 4] = [0.62, 0.68, 0.78, 0.6];
const ARROW_COLOUR: [f64; 4] = [0.90, 0.10, 0.10, 1.0];

/// The rotation taking +x onto `direction` (any non-zero vector): an arrow's
/// orientation. Antiparallel to x it is half a turn about z.
pub fn arrow_orientation(direction: &Vector3<f64>) -> UnitQuaternion<f64> {
    strata_lwr_sim::scene::rotation_between(&Vector3::x(), direction)
}

/// The length of the arrow drawn for a force of `newtons`, m.
pub fn arrow_length(newtons: f64) -> f64 {
    (newtons * ARROW_M_PER_N).min(ARROW_MAX_M)
}

/// `{"sec", "nsec"}` of a time in ns.
fn timestamp(ns: u64) -> Value {
    json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000})
}

/// The metadata key of the simulated time of an entity.
pub const SIM_TIME_KEY: &str = "sim_time_s";

/// The simulated time of a scene update (its first entity's `sim_time_s`).
pub fn sim_time(update: &Value) -> Option<f64> {
    update["entities"][0]["metadata"].as_array()?.iter().find(|kv| kv["key"] == SIM_TIME_KEY)?["value"]
        .as_str()?
        .parse()
        .ok()
}

fn pose(iso: &Isometry3<f64>) -> Value {
    let p = iso.translation.vector;
    let q = iso.rotation.quaternion();
    json!({"position": {"x": p.x, "y": p.y, "z": p.z}, "orientation": {"x": q.i, "y": q.j, "z": q.k, "w": q.w}})
}

fn colour(c: [f64; 4]) -> Value {
    json!({"r": c[0], "g": c[1], "b": c[2], "a": c[3]})
}

fn entity(id: &str, time: &Value, frame_id: &str, metadata: Vec<Value>, arrows: Vec<Value>, cubes: Vec<Value>, spheres: Vec<Value>) -> Value {
    json!({
        "timestamp": time,
        "frame_id": frame_id,
        "id": id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": false,
        "metadata": metadata,
        "arrows": arrows,
        "cubes": cubes,
        "spheres": spheres,
        "cylinders": [],
        "lines": [],
        "triangles": [],
        "texts": [],
        "models": [],
    })
}

/// One `foxglove.SceneUpdate` (JSON) for the scene `shapes` at the instant of `truth`,
/// stamped `stamp_ns`: see the module docs.
pub fn scene_update(shapes: &[SceneShape], truth: &Truth, frame_id: &str, stamp_ns: u64) -> Value {
    let time = timestamp(stamp_ns);
    let sim_time = json!({"key": SIM_TIME_KEY, "value": format!("{:?}", truth.time)});
    let mut entities = Vec::new();
    // One entity per object, its shapes in order (every scene object has one today).
    let mut names: Vec<&str> = Vec::new();
    for s in shapes {
        if !names.contains(&s.object.as_str()) {
            names.push(&s.object);
        }
    }
    for name in names {
        let position = truth.objects.iter().find(|o| o.object == name).map_or(0.0, |o| o.position);
        let (mut cubes, mut spheres) = (Vec::new(), Vec::new());
        let mut visual_only = false;
        for s in shapes.iter().filter(|s| s.object == name && s.present_at(truth.time)) {
            visual_only |= s.visual_only;
            let c = colour(if s.visual_only {
                VISUAL_ONLY_COLOUR
            } else if s.appears_at.is_some() {
                OBSTACLE_COLOUR
            } else {
                SURFACE_COLOUR
            });
            let p = pose(&s.pose_at(position));
            match s.primitive {
                Primitive::Cuboid { half_extents: h } => cubes.push(json!({"pose": p, "size": {"x": 2.0 * h.x, "y": 2.0 * h.y, "z": 2.0 * h.z}, "color": c})),
                Primitive::Ball { radius: r } => spheres.push(json!({"pose": p, "size": {"x": 2.0 * r, "y": 2.0 * r, "z": 2.0 * r}, "color": c})),
            }
        }
        if cubes.is_empty() && spheres.is_empty() {
            continue;
        }
        let metadata = vec![
            sim_time.clone(),
            json!({"key": "kind", "value": if visual_only { "visual only (no collider)" } else { "collider" }}),
            json!({"key": "joint_position", "value": format!("{position}")}),
        ];
        entities.push(entity(name, &time, frame_id, metadata, vec![], cubes, spheres));
    }
    let tool = Vector3::from(truth.tool_pose.position);
    let mut arrows = Vec::new();
    for c in &truth.contacts {
        let f = Vector3::from(c.force);
        let n = f.norm();
        if !(n > ARROW_MIN_N) || !n.is_finite() {
            continue;
        }
        let length = arrow_length(n);
        let head = (0.25 * length).clamp(0.01, 0.04).min(length);
        let iso = Isometry3::from_parts(tool.into(), arrow_orientation(&f));
        arrows.push(json!({
            "pose": pose(&iso),
            "shaft_length": length - head,
            "shaft_diameter": ARROW_SHAFT_DIAMETER_M,
            "head_length": head,
            "head_diameter": ARROW_HEAD_DIAMETER_M,
            "color": colour(ARROW_COLOUR),
        }));
    }
    let metadata = vec![
        sim_time,
        json!({"key": "scale", "value": format!("{ARROW_M_PER_N} m per N of force on the object, at most {ARROW_MAX_M} m, above {ARROW_MIN_N} N")}),
    ];
    entities.push(entity(CONTACT_FORCES_ID, &time, frame_id, metadata, arrows, vec![], vec![]));
    json!({"deletions": [], "entities": entities})
}

/// The recording's channel of the robot's own shapes ([`robot_update`]).
pub const ROBOT_TOPIC: &str = "/robot";
/// The arm's colour in Foxglove (the orange `strata render` draws it in).
const ROBOT_COLOUR: [f64; 4] = [0.95, 0.52, 0.12, 1.0];

/// The pose of a URDF `<origin>` (rpy: roll about x, then pitch about y, then yaw about
/// z, in fixed axes).
pub(crate) fn isometry_of(p: &urdf_rs::Pose) -> Isometry3<f64> {
    let [x, y, z] = p.xyz.0;
    let [roll, pitch, yaw] = p.rpy.0;
    Isometry3::from_parts(nalgebra::Translation3::new(x, y, z), UnitQuaternion::from_euler_angles(roll, pitch, yaw))
}

/// The arm as Foxglove scene entities, so that the 3D panel shows it with no URDF layer:
/// one entity `robot/<link>` per link of the chain, in the link's own frame and
/// `frame_locked` (it follows the link as `/tf` moves it), holding the link's URDF visuals
/// — boxes, spheres, cylinders (a capsule as a cylinder and two spheres); meshes are not
/// drawn (their files are not in the recording) and counted in the entity's metadata.
/// Written once, when the Model is recorded (lifetime 0: until replaced).
pub fn robot_update(model: &strata_schemas::Model, stamp_ns: u64) -> Result<Value, String> {
    let urdf = urdf_rs::read_from_string(&model.urdf).map_err(|e| format!("the Model's URDF does not parse ({e})"))?;
    let chain = strata_core::RobotModel::from_urdf(&urdf, Some(&model.base_link), Some(&model.tool_link)).map_err(|e| format!("the Model's URDF: {e}"))?;
    let time = timestamp(stamp_ns);
    let c = colour(ROBOT_COLOUR);
    let mut entities = Vec::new();
    for link in urdf.links.iter().filter(|l| chain.frame_id(&l.name).is_some()) {
        let (mut cubes, mut spheres, mut cylinders, mut meshes) = (Vec::new(), Vec::new(), Vec::new(), 0);
        for v in &link.visual {
            let at = isometry_of(&v.origin);
            let sphere = |at: &Isometry3<f64>, r: f64| json!({"pose": pose(at), "size": {"x": 2.0 * r, "y": 2.0 * r, "z": 2.0 * r}, "color": c});
            let cylinder =
                |r: f64, l: f64| json!({"pose": pose(&at), "size": {"x": 2.0 * r, "y": 2.0 * r, "z": l}, "bottom_scale": 1.0, "top_scale": 1.0, "color": c});
            match &v.geometry {
                urdf_rs::Geometry::Box { size } => cubes.push(json!({"pose": pose(&at), "size": {"x": size.0[0], "y": size.0[1], "z": size.0[2]}, "color": c})),
                urdf_rs::Geometry::Sphere { radius } => spheres.push(sphere(&at, *radius)),
                urdf_rs::Geometry::Cylinder { radius, length } => cylinders.push(cylinder(*radius, *length)),
                urdf_rs::Geometry::Capsule { radius, length } => {
                    cylinders.push(cylinder(*radius, *length));
                    for z in [-length / 2.0, length / 2.0] {
                        spheres.push(sphere(&(at * nalgebra::Translation3::new(0.0, 0.0, z)), *radius));
                    }
                }
                urdf_rs::Geometry::Mesh { .. } => meshes += 1,
            }
        }
        let mut e = entity(
            &format!("robot/{}", link.name),
            &time,
            &link.name,
            vec![json!({"key": "meshes_not_drawn", "value": meshes.to_string()})],
            vec![],
            cubes,
            spheres,
        );
        e["frame_locked"] = json!(true);
        e["cylinders"] = json!(cylinders);
        entities.push(e);
    }
    Ok(json!({"deletions": [], "entities": entities}))
}

/// Whether a scene update is due at simulated time `t`, at most one per
/// [`SCENE_PERIOD_S`]; `last` is the time of the last one written. A time before it (a
/// new start of the hardware) starts over.
pub fn due(last: Option<f64>, t: f64) -> bool {
    // A time that is no number (a broken peer's Truth) is never drawn, and never becomes
    // the time the next update is measured from.
    if !t.is_finite() {
        return false;
    }
    match last {
        None => true,
        Some(l) => t < l || t >= l + SCENE_PERIOD_S - 1e-9,
    }
}

/// The scene of a set for the recorder: its shapes for the hardware's mount and the tool
/// at q0 (strata-core FK on the set's robot, the URDF the Model serves); `None` for a
/// set without a simulated scene (a Franka arm).
pub fn shapes_for_set(set: &crate::deploy::Deploy) -> Result<Option<Vec<SceneShape>>, String> {
    if !matches!(set.hardware, crate::deploy::Hardware::LwrSim) {
        return Ok(None);
    }
    let node = strata_lwr_sim::node::NodeConfig::parse(&set.hardware_text).map_err(|e| e.to_string())?;
    let sim = node.sim_config().map_err(|e| e.to_string())?;
    let q0 = node.start(set.model.dof()).map_err(|e| e.to_string())?;
    // The mount as the Model reports it (`Model.base_pose`).
    let mount = sim.base_pose.isometry();
    let tool = mount * strata_core::kinematics::pose(&set.model, &q0, set.model.tip);
    node.scene.shapes(&mount, &tool).map(Some).map_err(|e| e.to_string())
}

/// A JSON Schema (draft 2020-12) of the `foxglove.SceneUpdate` messages [`scene_update`]
/// writes: Foxglove's SceneUpdate, limited to the fields and primitives used here (the
/// other primitive lists are always empty).
pub const SCENE_UPDATE_SCHEMA: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "foxglove.SceneUpdate",
  "description": "An update to the entities of a 3D scene (Strata's simulated scene: one entity per object, one of contact force arrows; or the robot: one entity per link, in the link's frame)",
  "type": "object",
  "required": ["deletions", "entities"],
  "$defs": {
    "time": {"type": "object", "required": ["sec", "nsec"], "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}},
    "vector3": {"title": "foxglove.Vector3", "type": "object", "required": ["x", "y", "z"], "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}},
    "size": {"title": "foxglove.Vector3", "description": "Extent (a sphere's: its diameter) along each axis", "type": "object", "required": ["x", "y", "z"], "properties": {"x": {"type": "number", "minimum": 0}, "y": {"type": "number", "minimum": 0}, "z": {"type": "number", "minimum": 0}}},
    "pose": {
      "title": "foxglove.Pose",
      "type": "object",
      "required": ["position", "orientation"],
      "properties": {
        "position": {"$ref": "#/$defs/vector3"},
        "orientation": {"title": "foxglove.Quaternion", "type": "object", "required": ["x", "y", "z", "w"], "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}}}
      }
    },
    "color": {"title": "foxglove.Color", "type": "object", "required": ["r", "g", "b", "a"], "properties": {"r": {"type": "number", "minimum": 0, "maximum": 1}, "g": {"type": "number", "minimum": 0, "maximum": 1}, "b": {"type": "number", "minimum": 0, "maximum": 1}, "a": {"type": "number", "minimum": 0, "maximum": 1}}},
    "solid": {
      "description": "foxglove.CubePrimitive or foxglove.SpherePrimitive",
      "type": "object",
      "required": ["pose", "size", "color"],
      "properties": {"pose": {"$ref": "#/$defs/pose"}, "size": {"$ref": "#/$defs/size"}, "color": {"$ref": "#/$defs/color"}}
    },
    "none": {"type": "array", "maxItems": 0}
  },
  "properties": {
    "deletions": {"type": "array", "maxItems": 0, "description": "Always empty: entities are replaced by id"},
    "entities": {
      "type": "array",
      "items": {
        "title": "foxglove.SceneEntity",
        "type": "object",
        "required": ["timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata", "arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"],
        "properties": {
          "timestamp": {"$ref": "#/$defs/time", "description": "The recording's log time of the Truth shown (its simulated time: metadata sim_time_s)"},
          "frame_id": {"type": "string"},
          "id": {"type": "string", "description": "The object's name, contact_forces, or robot/<link>"},
          "lifetime": {"$ref": "#/$defs/time", "description": "0: until replaced"},
          "frame_locked": {"type": "boolean"},
          "metadata": {
            "type": "array",
            "items": {"title": "foxglove.KeyValuePair", "type": "object", "required": ["key", "value"], "properties": {"key": {"type": "string"}, "value": {"type": "string"}}}
          },
          "arrows": {
            "type": "array",
            "items": {
              "title": "foxglove.ArrowPrimitive",
              "description": "Tail at the tool, along the force on the object (identity orientation: +x)",
              "type": "object",
              "required": ["pose", "shaft_length", "shaft_diameter", "head_length", "head_diameter", "color"],
              "properties": {
                "pose": {"$ref": "#/$defs/pose"},
                "shaft_length": {"type": "number", "minimum": 0},
                "shaft_diameter": {"type": "number", "minimum": 0},
                "head_length": {"type": "number", "minimum": 0},
                "head_diameter": {"type": "number", "minimum": 0},
                "color": {"$ref": "#/$defs/color"}
              }
            }
          },
          "cubes": {"type": "array", "items": {"$ref": "#/$defs/solid", "title": "foxglove.CubePrimitive"}},
          "spheres": {"type": "array", "items": {"$ref": "#/$defs/solid", "title": "foxglove.SpherePrimitive"}},
          "cylinders": {
            "type": "array",
            "items": {
              "title": "foxglove.CylinderPrimitive",
              "type": "object",
              "required": ["pose", "size", "bottom_scale", "top_scale", "color"],
              "properties": {"pose": {"$ref": "#/$defs/pose"}, "size": {"$ref": "#/$defs/size"}, "bottom_scale": {"type": "number", "minimum": 0}, "top_scale": {"type": "number", "minimum": 0}, "color": {"$ref": "#/$defs/color"}}
            }
          },
          "lines": {"$ref": "#/$defs/none"},
          "triangles": {"$ref": "#/$defs/none"},
          "texts": {"$ref": "#/$defs/none"},
          "models": {"$ref": "#/$defs/none"}
        }
      }
    }
  }
}"##;

#[cfg(test)]
mod tests {
    use super::*;
    use strata_lwr_sim::scene::{Door, FlexibleSurface, Obstacle};
    use strata_lwr_sim::SceneConfig;
    use strata_schemas::{ContactTruth, ObjectJointTruth, Pose};

    fn truth(time: f64, contacts: Vec<([f64; 3], &str)>, objects: Vec<(&str, f64)>) -> Truth {
        Truth {
            seq: 1,
            time,
            tool_pose: Pose { position: [0.55, 0.0, 0.6], orientation: [0.0, 0.0, 0.0, 1.0] },
            contacts: contacts
                .into_iter()
                .map(|(force, object)| ContactTruth { object: object.into(), force, torque: [0.0; 3] })
                .collect(),
            objects: objects
                .into_iter()
                .map(|(object, position)| ObjectJointTruth { object: object.into(), position, velocity: 0.0 })
                .collect(),
        }
    }

    fn v3(v: &Value) -> Vector3<f64> {
        Vector3::new(v["x"].as_f64().unwrap(), v["y"].as_f64().unwrap(), v["z"].as_f64().unwrap())
    }

    fn iso(p: &Value) -> Isometry3<f64> {
        let o = &p["orientation"];
        let q = nalgebra::Quaternion::new(o["w"].as_f64().unwrap(), o["x"].as_f64().unwrap(), o["y"].as_f64().unwrap(), o["z"].as_f64().unwrap());
        Isometry3::from_parts(v3(&p["position"]).into(), UnitQuaternion::from_quaternion(q))
    }

    fn entity<'a>(u: &'a Value, id: &str) -> Option<&'a Value> {
        u["entities"].as_array().unwrap().iter().find(|e| e["id"] == id)
    }

    #[test]
    fn an_arrow_points_along_the_force_from_the_tool() {
        for f in [[8.0, 0.0, 0.0], [0.0, -3.0, 4.0], [-20.0, 0.0, 0.0], [1.0, 2.0, -2.0], [0.0, 0.0, 100.0]] {
            let u = scene_update(&[], &truth(1.25, vec![(f, "surface")], vec![]), FRAME_ID, 7);
            let arrows = entity(&u, CONTACT_FORCES_ID).unwrap()["arrows"].as_array().unwrap().clone();
            assert_eq!(arrows.len(), 1, "{u}");
            let a = &arrows[0];
            let pose = iso(&a["pose"]);
            let force = Vector3::from(f);
            let dir = pose.rotation * Vector3::x();
            assert!((dir - force.normalize()).norm() < 1e-12, "{f:?}: +x goes to {dir}");
            assert_eq!(pose.translation.vector, Vector3::new(0.55, 0.0, 0.6), "the tail is at the tool");
            let length = a["shaft_length"].as_f64().unwrap() + a["head_length"].as_f64().unwrap();
            assert!((length - (force.norm() * ARROW_M_PER_N).min(ARROW_MAX_M)).abs() < 1e-12, "{f:?}: {length}");
        }
        // Small forces draw nothing, but the entity is there (it clears the old arrows).
        let u = scene_update(&[], &truth(1.0, vec![([0.3, 0.0, 0.0], "surface")], vec![]), FRAME_ID, 7);
        assert_eq!(entity(&u, CONTACT_FORCES_ID).unwrap()["arrows"].as_array().unwrap().len(), 0);
    }

    #[test]
    fn a_door_entity_turns_about_its_hinge_with_its_truth() {
        let mount = Isometry3::translation(0.0, 0.1, 0.05);
        let tool = Isometry3::translation(0.6, 0.0, 0.5);
        let door = SceneConfig::Door(Door::default());
        let shapes = door.shapes(&mount, &tool).unwrap();
        let strata_lwr_sim::visual::Motion::Revolute { point, axis } = shapes[0].motion else { panic!("a door turns") };
        for theta in [0.0, 0.3, 1.0, 1.5] {
            let u = scene_update(&shapes, &truth(2.0, vec![], vec![("door", theta)]), FRAME_ID, 7);
            let e = entity(&u, "door").expect("a door entity");
            assert_eq!(e["frame_id"], FRAME_ID);
            let cube = &e["cubes"][0];
            let pose = iso(&cube["pose"]);
            let turn = UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), theta);
            let rest = shapes[0].pose;
            let expected = nalgebra::Translation3::from(point) * turn * nalgebra::Translation3::from(-point) * rest;
            assert!((pose.translation.vector - expected.translation.vector).norm() < 1e-12, "θ = {theta}");
            assert!(pose.rotation.angle_to(&expected.rotation) < 1e-9, "θ = {theta}");
            let Primitive::Cuboid { half_extents: h } = shapes[0].primitive else { panic!() };
            assert!((v3(&cube["size"]) - 2.0 * h).norm() < 1e-12);
        }
    }

    #[test]
    fn an_obstacle_shows_once_it_has_appeared_and_the_simulated_time_is_in_the_metadata() {
        let o = SceneConfig::Obstacle(Obstacle { appear_at_s: 1.0, flexible_surface: Some(FlexibleSurface::default()), ..Obstacle::default() });
        let shapes = o.shapes(&Isometry3::identity(), &Isometry3::identity()).unwrap();
        let before = scene_update(&shapes, &truth(0.998, vec![], vec![("surface", 0.0)]), FRAME_ID, 7);
        assert!(entity(&before, "obstacle").is_none() && entity(&before, "surface").is_some(), "{before}");
        let after = scene_update(&shapes, &truth(1.25, vec![], vec![("surface", 0.004)]), FRAME_ID, 7);
        let e = entity(&after, "obstacle").expect("the obstacle has appeared");
        assert_eq!(sim_time(&after), Some(1.25));
        assert_eq!(e["timestamp"], json!({"sec": 0, "nsec": 7}), "stamped with the log time given");
        let s = &entity(&after, "surface").unwrap()["spheres"][0];
        assert_eq!(v3(&s["size"]), Vector3::new(2.0, 2.0, 2.0), "diameters");
        assert!((v3(&s["pose"]["position"]) - Vector3::new(1.6 + 0.004, 0.0, 0.6)).norm() < 1e-12, "pressed in 4 mm: {s}");
    }

    #[test]
    fn updates_are_due_every_50_ms_of_simulated_time() {
        assert!(due(None, 0.002));
        assert!(!due(Some(0.002), 0.04));
        assert!(due(Some(0.002), 0.052));
        assert!(!due(Some(0.052), 0.052), "a repeated Truth");
        assert!(due(Some(3.0), 0.002), "a new start");
        assert!(!due(None, f64::NAN) && !due(Some(1.0), f64::INFINITY), "no number, no update");
    }

    /// A small JSON Schema check (type, required, properties, items, min/max,
    /// maxItems): enough for the schema above.
    fn check(root: &Value, schema: &Value, v: &Value, at: &str) {
        // `{"$ref": "#/$defs/NAME"}`, the only references the schema uses.
        if let Some(r) = schema["$ref"].as_str() {
            let name = r.strip_prefix("#/$defs/").unwrap_or_else(|| panic!("{at}: $ref {r}"));
            assert!(root["$defs"].get(name).is_some(), "{at}: no $defs/{name}");
            check(root, &root["$defs"][name], v, at);
        }
        if let Some(t) = schema["type"].as_str() {
            let ok = match t {
                "object" => v.is_object(),
                "array" => v.is_array(),
                "string" => v.is_string(),
                "number" => v.is_number(),
                "integer" => v.is_u64() || v.is_i64(),
                "boolean" => v.is_boolean(),
                _ => panic!("{at}: type {t}"),
            };
            assert!(ok, "{at}: {v} is not a {t}");
        }
        if let Some(min) = schema["minimum"].as_f64() {
            assert!(v.as_f64().unwrap() >= min, "{at}: {v} < {min}");
        }
        if let Some(max) = schema["maximum"].as_f64() {
            assert!(v.as_f64().unwrap() <= max, "{at}: {v} > {max}");
        }
        if let Some(n) = schema["maxItems"].as_u64() {
            assert!(v.as_array().unwrap().len() as u64 <= n, "{at}: too many items");
        }
        for r in schema["required"].as_array().into_iter().flatten() {
            assert!(v.get(r.as_str().unwrap()).is_some(), "{at}: {r} missing in {v}");
        }
        if let Some(props) = schema["properties"].as_object() {
            for (k, s) in props {
                if let Some(x) = v.get(k) {
                    check(root, s, x, &format!("{at}.{k}"));
                }
            }
            for k in v.as_object().unwrap().keys() {
                assert!(props.contains_key(k), "{at}: {k} is not in the schema");
            }
        }
        if let Some(items) = schema.get("items") {
            for (i, x) in v.as_array().unwrap().iter().enumerate() {
                check(root, items, x, &format!("{at}[{i}]"));
            }
        }
    }

    /// Every link of the LWR's chain is an entity in its own frame, following it, with
    /// the link's visual cylinders at their URDF origins.
    #[test]
    fn the_robot_is_one_entity_per_link_with_its_visuals() {
        let urdf = include_str!("../../../deploy/robots/kuka_lwr4.urdf");
        let model = strata_schemas::Model {
            robot: "lwr".into(),
            urdf: urdf.into(),
            base_link: "lwr_base_link".into(),
            tool_link: "lwr_tool_link".into(),
            joint_names: (1..=7).map(|i| format!("lwr_joint_{i}")).collect(),
            base_pose: strata_schemas::Pose::IDENTITY,
            stiffness: vec![1.0; 7],
            damping: vec![1.0; 7],
            rate_hz: 500.0,
        };
        let u = robot_update(&model, 7).unwrap();
        let schema: Value = serde_json::from_str(SCENE_UPDATE_SCHEMA).unwrap();
        check(&schema, &schema, &u, "$");
        let parsed = urdf_rs::read_from_string(urdf).unwrap();
        let entities = u["entities"].as_array().unwrap();
        assert_eq!(entities.len(), 9, "base, 7 links, tool");
        for link in &parsed.links {
            let e = entities
                .iter()
                .find(|e| e["id"] == format!("robot/{}", link.name))
                .unwrap_or_else(|| panic!("{}", link.name));
            assert_eq!(e["frame_id"], link.name.as_str());
            assert_eq!(e["frame_locked"], true);
            let cylinders = e["cylinders"].as_array().unwrap();
            let expected: Vec<&urdf_rs::Visual> = link.visual.iter().filter(|v| matches!(v.geometry, urdf_rs::Geometry::Cylinder { .. })).collect();
            assert_eq!(cylinders.len(), expected.len(), "{}", link.name);
            for (c, v) in cylinders.iter().zip(expected) {
                let urdf_rs::Geometry::Cylinder { radius, length } = v.geometry else { unreachable!() };
                assert_eq!(v3(&c["size"]), Vector3::new(2.0 * radius, 2.0 * radius, length));
                assert!((v3(&c["pose"]["position"]) - Vector3::from(v.origin.xyz.0)).norm() < 1e-12);
            }
        }
        let mut m = model.clone();
        m.urdf = "<robot".into();
        assert!(robot_update(&m, 0).unwrap_err().contains("does not parse"));
    }

    #[test]
    fn every_message_fits_the_schema() {
        let schema: Value = serde_json::from_str(SCENE_UPDATE_SCHEMA).expect("the schema is JSON");
        assert_eq!(schema["title"], SCENE_SCHEMA_NAME);
        let o = SceneConfig::Obstacle(Obstacle { appear_at_s: 0.0, flexible_surface: Some(FlexibleSurface::default()), ..Obstacle::default() });
        let mut shapes = o.shapes(&Isometry3::identity(), &Isometry3::identity()).unwrap();
        shapes.extend(
            SceneConfig::Door(Door::default())
                .shapes(&Isometry3::identity(), &Isometry3::translation(0.6, 0.0, 0.5))
                .unwrap(),
        );
        let u = scene_update(&shapes, &truth(3.5, vec![([8.0, 1.0, 0.0], "surface"), ([0.0, 0.0, -70.0], "door")], vec![("door", 0.5)]), FRAME_ID, 7);
        assert_eq!(u["entities"].as_array().unwrap().len(), 4, "{u}");
        check(&schema, &schema, &u, "$");
    }
}
