//! Checks deploy/robots/kuka_lwr4.urdf against the published KUKA LWR-IV figures whose
//! sources deploy/robots/README.md lists (kinematics: the CentroEPiaggio kuka-lwr
//! description and dqrobotics' DH; limits: KUKA's data; masses and COMs: the kuka-isir
//! rtt_lwr description). The test reads the file with urdf-rs directly, so it does
//! not depend on strata-core's own model code. All expected numbers are
//! written out here on their own, not copied from the URDF.

use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};
use std::f64::consts::FRAC_PI_2;
use urdf_rs::{Geometry, JointType, Robot};

const URDF_PATH: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/robots/kuka_lwr4.urdf");

fn robot() -> Robot {
    let text = std::fs::read_to_string(URDF_PATH).expect("read kuka_lwr4.urdf");
    urdf_rs::read_from_string(&text).expect("urdf-rs parses kuka_lwr4.urdf")
}

fn deg(x: f64) -> f64 {
    x.to_radians()
}

// ---- expected figures (the sources of deploy/robots/README.md) -------------

const JOINTS: [&str; 7] = ["lwr_joint_1", "lwr_joint_2", "lwr_joint_3", "lwr_joint_4", "lwr_joint_5", "lwr_joint_6", "lwr_joint_7"];
const LINKS: [&str; 8] = ["lwr_base_link", "lwr_link_1", "lwr_link_2", "lwr_link_3", "lwr_link_4", "lwr_link_5", "lwr_link_6", "lwr_link_7"];
const OFFSETS_Z: [f64; 7] = [0.11, 0.2005, 0.2, 0.2, 0.2, 0.19, 0.078];
const AXES: [[f64; 3]; 7] = [[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]];
const POS_LIMIT_DEG: [f64; 7] = [170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 170.0];
const VEL_LIMIT_DEG: [f64; 7] = [110.0, 110.0, 128.0, 128.0, 204.0, 184.0, 184.0];
const EFFORT_NM: [f64; 7] = [176.0, 176.0, 100.0, 100.0, 100.0, 38.0, 38.0];
/// base, links 1..7
const MASSES: [f64; 8] = [1.210, 2.303, 2.303, 2.303, 2.303, 1.601, 1.493, 0.109];

/// Physical extent of each link along its own z axis at q = 0, as
/// (z_min, z_max) in the link frame, and the radius that bounds it. Links
/// 1..5 run from their joint to the next one. Link 6 is the wrist housing
/// around the wrist centre, reaching up to the flange. Link 7 is the flange
/// disc behind the flange face (its frame is on the face).
const SEGMENTS: [(f64, f64, f64); 8] = [
    (0.0, 0.11, 0.07),
    (0.0, 0.2005, 0.07),
    (0.0, 0.2, 0.07),
    (0.0, 0.2, 0.07),
    (0.0, 0.2, 0.07),
    (0.0, 0.19, 0.07),
    (-0.07, 0.078, 0.07),
    (-0.078, 0.0, 0.05),
];

/// COMs from kuka-isir's CAD data, in the kuka-isir link frames.
const COM_ISIR: [[f64; 3]; 7] = [
    [0.0, 0.0233, 0.1181],
    [0.0, -0.0327, 0.0737],
    [0.0, -0.0233, 0.1182],
    [0.0, 0.0327, 0.0737],
    [0.0, 0.0208, 0.0862],
    [0.0, -0.0045, -0.0030],
    [0.0, 0.0, -0.0158],
];
/// kuka-isir's joint offsets (rtt_lwr lwr_description/urdf/lwr.urdf.xacro).
const OFFSETS_ISIR: [f64; 7] = [0.102, 0.2085, 0.1915, 0.2085, 0.1915, 0.1985, 0.078];

// ---- helpers ----------------------------------------------------------------

fn pose_of(xyz: &[f64; 3], rpy: &[f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::new(xyz[0], xyz[1], xyz[2]), UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]))
}

