//! `strata render RECORDING --at T`: a picture of a recorded run at simulated time T,
//! drawn in software (no GPU, no system libraries).
//!
//! From the recording (read with the `mcap` crate): the Model on `strata/{robot}/model`
//! (its URDF, base link, tool link and `base_pose`), the State on `strata/{robot}/state`
//! nearest to T (by `State.time`), and the last `/scene` message ([`crate::scene3d`]) at
//! or before T. It draws the arm from its URDF — every link's visual geometry (boxes,
//! cylinders, spheres, capsules; meshes are left out and counted in the legend) placed by
//! strata-core's forward kinematics at the State's q — in orange, the scene's boxes and
//! balls in their `/scene` colours (blue: colliders, grey: an obstacle, light grey-blue:
//! a door's or drawer's visual-only box), and the contact-force arrows in red, 1 cm per N
//! (drawn over everything: a force on an object points into it). Depth by a z-buffer,
//! Lambert shading with a soft highlight, 2×2 supersampling, a ground grid of 0.1 m on
//! the base's floor (z = 0 of the base frame), a legend with the set's name and T.
//!
//! The camera is fixed in the robot's base frame ([`Camera::fixed`]): a perspective view
//! from the left of the robot (+y), a little behind its base (−x) and above, looking at
//! the workspace in front of it (0.35, 0, 0.42) m. From there the faces the robot works
//! on (surfaces, tables and paper face −x, towards the robot) and the tool on them are
//! seen, not their backs.
//!
//! Beside the PNG, `OUT.json` (the PNG's path with the extension `json`): the camera as
//! the 3×4 matrix from world coordinates to pixel coordinates and the parameters that
//! define it, the time, seq and q of the State drawn, and the time of the scene update.

use nalgebra::{Isometry3, Matrix3, Point3, Translation3, UnitQuaternion, Vector3};
use plotters::prelude::*;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use strata_core::kinematics::{forward_kinematics, frame_pose};
use strata_core::RobotModel;
use strata_runtime::Exit;
use strata_schemas::{decode, Model, State};

/// Default image size, pixels.
pub const DEFAULT_WIDTH: u32 = 960;
pub const DEFAULT_HEIGHT: u32 = 720;
/// Supersampling factor per axis.
const SUPERSAMPLE: usize = 2;

/// The arm's colours (alternating per link) and the tool's.
const ARM: [[f64; 3]; 2] = [[0.95, 0.52, 0.12], [0.99, 0.62, 0.22]];
const TOOL: [f64; 3] = [0.85, 0.42, 0.08];

/// What to draw and where.
#[derive(Debug, Clone)]
pub struct Options {
    /// Simulated time, s.
    pub at: f64,
    /// The PNG; default `render_{T}.png` beside the recording.
    pub out: Option<PathBuf>,
    pub width: u32,
    pub height: u32,
}

/// What was written.
#[derive(Debug, Clone)]
pub struct Rendered {
    pub png: PathBuf,
    pub json: PathBuf,
    /// Time of the State drawn, s.
    pub state_time: f64,
}

/// One recorded State (what the picture needs of it).
#[derive(Debug, Clone)]
struct StateAt {
    time: f64,
    seq: u64,
    q: Vec<f64>,
}

/// What the picture needs of a recording.
struct Recorded {
    model: Model,
    states: Vec<StateAt>,
    /// `/scene` messages by their simulated time (`sim_time_s`).
    scenes: Vec<(f64, Value)>,
    scenario: Option<String>,
}

fn input(path: &Path, what: impl std::fmt::Display) -> Exit {
    Exit::Input(format!("{}: {what}", path.display()))
}

fn read(path: &Path) -> Result<Recorded, Exit> {
    let bytes = std::fs::read(path).map_err(|e| input(path, e))?;
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(input(path, "not an MCAP file (it does not begin with the MCAP magic bytes)"));
    }
    let stream = mcap::MessageStream::new(&bytes).map_err(|e| input(path, format!("not a readable MCAP file ({e})")))?;
    let mut model: Option<Model> = None;
    let mut model_error = None;
    let mut states: BTreeMap<String, Vec<StateAt>> = BTreeMap::new();
    let mut scenes = Vec::new();
    for (read, m) in stream.enumerate() {
        let m = match m {
            Ok(m) => m,
            Err(e) if read > 0 => {
                eprintln!("strata render: {}: the recording breaks off after {read} messages ({e}); drawing from those", path.display());
                break;
            }
            Err(e) => return Err(input(path, format!("not a readable MCAP file ({e})"))),
        };
        let topic = m.channel.topic.as_str();
        let parts: Vec<&str> = topic.split('/').collect();
        match parts.as_slice() {
            ["strata", robot, "state"] => {
                if let Ok(s) = decode::<State>(&m.data) {
                    states.entry(robot.to_string()).or_default().push(StateAt { time: s.time, seq: s.seq, q: s.q });
                }
            }
            ["strata", _, "model"] if model.is_none() => match decode::<Model>(&m.data) {
                Ok(x) => model = Some(x),
                Err(e) => model_error = Some(e.to_string()),
            },
            _ if topic == crate::scene3d::SCENE_TOPIC => {
                if let Ok(v) = serde_json::from_slice::<Value>(&m.data) {
                    if let Some(t) = crate::scene3d::sim_time(&v) {
                        scenes.push((t, v));
                    }
                }
            }
            _ => {}
        }
    }
    let model = model.ok_or_else(|| match model_error {
        Some(e) => input(path, format!("the Model on strata/{{robot}}/model does not decode ({e})")),
        None => input(path, "no Model in the recording (no channel strata/{robot}/model): the robot cannot be drawn"),
    })?;
    let mut states = states.remove(&model.robot).unwrap_or_default();
    if states.is_empty() {
        return Err(input(path, format!("no State on strata/{}/state", model.robot)));
    }
    states.sort_by(|a, b| a.time.total_cmp(&b.time));
    scenes.sort_by(|a, b| a.0.total_cmp(&b.0));
    let scenario = mcap::Summary::read(&bytes).ok().flatten().and_then(|s| {
        s.metadata_indexes
            .iter()
            .filter(|i| i.name == "strata")
            .find_map(|i| mcap::read::metadata(&bytes, i).ok()?.metadata.get("scenario").cloned())
    });
    Ok(Recorded { model, states, scenes, scenario })
}

/// The State nearest to `t` (the earlier of two as near); `Err` with the recorded range
/// when `t` is more than half a tick outside it.
fn nearest(states: &[StateAt], t: f64, rate_hz: f64) -> Result<&StateAt, String> {
    let (first, last) = (states[0].time, states[states.len() - 1].time);
    let slack = if rate_hz > 0.0 { 0.5 / rate_hz } else { 0.0 };
    if !(t.is_finite() && t >= first - slack && t <= last + slack) {
        return Err(format!("--at {t}: outside the recorded States, {first:.3} s to {last:.3} s"));
    }
    let mut best = &states[0];
    for s in states {
        if (s.time - t).abs() < (best.time - t).abs() {
            best = s;
        }
    }
    Ok(best)
}

/// The fixed camera (see the module docs): in the base frame, then placed by the base
/// pose.
#[derive(Debug, Clone)]
pub struct Camera {
    pub eye: Vector3<f64>,
    pub target: Vector3<f64>,
    pub up: Vector3<f64>,
    /// Vertical field of view, rad.
    pub fov_y: f64,
    pub width: u32,
    pub height: u32,
}

impl Camera {
    /// Target (0.35, 0, 0.42) m in the base frame; the eye 2.2 m from it along
    /// (−0.25, 1, 0.5) (left-above, a little behind); up = base z; 40° vertical field
    /// of view.
    pub fn fixed(base: &Isometry3<f64>, width: u32, height: u32) -> Camera {
        let target = Vector3::new(0.35, 0.0, 0.42);
        let eye = target + Vector3::new(-0.25, 1.0, 0.5).normalize() * 2.2;
        Camera {
            eye: (base * Point3::from(eye)).coords,
            target: (base * Point3::from(target)).coords,
            up: base.rotation * Vector3::z(),
            fov_y: 40f64.to_radians(),
            width,
            height,
        }
    }

    /// World to camera: rows right, down, forward.
    fn rotation(&self) -> Matrix3<f64> {
        let f = (self.target - self.eye).normalize();
        let r = f.cross(&self.up).normalize();
        let d = f.cross(&r);
        Matrix3::from_rows(&[r.transpose(), d.transpose(), f.transpose()])
    }

    /// Focal length, pixels.
    fn focal(&self) -> f64 {
        self.height as f64 / 2.0 / (self.fov_y / 2.0).tan()
    }