fn link_index(robot: &Robot, name: &str) -> usize {
    robot.links.iter().position(|l| l.name == name).unwrap_or_else(|| panic!("link {name} missing"))
}

/// The revolute joints in chain order, starting from the root link.
fn chain(robot: &Robot) -> Vec<&urdf_rs::Joint> {
    let mut out = Vec::new();
    let mut parent = "lwr_base_link".to_string();
    while let Some(j) = robot.joints.iter().find(|j| j.parent.link == parent) {
        if j.joint_type == JointType::Revolute {
            out.push(j);
        }
        parent = j.child.link.clone();
    }
    out
}

/// Flange pose from the URDF for joint angles q.
fn fk_urdf(robot: &Robot, q: &[f64; 7]) -> Isometry3<f64> {
    let mut t = Isometry3::identity();
    let mut parent = "lwr_base_link".to_string();
    let mut i = 0;
    while let Some(j) = robot.joints.iter().find(|j| j.parent.link == parent) {
        t *= pose_of(&j.origin.xyz, &j.origin.rpy);
        if j.joint_type == JointType::Revolute {
            let axis = Vector3::new(j.axis.xyz[0], j.axis.xyz[1], j.axis.xyz[2]);
            t *= UnitQuaternion::from_scaled_axis(axis.normalize() * q[i]);
            i += 1;
        }
        parent = j.child.link.clone();
    }
    assert_eq!(parent, "lwr_tool_link", "chain must end at the tool link");
    assert_eq!(i, 7);
    t
}

/// Standard DH: T_i = Rz(θ) Tz(d) Tx(a) Rx(α).
fn fk_dh(q: &[f64; 7]) -> Isometry3<f64> {
    let d = [0.3105, 0.0, 0.4, 0.0, 0.39, 0.0, 0.078];
    let alpha = [FRAC_PI_2, -FRAC_PI_2, -FRAC_PI_2, FRAC_PI_2, FRAC_PI_2, -FRAC_PI_2, 0.0];
    let mut t = Isometry3::identity();
    for i in 0..7 {
        t *= Isometry3::rotation(Vector3::z() * q[i]) * Isometry3::translation(0.0, 0.0, d[i]) * Isometry3::rotation(Vector3::x() * alpha[i]);
    }
    t
}

fn inertia_matrix(i: &urdf_rs::Inertia) -> Matrix3<f64> {
    Matrix3::new(
        i.ixx, i.ixy, i.ixz, //
        i.ixy, i.iyy, i.iyz, //
        i.ixz, i.iyz, i.izz,
    )
}