    /// The 3×4 matrix P from world coordinates to pixel coordinates: for a world point
    /// X, (u, v, w) = P [X; 1] and the pixel is (u / w, v / w) — u to the right, v down,
    /// from the image's top-left corner (pixel column i covers i ≤ u < i + 1).
    pub fn matrix(&self) -> [[f64; 4]; 3] {
        let r = self.rotation();
        let t = -(r * self.eye);
        let (f, cx, cy) = (self.focal(), self.width as f64 / 2.0, self.height as f64 / 2.0);
        let k = Matrix3::new(f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0);
        let kr = k * r;
        let kt = k * t;
        let mut p = [[0.0; 4]; 3];
        for i in 0..3 {
            for j in 0..3 {
                p[i][j] = kr[(i, j)];
            }
            p[i][3] = kt[i];
        }
        p
    }

    /// Pixel coordinates of a world point, or `None` behind the camera.
    pub fn project(&self, x: &Vector3<f64>) -> Option<(f64, f64)> {
        let p = self.matrix();
        let h = [x.x, x.y, x.z, 1.0];
        let row = |i: usize| (0..4).map(|j| p[i][j] * h[j]).sum::<f64>();
        let w = row(2);
        (w > 1e-9).then(|| (row(0) / w, row(1) / w))
    }
}

/// How a triangle is coloured.
#[derive(Debug, Clone, Copy)]
enum Paint {
    /// Shaded in this colour.
    Lit([f64; 3]),
    /// The ground: grid lines in the base frame.
    Ground,
}

#[derive(Debug, Clone, Copy)]
struct Tri {
    v: [Vector3<f64>; 3],
    n: [Vector3<f64>; 3],
    paint: Paint,
}

#[derive(Default)]
struct Mesh {
    tris: Vec<Tri>,
}

const SEGMENTS: usize = 40;

impl Mesh {
    fn tri(&mut self, v: [Vector3<f64>; 3], n: [Vector3<f64>; 3], paint: Paint) {
        self.tris.push(Tri { v, n, paint });
    }

    /// A flat quad a-b-c-d with normal `n`.
    fn quad(&mut self, q: [Vector3<f64>; 4], n: Vector3<f64>, paint: Paint) {
        self.tri([q[0], q[1], q[2]], [n; 3], paint);
        self.tri([q[0], q[2], q[3]], [n; 3], paint);
    }

    /// A box of half extents `h` centred on `pose`.
    fn cuboid(&mut self, pose: &Isometry3<f64>, h: Vector3<f64>, c: [f64; 3]) {
        let p = |x: f64, y: f64, z: f64| (pose * Point3::new(x * h.x, y * h.y, z * h.z)).coords;
        for axis in 0..3 {
            for s in [-1.0, 1.0] {
                let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
                let corner = |a: f64, b: f64| {
                    let mut k = [0.0; 3];
                    k[axis] = s;
                    k[u] = a;
                    k[v] = b;
                    p(k[0], k[1], k[2])
                };
                let mut n = Vector3::zeros();
                n[axis] = s;
                self.quad([corner(-1.0, -1.0), corner(1.0, -1.0), corner(1.0, 1.0), corner(-1.0, 1.0)], pose.rotation * n, Paint::Lit(c));
            }
        }
    }

    /// An ellipsoid of radii `r` centred on `pose`.
    fn ellipsoid(&mut self, pose: &Isometry3<f64>, r: Vector3<f64>, c: [f64; 3]) {
        let (nu, nv) = (SEGMENTS, SEGMENTS / 2);
        let unit = |i: usize, j: usize| {
            let (th, ph) = (std::f64::consts::TAU * i as f64 / nu as f64, std::f64::consts::PI * j as f64 / nv as f64);
            Vector3::new(ph.sin() * th.cos(), ph.sin() * th.sin(), ph.cos())
        };
        let at = |u: Vector3<f64>| (pose * Point3::new(u.x * r.x, u.y * r.y, u.z * r.z)).coords;
        let normal = |u: Vector3<f64>| pose.rotation * Vector3::new(u.x / r.x, u.y / r.y, u.z / r.z).normalize();
        for i in 0..nu {
            for j in 0..nv {
                let q = [unit(i, j), unit(i + 1, j), unit(i + 1, j + 1), unit(i, j + 1)];
                self.tri([at(q[0]), at(q[1]), at(q[2])], [normal(q[0]), normal(q[1]), normal(q[2])], Paint::Lit(c));
                self.tri([at(q[0]), at(q[2]), at(q[3])], [normal(q[0]), normal(q[2]), normal(q[3])], Paint::Lit(c));
            }
        }
    }

    /// A cylinder of `radius` from local z = z0 to z1 on `pose`, with caps; a cone when
    /// `radius1` differs (the radius at z1).
    fn frustum(&mut self, pose: &Isometry3<f64>, radius0: f64, radius1: f64, z0: f64, z1: f64, c: [f64; 3]) {
        let paint = Paint::Lit(c);
        let dir = |i: usize| {
            let a = std::f64::consts::TAU * i as f64 / SEGMENTS as f64;
            Vector3::new(a.cos(), a.sin(), 0.0)
        };
        let at = |d: Vector3<f64>, r: f64, z: f64| (pose * Point3::new(d.x * r, d.y * r, z)).coords;
        // The side's normal leans by the cone's slope.
        let slope = (radius0 - radius1) / (z1 - z0);
        let normal = |d: Vector3<f64>| pose.rotation * Vector3::new(d.x, d.y, slope).normalize();
        let (bottom, top) = (pose.rotation * -Vector3::z(), pose.rotation * Vector3::z());
        let (c0, c1) = ((pose * Point3::new(0.0, 0.0, z0)).coords, (pose * Point3::new(0.0, 0.0, z1)).coords);
        for i in 0..SEGMENTS {
            let (a, b) = (dir(i), dir(i + 1));
            let q = [at(a, radius0, z0), at(b, radius0, z0), at(b, radius1, z1), at(a, radius1, z1)];
            self.tri([q[0], q[1], q[2]], [normal(a), normal(b), normal(b)], paint);
            self.tri([q[0], q[2], q[3]], [normal(a), normal(b), normal(a)], paint);
            if radius0 > 0.0 {
                self.tri([c0, q[1], q[0]], [bottom; 3], paint);
            }
            if radius1 > 0.0 {
                self.tri([c1, q[3], q[2]], [top; 3], paint);
            }
        }
    }

    /// An arrow from `tail` along `dir` (unit): shaft and head, as Foxglove draws one.
    fn arrow(&mut self, tail: &Vector3<f64>, rotation: &UnitQuaternion<f64>, shaft: (f64, f64), head: (f64, f64), c: [f64; 3]) {
        // The primitive points along +x; the frustum is built along z.
        let pose =
            Isometry3::from_parts(Translation3::from(*tail), rotation * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::FRAC_PI_2));
        let (length, diameter) = shaft;
        let (head_length, head_diameter) = head;
        self.frustum(&pose, diameter / 2.0, diameter / 2.0, 0.0, length, c);
        self.frustum(&pose, head_diameter / 2.0, 0.0, length, length + head_length, c);
    }
}

/// The arm's visuals at `q`; returns the number of mesh visuals left out.
fn arm(mesh: &mut Mesh, model: &Model, q: &[f64]) -> Result<usize, String> {
    let urdf = urdf_rs::read_from_string(&model.urdf).map_err(|e| format!("the Model's URDF does not parse ({e})"))?;
    let robot = RobotModel::from_urdf(&urdf, Some(&model.base_link), Some(&model.tool_link)).map_err(|e| format!("the Model's URDF: {e}"))?;
    if q.len() != robot.dof() {
        return Err(format!("the State has {} joint positions, the Model's robot {} joints", q.len(), robot.dof()));
    }
    let base = model.base_pose.isometry();
    let placements = forward_kinematics(&robot, q);
    let mut meshes = 0;
    for (k, link) in urdf.links.iter().enumerate() {
        let Some(frame) = robot.frame_id(&link.name) else { continue };
        let pose = base * frame_pose(&robot, &placements, frame);
        let c = if link.name == model.tool_link { TOOL } else { ARM[k % 2] };
        for v in &link.visual {
            let p = pose * crate::scene3d::isometry_of(&v.origin);
            match &v.geometry {
                urdf_rs::Geometry::Box { size } => mesh.cuboid(&p, Vector3::from(size.0) / 2.0, c),
                urdf_rs::Geometry::Cylinder { radius, length } => mesh.frustum(&p, *radius, *radius, -length / 2.0, length / 2.0, c),
                urdf_rs::Geometry::Sphere { radius } => mesh.ellipsoid(&p, Vector3::repeat(*radius), c),
                urdf_rs::Geometry::Capsule { radius, length } => {
                    mesh.frustum(&p, *radius, *radius, -length / 2.0, length / 2.0, c);
                    for z in [-length / 2.0, length / 2.0] {
                        mesh.ellipsoid(&(p * Translation3::new(0.0, 0.0, z)), Vector3::repeat(*radius), c);
                    }
                }
                urdf_rs::Geometry::Mesh { .. } => meshes += 1,
            }
        }
    }
    Ok(meshes)
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or(0.0)
}