/// Small deterministic generator so the test needs no extra crates.
struct Lcg(u64);
impl Lcg {
    fn unit(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

// ---- tests ----------------------------------------------------------------

#[test]
fn parses_with_expected_links() {
    let r = robot();
    assert_eq!(r.name, "kuka_lwr4");
    for name in LINKS.iter().chain(["lwr_tool_link"].iter()) {
        link_index(&r, name);
    }
    assert_eq!(r.links.len(), 9);
    assert_eq!(r.joints.len(), 8);
}

#[test]
fn seven_revolute_joints_with_offsets_axes_and_limits() {
    let r = robot();
    let joints = chain(&r);
    assert_eq!(joints.len(), 7);
    for (i, j) in joints.iter().enumerate() {
        assert_eq!(j.name, JOINTS[i]);
        assert_eq!(j.parent.link, LINKS[i]);
        assert_eq!(j.child.link, LINKS[i + 1]);
        assert_eq!(&j.origin.xyz.0[..2], &[0.0, 0.0], "{}", j.name);
        assert!((j.origin.xyz[2] - OFFSETS_Z[i]).abs() < 1e-12, "{}", j.name);
        assert_eq!(j.origin.rpy.0, [0.0, 0.0, 0.0], "{}", j.name);
        assert_eq!(j.axis.xyz.0, AXES[i], "{}", j.name);

        let lim = &j.limit;
        let p = deg(POS_LIMIT_DEG[i]);
        assert!((lim.lower + p).abs() < 1e-12, "{} lower {}", j.name, lim.lower);
        assert!((lim.upper - p).abs() < 1e-12, "{} upper {}", j.name, lim.upper);
        assert!((lim.velocity - deg(VEL_LIMIT_DEG[i])).abs() < 1e-12, "{} velocity {}", j.name, lim.velocity);
        assert!((lim.effort - EFFORT_NM[i]).abs() < 1e-12, "{}", j.name);

        let dynamics = j.dynamics.as_ref().expect("dynamics element");
        assert_eq!((dynamics.damping, dynamics.friction), (0.0, 0.0));
    }
    let tool = r.joints.iter().find(|j| j.name == "lwr_tool_joint").expect("tool joint");
    assert_eq!(tool.joint_type, JointType::Fixed);
    assert_eq!(tool.parent.link, "lwr_link_7");
    assert_eq!(tool.child.link, "lwr_tool_link");
    assert_eq!(tool.origin.xyz.0, [0.0; 3]);
    assert_eq!(tool.origin.rpy.0, [0.0; 3]);
}

#[test]
fn flange_at_1_1785_and_equal_to_standard_dh() {
    let r = robot();
    let home = fk_urdf(&r, &[0.0; 7]);
    assert!((home.translation.vector - Vector3::new(0.0, 0.0, 1.1785)).norm() < 1e-12);
    assert!(home.rotation.angle() < 1e-12);

    let mut rng = Lcg(0x5eed);
    for _ in 0..200 {
        let mut q = [0.0; 7];
        for (i, qi) in q.iter_mut().enumerate() {
            *qi = (2.0 * rng.unit() - 1.0) * deg(POS_LIMIT_DEG[i]);
        }
        let a = fk_urdf(&r, &q);
        let b = fk_dh(&q);
        let dp = (a.translation.vector - b.translation.vector).norm();
        let dr = (a.rotation.inverse() * b.rotation).angle();
        assert!(dp < 1e-12 && dr < 1e-12, "q = {q:?}: dp {dp}, dr {dr}");
    }
}

#[test]
fn masses_and_total_mass() {
    let r = robot();
    for (name, m) in LINKS.iter().zip(MASSES) {
        let link = &r.links[link_index(&r, name)];
        assert!((link.inertial.mass.value - m).abs() < 1e-12, "{name}");
    }
    // The flange frame carries a collision sphere but no mass.
    let tool = &r.links[link_index(&r, "lwr_tool_link")];
    assert_eq!(tool.inertial.mass.value, 0.0);

    let total: f64 = r.links.iter().map(|l| l.inertial.mass.value).sum();
    assert!((total - 13.625).abs() < 1e-9, "total {total}");
    let moving: f64 = total - MASSES[0];
    assert!((moving - 12.415).abs() < 1e-9, "moving {moving}");
}

#[test]
fn inertias_are_physical() {
    let r = robot();
    for name in LINKS {
        let link = &r.links[link_index(&r, name)];
        let inertial = &link.inertial;
        let m = inertia_matrix(&inertial.inertia);
        assert_eq!(m, m.transpose(), "{name} symmetric");
        // rapier3d-urdf uses only the translation of <inertial><origin>, so a
        // rotated inertial frame would be silently wrong there.
        assert_eq!(inertial.origin.rpy.0, [0.0; 3], "{name}");

        let eig = m.symmetric_eigen().eigenvalues;
        let (a, b, c) = (eig[0], eig[1], eig[2]);
        assert!(a > 0.0 && b > 0.0 && c > 0.0, "{name} not PD: {eig:?}");
        assert!(m.cholesky().is_some(), "{name} Cholesky");
        assert!(a + b >= c && b + c >= a && a + c >= b, "{name} triangle: {eig:?}");

        // Sanity of size: radius of gyration below 0.15 m on every axis,
        // and not absurdly small either (> 5 mm).
        let mass = inertial.mass.value;
        for k in [a, b, c] {
            let rg = (k / mass).sqrt();
            assert!((0.005..0.15).contains(&rg), "{name}: radius of gyration {rg}");
        }
    }
    // The wrist: link 7 about its own axis, 1e-4 .. 2e-4 kg m².
    let l7 = &r.links[link_index(&r, "lwr_link_7")].inertial.inertia;
    assert!((1e-4..=2e-4).contains(&l7.izz), "link 7 Izz {}", l7.izz);
}

#[test]
fn coms_are_inside_their_segments() {
    let r = robot();
    for (k, name) in LINKS.iter().enumerate() {
        let c = &r.links[link_index(&r, name)].inertial.origin.xyz;
        let c = Vector3::new(c[0], c[1], c[2]);
        assert!(c.norm() < 0.3, "{name}: COM {c:?} too far from frame");
        let (z0, z1, rad) = SEGMENTS[k];
        assert!(c.z >= z0 && c.z <= z1, "{name}: COM z {} outside [{z0}, {z1}]", c.z);
        assert!(c.xy().norm() <= rad, "{name}: COM off axis by {}", c.xy().norm());
    }
}

#[test]
fn coms_are_the_kuka_isir_points() {
    // Same physical point at q = 0: the frame heights differ, the
    // orientations do not.
    let r = robot();
    let mut z_ours = 0.0;
    let mut z_isir = 0.0;
    for i in 0..7 {
        z_ours += OFFSETS_Z[i];
        z_isir += OFFSETS_ISIR[i];
        let c = &r.links[link_index(&r, LINKS[i + 1])].inertial.origin.xyz;
        let world_ours = Vector3::new(c[0], c[1], c[2] + z_ours);
        let s = COM_ISIR[i];
        let world_isir = Vector3::new(s[0], s[1], s[2] + z_isir);
        assert!((world_ours - world_isir).norm() < 1e-9, "{}: {world_ours:?} vs {world_isir:?}", LINKS[i + 1]);
    }
    assert!((z_ours - z_isir).abs() < 1e-12);
}

#[test]
fn collision_shapes_of_non_adjacent_links_are_apart_at_home() {
    // At q = 0 every frame is world-aligned and every shape is centred on the
    // z axis, so it is enough to compare the z intervals.
    let r = robot();
    let names: Vec<&str> = LINKS.iter().copied().chain(["lwr_tool_link"]).collect();
    let mut z_frame = vec![0.0];
    for off in OFFSETS_Z {
        z_frame.push(z_frame.last().unwrap() + off);
    }
    z_frame.push(*z_frame.last().unwrap()); // tool = flange

    let mut spans = Vec::new();
    for (k, name) in names.iter().enumerate() {
        let link = &r.links[link_index(&r, name)];
        assert!(!link.collision.is_empty(), "{name} has no collision shape");
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        for col in &link.collision {
            assert_eq!(&col.origin.xyz.0[..2], &[0.0, 0.0], "{name}");
            assert_eq!(col.origin.rpy.0, [0.0; 3], "{name}");
            let half = match col.geometry {
                Geometry::Cylinder { radius, length } => {
                    assert!((0.01..=0.07).contains(&radius), "{name} radius {radius}");
                    length / 2.0
                }
                Geometry::Sphere { radius } => radius,
                ref g => panic!("{name}: unexpected geometry {g:?}"),
            };
            let zc = z_frame[k] + col.origin.xyz[2];
            lo = lo.min(zc - half);
            hi = hi.max(zc + half);
        }
        spans.push((lo, hi));
    }
    for a in 0..names.len() {
        for b in a + 2..names.len() {
            let (lo_a, hi_a) = spans[a];
            let (lo_b, hi_b) = spans[b];
            assert!(hi_a < lo_b || hi_b < lo_a, "{} [{lo_a}, {hi_a}] overlaps {} [{lo_b}, {hi_b}]", names[a], names[b]);
        }
    }
}