fn vec3(v: &Value) -> Vector3<f64> {
    Vector3::new(f(&v["x"]), f(&v["y"]), f(&v["z"]))
}

fn pose_of(v: &Value) -> Isometry3<f64> {
    let o = &v["orientation"];
    let q = nalgebra::Quaternion::new(f(&o["w"]), f(&o["x"]), f(&o["y"]), f(&o["z"]));
    let rotation = if q.norm() > 1e-9 { UnitQuaternion::from_quaternion(q) } else { UnitQuaternion::identity() };
    Isometry3::from_parts(Translation3::from(vec3(&v["position"])), rotation)
}

fn rgb(v: &Value) -> [f64; 3] {
    [f(&v["r"]), f(&v["g"]), f(&v["b"])]
}

/// The scene update's cubes and spheres into `objects`, its arrows into `arrows`; the
/// number of arrows, and a key (colour, label) per object entity.
fn scene(objects: &mut Mesh, arrows: &mut Mesh, update: &Value) -> (usize, Vec<([f64; 3], String)>) {
    let mut n = 0;
    let mut keys = Vec::new();
    for e in update["entities"].as_array().into_iter().flatten() {
        let mut colour = None;
        for c in e["cubes"].as_array().into_iter().flatten() {
            objects.cuboid(&pose_of(&c["pose"]), vec3(&c["size"]) / 2.0, rgb(&c["color"]));
            colour.get_or_insert(rgb(&c["color"]));
        }
        for s in e["spheres"].as_array().into_iter().flatten() {
            objects.ellipsoid(&pose_of(&s["pose"]), vec3(&s["size"]) / 2.0, rgb(&s["color"]));
            colour.get_or_insert(rgb(&s["color"]));
        }
        if let Some(c) = colour {
            let kind = e["metadata"]
                .as_array()
                .into_iter()
                .flatten()
                .find(|m| m["key"] == "kind")
                .and_then(|m| m["value"].as_str());
            keys.push((c, format!("{}{}", e["id"].as_str().unwrap_or("?"), kind.map(|k| format!(": {k}")).unwrap_or_default())));
        }
        for a in e["arrows"].as_array().into_iter().flatten() {
            let p = pose_of(&a["pose"]);
            let shaft = (f(&a["shaft_length"]), f(&a["shaft_diameter"]));
            let head = (f(&a["head_length"]), f(&a["head_diameter"]));
            arrows.arrow(&p.translation.vector, &p.rotation, shaft, head, rgb(&a["color"]));
            n += 1;
        }
    }
    (n, keys)
}

/// The ground: a square of the base's floor (z = 0) around the workspace.
fn ground(mesh: &mut Mesh, base: &Isometry3<f64>) {
    let p = |x: f64, y: f64| (base * Point3::new(x, y, 0.0)).coords;
    mesh.quad([p(-0.8, -1.2), p(1.6, -1.2), p(1.6, 1.2), p(-0.8, 1.2)], base.rotation * Vector3::z(), Paint::Ground);
}

/// A z-buffered RGB raster.
struct Raster {
    w: usize,
    h: usize,
    colour: Vec<[f64; 3]>,
    depth: Vec<f64>,
}

struct View<'a> {
    camera: &'a Camera,
    rotation: Matrix3<f64>,
    focal: f64,
    scale: f64,
    light: Vector3<f64>,
    base_inverse: Isometry3<f64>,
}

impl View<'_> {
    fn shade(&self, paint: Paint, p: &Vector3<f64>, n: &Vector3<f64>) -> [f64; 3] {
        match paint {
            Paint::Ground => {
                let b = self.base_inverse * Point3::from(*p);
                let line = |v: f64, step: f64, half: f64| {
                    let r = v.rem_euclid(step);
                    r < half || step - r < half
                };
                let mut c = [0.95, 0.95, 0.94];
                if line(b.x, 0.1, 0.0025) || line(b.y, 0.1, 0.0025) {
                    c = [0.80, 0.81, 0.83];
                }
                if line(b.x, 0.5, 0.004) || line(b.y, 0.5, 0.004) {
                    c = [0.66, 0.67, 0.70];
                }
                c
            }
            Paint::Lit(base) => {
                let view = (self.camera.eye - p).normalize();
                let mut n = n.normalize();
                if n.dot(&view) < 0.0 {
                    n = -n;
                }
                let diffuse = n.dot(&self.light).max(0.0);
                let half = (self.light + view).normalize();
                let spec = 0.18 * n.dot(&half).max(0.0).powi(40);
                let k = 0.38 + 0.62 * diffuse;
                [base[0] * k + spec, base[1] * k + spec, base[2] * k + spec].map(|x| x.min(1.0))
            }
        }
    }
}

impl Raster {
    fn new(w: usize, h: usize) -> Raster {
        let mut colour = vec![[0.0; 3]; w * h];
        for y in 0..h {
            let s = y as f64 / h as f64;
            let c = [0.98 - 0.08 * s, 0.985 - 0.07 * s, 1.0 - 0.06 * s];
            colour[y * w..(y + 1) * w].fill(c);
        }
        Raster { w, h, colour, depth: vec![f64::INFINITY; w * h] }
    }

    fn draw(&mut self, view: &View, mesh: &Mesh) {
        let (cx, cy) = (self.w as f64 / 2.0, self.h as f64 / 2.0);
        let fl = view.focal * view.scale;
        for t in &mesh.tris {
            let c = t.v.map(|v| view.rotation * (v - view.camera.eye));
            if c.iter().any(|c| c.z < 0.05) {
                continue;
            }
            let s = c.map(|c| (fl * c.x / c.z + cx, fl * c.y / c.z + cy));
            let area = (s[1].0 - s[0].0) * (s[2].1 - s[0].1) - (s[2].0 - s[0].0) * (s[1].1 - s[0].1);
            if area.abs() < 1e-12 {
                continue;
            }
            let x0 = s.iter().map(|p| p.0).fold(f64::INFINITY, f64::min).floor().max(0.0) as usize;
            let x1 = s.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max).ceil().min(self.w as f64) as usize;
            let y0 = s.iter().map(|p| p.1).fold(f64::INFINITY, f64::min).floor().max(0.0) as usize;
            let y1 = s.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max).ceil().min(self.h as f64) as usize;
            let iz = c.map(|c| 1.0 / c.z);
            for y in y0..y1 {
                for x in x0..x1 {
                    let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                    let edge = |a: (f64, f64), b: (f64, f64)| ((b.0 - a.0) * (py - a.1) - (px - a.0) * (b.1 - a.1)) / area;
                    let b = [edge(s[1], s[2]), edge(s[2], s[0]), edge(s[0], s[1])];
                    if b.iter().any(|&b| b < 0.0) {
                        continue;
                    }
                    let inv = b[0] * iz[0] + b[1] * iz[1] + b[2] * iz[2];
                    let depth = 1.0 / inv;
                    let k = y * self.w + x;
                    if depth >= self.depth[k] {
                        continue;
                    }
                    let w = [b[0] * iz[0] / inv, b[1] * iz[1] / inv, b[2] * iz[2] / inv];
                    let p = t.v[0] * w[0] + t.v[1] * w[1] + t.v[2] * w[2];
                    let n = t.n[0] * w[0] + t.n[1] * w[1] + t.n[2] * w[2];
                    self.depth[k] = depth;
                    self.colour[k] = view.shade(t.paint, &p, &n);
                }
            }
        }
    }

    /// Averages `f`×`f` blocks into 8-bit RGB.
    fn downsample(&self, f: usize) -> Vec<u8> {
        let (w, h) = (self.w / f, self.h / f);
        let mut out = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            for x in 0..w {
                let mut sum = [0.0; 3];
                for dy in 0..f {
                    for dx in 0..f {
                        let c = self.colour[(y * f + dy) * self.w + x * f + dx];
                        (0..3).for_each(|i| sum[i] += c[i]);
                    }
                }
                out.extend(sum.map(|s| (s / (f * f) as f64 * 255.0).round().clamp(0.0, 255.0) as u8));
            }
        }
        out
    }
}

/// The default output: `render_{T}.png` beside the recording.
pub fn default_out(recording: &Path, at: f64) -> PathBuf {
    recording.parent().unwrap_or(Path::new("")).join(format!("render_{at}.png"))
}

/// Draws the recording at `options.at` (see the module docs). Input errors (not an
/// MCAP file, no Model, no States, T out of range) are [`Exit::Input`] and name the file;
/// a PNG or JSON that cannot be written is [`Exit::Failure`].
pub fn render(recording: &Path, options: &Options) -> Result<Rendered, Exit> {
    let (w, h) = (options.width, options.height);
    if !(64..=8192).contains(&w) || !(64..=8192).contains(&h) {
        return Err(Exit::Input(format!("--width/--height: {w}×{h}: each must be 64 to 8192 pixels")));
    }
    let rec = read(recording)?;
    let state = nearest(&rec.states, options.at, rec.model.rate_hz).map_err(|e| input(recording, e))?.clone();
    let update = rec.scenes.iter().rev().find(|(t, _)| *t <= options.at + 1e-9);
    let base = rec.model.base_pose.isometry();
    let camera = Camera::fixed(&base, w, h);

    let (mut solid, mut arrows) = (Mesh::default(), Mesh::default());
    ground(&mut solid, &base);
    let meshes = arm(&mut solid, &rec.model, &state.q).map_err(|e| input(recording, e))?;
    let (n_arrows, keys) = update.map_or((0, Vec::new()), |(_, u)| scene(&mut solid, &mut arrows, u));

    let rotation = camera.rotation();
    // A headlight, a little above the camera: whatever faces the camera is lit.
    let light = (rotation.transpose() * Vector3::new(0.1, -0.5, -1.0)).normalize();
    let view = View { camera: &camera, rotation, focal: camera.focal(), scale: SUPERSAMPLE as f64, light, base_inverse: base.inverse() };
    let mut raster = Raster::new(w as usize * SUPERSAMPLE, h as usize * SUPERSAMPLE);
    raster.draw(&view, &solid);
    // Arrows over everything: a clean depth buffer of their own.
    raster.depth.fill(f64::INFINITY);
    raster.draw(&view, &arrows);
    let pixels = raster.downsample(SUPERSAMPLE);

    let png = options.out.clone().unwrap_or_else(|| default_out(recording, options.at));
    let name = rec.scenario.clone().unwrap_or_else(|| recording.display().to_string());
    let lines = Legend {
        title: format!("{name} — t = {} s", options.at),
        detail: format!(
            "State seq {} at {:.3} s; scene at {}; {} force arrow{}",
            state.seq,
            state.time,
            update.map_or("— (no /scene)".to_owned(), |(t, _)| format!("{t:.3} s")),
            n_arrows,
            if n_arrows == 1 { "" } else { "s" }
        ),
        meshes,
        keys,
    };
    write_png(&png, &pixels, (w, h), &lines).map_err(|e| Exit::Failure(format!("{}: {e}", png.display())))?;

    let json_path = png.with_extension("json");
    let facts = json!({
        "recording": recording.display().to_string(),
        "image": png.display().to_string(),
        "at": options.at,
        "scenario": rec.scenario,
        "state": {"time": state.time, "seq": state.seq, "q": state.q},
        "scene_time": update.map(|(t, _)| *t),
        "camera": {
            "world_to_pixel": camera.matrix(),
            "convention": "(u, v, w) = world_to_pixel · [x, y, z, 1] (world frame, m); the pixel is (u/w, v/w): u to the right, v down, from the image's top-left corner",
            "eye": [camera.eye.x, camera.eye.y, camera.eye.z],
            "target": [camera.target.x, camera.target.y, camera.target.z],
            "up": [camera.up.x, camera.up.y, camera.up.z],
            "fov_y_deg": camera.fov_y.to_degrees(),
            "width": w,
            "height": h,
        },
    });
    std::fs::write(&json_path, serde_json::to_string_pretty(&facts).expect("JSON") + "\n")
        .map_err(|e| Exit::Failure(format!("{}: {e}", json_path.display())))?;
    Ok(Rendered { png, json: json_path, state_time: state.time })
}

struct Legend {
    title: String,
    detail: String,
    meshes: usize,
    /// A colour and label per scene object.
    keys: Vec<([f64; 3], String)>,
}

fn write_png(path: &Path, pixels: &[u8], (w, h): (u32, u32), legend: &Legend) -> Result<(), String> {
    crate::plot::register_font();
    let mut backend = BitMapBackend::new(path, (w, h));
    backend.blit_bitmap((0, 0), (w, h), pixels).map_err(|e| e.to_string())?;
    let root = backend.into_drawing_area();
    let e = |x: DrawingAreaErrorKind<_>| x.to_string();
    let title = ("sans-serif", 20).into_font().color(&BLACK);
    let small = ("sans-serif", 14).into_font().color(&RGBColor(40, 40, 40));
    root.draw(&Rectangle::new([(0, 0), (w as i32, 58)], RGBColor(255, 255, 255).mix(0.75).filled()))
        .map_err(e)?;
    root.draw_text(&legend.title, &title, (10, 6)).map_err(e)?;
    root.draw_text(&legend.detail, &small, (10, 34)).map_err(e)?;
    // The key, bottom left.
    let to8 = |c: [f64; 3]| RGBColor((c[0] * 255.0) as u8, (c[1] * 255.0) as u8, (c[2] * 255.0) as u8);
    let mut keys = vec![(to8(ARM[0]), "arm (URDF visuals at the State's q)".to_owned())];
    keys.extend(legend.keys.iter().map(|(c, l)| (to8(*c), l.clone())));
    keys.push((RGBColor(230, 26, 26), format!("contact force on the object, {} cm per N", crate::scene3d::ARROW_M_PER_N * 100.0)));
    if legend.meshes > 0 {
        keys.push((RGBColor(255, 255, 255), format!("{} mesh visual(s) not drawn", legend.meshes)));
    }
    let (x0, row) = (10, 20);
    let y0 = h as i32 - 10 - row * keys.len() as i32 - 22;
    root.draw(&Rectangle::new([(0, y0 - 6), (330, h as i32)], RGBColor(255, 255, 255).mix(0.75).filled()))
        .map_err(e)?;
    for (i, (c, label)) in keys.iter().enumerate() {
        let y = y0 + row * i as i32;
        root.draw(&Rectangle::new([(x0, y + 2), (x0 + 14, y + 16)], c.filled())).map_err(e)?;
        root.draw_text(label, &small, (x0 + 22, y + 1)).map_err(e)?;
    }
    root.draw_text("grid 0.1 m on the base's floor; camera fixed in the base frame", &small, (x0, y0 + row * keys.len() as i32 + 2))
        .map_err(e)?;
    root.present().map_err(e)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_matrix_projects_as_the_camera_does() {
        let base = Isometry3::from_parts(Translation3::new(0.1, 0.2, 0.0), UnitQuaternion::from_euler_angles(0.0, 0.0, 0.3));
        let cam = Camera::fixed(&base, 960, 720);
        // The target is the image centre; up is up.
        let (u, v) = cam.project(&cam.target).unwrap();
        assert!((u - 480.0).abs() < 1e-9 && (v - 360.0).abs() < 1e-9, "{u} {v}");
        let above = cam.project(&(cam.target + cam.up * 0.1)).unwrap();
        assert!(above.1 < v, "higher is further up the image");
        // The rasteriser puts a point where the matrix does.
        let view = View { camera: &cam, rotation: cam.rotation(), focal: cam.focal(), scale: 1.0, light: Vector3::z(), base_inverse: base.inverse() };
        let mut r = Raster::new(960, 720);
        let mut m = Mesh::default();
        let p = base * Point3::new(0.5, 0.1, 0.3);
        m.ellipsoid(&Isometry3::translation(p.x, p.y, p.z), Vector3::repeat(0.01), [1.0, 0.0, 0.0]);
        r.draw(&view, &m);
        let (u, v) = cam.project(&p.coords).unwrap();
        let c = r.colour[v as usize * 960 + u as usize];
        assert!(c[0] > 0.3 && c[1] < 0.2, "{c:?} at ({u}, {v})");
    }

    #[test]
    fn the_nearest_state_and_the_range() {
        let states: Vec<StateAt> = (1..=10).map(|k| StateAt { time: k as f64 * 0.002, seq: k, q: vec![] }).collect();
        assert_eq!(nearest(&states, 0.0071, 500.0).unwrap().seq, 4);
        assert_eq!(nearest(&states, 0.0205, 500.0).unwrap().seq, 10);
        let e = nearest(&states, 0.5, 500.0).unwrap_err();
        assert!(e.contains("0.002 s to 0.020 s"), "{e}");
    }
}
