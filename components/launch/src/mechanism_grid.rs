//! `strata experiment mechanisms`: the door and drawer sets on a grid of mechanisms they
//! do not ship (beyond the paper's Table VI, which opens one door and one drawer). Every
//! point is `deploy/door_opening.toml` or `deploy/drawer_opening.toml` with only
//! `[hardware]` changed by `--set`: the scene's geometry and the start pose. The tasks and
//! the estimator are the sets' own and know nothing of the mechanism.
//!
//! - Doors: radius 0.25 and 0.5 m × hinge left and right × closing spring 1 and 4
//!   N·m/rad × leaf mass 2 and 10 kg (16), each with its stop at 62° ([`DOOR_STOP_RAD`]).
//! - Drawers: opening along base −x turned by −60°, −30°, 0°, 30°, 60° in the horizontal
//!   plane, and along −x sloped by −25° and +25°, × dry friction 1 and 6 N (14), each
//!   with its stop at 0.3 m (the set's).
//!
//! Every point starts the tool at [`GRID_Q0`] (a right-hinged door from its mirror image,
//! [`Mechanism::start`]) with the set's first guess (−x): up to 60° off the true direction. Each must open (a door to 60°, a drawer by 0.25 m) within
//! the set's 30 s, with an internal force RMS of at most [`INTERNAL_RMS_MAX_N`] and a
//! grasp force of at most [`GRASP_MAX_N`] over the whole run, end stop included.

use crate::experiment::{repo_file, run_points, Point};
use crate::plot::{hline, write_png, Chart, Line, SIZE};
use std::path::Path;
use strata_runtime::Exit;

/// The start of every grid point: the tool at (0.85, 0, 0.35) m pointing along +x, tool y
/// vertical, the arm in its x-z plane (q1 = q3 = q5 = 0, q7 = 90°). From the sets' own
/// starts (0.75–0.80 m out) a 0.5 m door drives the elbow (q4) into its 120° limit
/// before 60°: the handle comes 0.43 m closer to the base. From here the elbow keeps
/// about 0.05 rad of margin at the door's stop, and the wrist (q6) stays between 0.16
/// and 0.95 rad, clear of its singularity at 0, along every path of the grid.
#[allow(clippy::approx_constant)] // q7 = 1.5708 as the deploy files write it
pub const GRID_Q0: [f64; 7] = [0.0, -1.3142, 0.0, 0.4163, 0.0, 0.1597, 1.5708];

/// The mirror image of a configuration in the base's x-z plane: the LWR's joints 1, 3, 5
/// and 7 turn about axes that lie in that plane when the others do, so they change sign.
pub fn mirrored(q: [f64; 7]) -> [f64; 7] {
    [-q[0], q[1], -q[2], q[3], -q[4], q[5], -q[6]]
}
/// The doors' opening stop (62°): past the 60° goal, short of the arm's reach.
pub const DOOR_STOP_RAD: f64 = 1.08;
/// The continuous joint-limit handling with a 0.2 rad band: a 0.5 m door takes the elbow
/// (q4) within 0.05 rad of its limit, where the paper's locking shakes the grasp.
const SMOOTH: &str = "combiner.limits=smooth";
const BAND: &str = "combiner.limit_band_rad=0.2";
/// Goals over the whole run.
pub const INTERNAL_RMS_MAX_N: f64 = 5.0;
pub const GRASP_MAX_N: f64 = 30.0;

/// One mechanism of the grid.
#[derive(Debug, Clone, PartialEq)]
pub enum Mechanism {
    Door { radius_m: f64, hinge: &'static str, spring_nm_per_rad: f64, mass_kg: f64 },
    Drawer { azimuth_deg: f64, slope_deg: f64, friction_n: f64 },
}

impl Mechanism {
    /// A short name, also the run's directory.
    pub fn name(&self) -> String {
        match self {
            Mechanism::Door { radius_m, hinge, spring_nm_per_rad, mass_kg } => format!("door_r{radius_m}_{hinge}_k{spring_nm_per_rad}_m{mass_kg}"),
            Mechanism::Drawer { azimuth_deg, slope_deg, friction_n } => format!("drawer_az{azimuth_deg}_slope{slope_deg}_f{friction_n}"),
        }
    }

    /// The opening direction of a drawer, base frame: −x turned by the azimuth about +z
    /// (positive towards +y) and raised by the slope.
    pub fn drawer_axis(azimuth_deg: f64, slope_deg: f64) -> [f64; 3] {
        let (a, s) = (azimuth_deg.to_radians(), slope_deg.to_radians());
        [-a.cos() * s.cos(), a.sin() * s.cos(), s.sin()]
    }

    /// The start pose: [`GRID_Q0`], or for a door hinged on the right its mirror image
    /// (q7 = −90°: the same grasp of the vertical handle bar, the gripper turned over), as an
    /// operator starts a door that opens the other way. The right-hinged door's path is the
    /// mirror of the left one's, and so is the arm's: from [`GRID_Q0`] itself a 0.5 m door
    /// hinged on the right turns q7 from 90° to 163°, 7° short of its limit, where q5 and q6
    /// are in their bands too; with three wrist joints held back the arm settles into a
    /// 1 Hz limit cycle against the door's stop (internal force 9.5 N RMS, grasp 53 N).
    pub fn start(&self) -> [f64; 7] {
        match self {
            Mechanism::Door { hinge: "right", .. } => mirrored(GRID_Q0),
            _ => GRID_Q0,
        }
    }

    /// The deploy file and the `--set` overrides of this point.
    fn point(&self) -> (&'static str, Vec<String>) {
        let q0 = format!("hardware.q0=[{}]", self.start().map(|q| q.to_string()).join(", "));
        match self {
            Mechanism::Door { radius_m, hinge, spring_nm_per_rad, mass_kg } => (
                "deploy/door_opening.toml",
                vec![
                    q0,
                    format!("hardware.scene.radius_m={radius_m}"),
                    format!("hardware.scene.hinge_side={hinge}"),
                    format!("hardware.scene.stiffness_nm_per_rad={spring_nm_per_rad}"),
                    format!("hardware.scene.mass_kg={mass_kg}"),
                    format!("hardware.scene.max_angle_rad={DOOR_STOP_RAD}"),
                    // The set pulls at most the paper's 10 N; a stiff small door needs 17 N at 60°.
                    r#"task.door_force.from_constraint={ estimator = "door", magnitude = 25.0, speed_m_per_s = 0.03 }"#.into(),
                    SMOOTH.into(),
                    BAND.into(),
                ],
            ),
            Mechanism::Drawer { azimuth_deg, slope_deg, friction_n } => {
                let [x, y, z] = Mechanism::drawer_axis(*azimuth_deg, *slope_deg);
                (
                    "deploy/drawer_opening.toml",
                    vec![q0, format!("hardware.scene.axis=[{x}, {y}, {z}]"), format!("hardware.scene.friction_n={friction_n}"), SMOOTH.into(), BAND.into()],
                )
            }
        }
    }
}

/// The grid, doors first.
pub fn grid() -> Vec<Mechanism> {
    let mut v = Vec::new();
    for radius_m in [0.25, 0.5] {
        for hinge in ["left", "right"] {
            for spring_nm_per_rad in [1.0, 4.0] {
                for mass_kg in [2.0, 10.0] {
                    v.push(Mechanism::Door { radius_m, hinge, spring_nm_per_rad, mass_kg });
                }
            }
        }
    }
    let directions = [(-60.0, 0.0), (-30.0, 0.0), (0.0, 0.0), (30.0, 0.0), (60.0, 0.0), (0.0, -25.0), (0.0, 25.0)];
    for (azimuth_deg, slope_deg) in directions {
        for friction_n in [1.0, 6.0] {
            v.push(Mechanism::Drawer { azimuth_deg, slope_deg, friction_n });
        }
    }
    v
}

/// The figures of one point's metrics.json that the table shows, and whether it met
/// every goal.
fn verdict(m: &serde_json::Value) -> (Vec<Option<f64>>, bool) {
    let num = |k: &str| m.get(k).and_then(|v| v.as_f64());
    let values: Vec<Option<f64>> = COLUMNS.iter().map(|k| num(k)).collect();
    let reached = num("opening_goal_reached_s").is_some();
    let gentle = num("internal_force_rms_n").is_some_and(|v| v <= INTERNAL_RMS_MAX_N) && num("grasp_force_max_n").is_some_and(|v| v <= GRASP_MAX_N);
    (values, reached && gentle)
}

/// metrics.json keys in the table, after the mechanism's parameters.
const COLUMNS: [&str; 8] = [
    "opening_goal_reached_s",
    "internal_force_rms_n",
    "internal_force_max_n",
    "grasp_force_max_n",
    "estimate_error_rms_deg",
    "at_end_s",
    "door_angle_max_deg",
    "drawer_travel_max_m",
];

/// `strata experiment mechanisms`.
pub fn run(out: &Path, duration: Option<f64>, jobs: usize) -> Result<(), Exit> {
    let dir = out.join("mechanisms");
    let grid = grid();
    let mut points = Vec::new();
    for (i, m) in grid.iter().enumerate() {
        let (file, sets) = m.point();
        let path = repo_file(file);
        if !path.exists() {
            return Err(Exit::Input(format!("mechanisms: {file} not found (run from the checkout)")));
        }
        points.push(Point { label: m.name(), x: i as f64, file: path, sets, out: dir.join(m.name()) });
    }
    std::fs::create_dir_all(&dir).map_err(|e| Exit::Failure(format!("{}: {e}", dir.display())))?;
    for p in &points {
        crate::overrides::load(&p.file, &p.sets).map_err(|e| Exit::Input(format!("mechanisms: {e}")))?;
    }
    eprintln!("strata experiment mechanisms: {} lockstep runs, {jobs} at a time, in {}", points.len(), dir.display());
    let results = run_points(&points, duration, jobs, "mechanisms");

    let mut csv = format!("mechanism,radius_m,hinge,spring_nm_per_rad,mass_kg,azimuth_deg,slope_deg,friction_n,{},pass\n", COLUMNS.join(","));
    let mut rows = Vec::new();
    let mut failed = Vec::new();
    let show = |v: Option<f64>| v.map(|v| format!("{v:.4}")).unwrap_or_default();
    for ((m, p), r) in grid.iter().zip(&points).zip(&results) {
        let (values, pass) = r.as_ref().map(verdict).unwrap_or((vec![None; COLUMNS.len()], false));
        let params = match m {
            Mechanism::Door { radius_m, hinge, spring_nm_per_rad, mass_kg } => format!("door,{radius_m},{hinge},{spring_nm_per_rad},{mass_kg},,,"),
            Mechanism::Drawer { azimuth_deg, slope_deg, friction_n } => format!("drawer,,,,,{azimuth_deg},{slope_deg},{friction_n}"),
        };
        csv.push_str(&format!("{params},{},{pass}\n", values.iter().map(|v| show(*v)).collect::<Vec<_>>().join(",")));
        let mut row = serde_json::Map::new();
        row.insert("name".into(), serde_json::json!(p.label));
        for (k, v) in COLUMNS.iter().zip(&values) {
            row.insert((*k).into(), serde_json::json!(v));
        }
        row.insert("pass".into(), serde_json::json!(pass));
        row.insert("run".into(), serde_json::json!(p.out.display().to_string()));
        if let Err(e) = r {
            row.insert("error".into(), serde_json::json!(e));
        }
        if !pass {
            failed.push(p.label.clone());
        }
        rows.push(serde_json::Value::Object(row));
    }
    let series = |key: &str| -> Vec<(f64, f64)> {
        points
            .iter()
            .zip(&results)
            .filter_map(|(p, r)| Some((p.x + 1.0, r.as_ref().ok()?.get(key)?.as_f64()?)))
            .collect()
    };
    let n = points.len() as f64;
    let doors = grid.iter().filter(|m| matches!(m, Mechanism::Door { .. })).count();
    let charts = vec![
        Chart::new(
            &format!("Mechanism grid: internal force RMS (points 1–{doors} doors, {}–{} drawers)", doors + 1, points.len()),
            "grid point",
            "internal force RMS (N)",
            vec![Line::markers("internal force RMS", series("internal_force_rms_n")), hline("goal ≤ 5 N", INTERNAL_RMS_MAX_N, 1.0, n)],
        ),
        Chart::new(
            "Mechanism grid: largest grasp force over the run, end stop included",
            "grid point",
            "grasp force max (N)",
            vec![Line::markers("grasp force max", series("grasp_force_max_n")), hline("goal ≤ 30 N", GRASP_MAX_N, 1.0, n)],
        ),
        Chart::new(
            "Mechanism grid: time to open (door 60°, drawer 0.25 m)",
            "grid point",
            "time (s)",
            vec![Line::markers("goal reached", series("opening_goal_reached_s")), hline("30 s", 30.0, 1.0, n)],
        ),
    ];
    let writes = [(out.join("mechanisms.csv"), csv.clone()), (out.join("mechanisms.json"), serde_json::to_string_pretty(&rows).unwrap() + "\n")];
    for (p, text) in &writes {
        std::fs::write(p, text).map_err(|e| Exit::Failure(format!("{}: {e}", p.display())))?;
    }
    let png = out.join("mechanisms.png");
    if let Err(e) = write_png(&png, &charts, (SIZE.0, SIZE.1 / 2 * 3)) {
        eprintln!("strata experiment: {e}");
    }
    print!("{csv}");
    eprintln!("strata experiment mechanisms: wrote {}, mechanisms.csv, mechanisms.json", png.display());
    if !failed.is_empty() {
        return Err(Exit::Failure(format!(
            "mechanisms: {} of {} points missed a goal: {} (see each run's directory)",
            failed.len(),
            points.len(),
            failed.join(", ")
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_grid_spans_the_ranges_and_every_point_has_its_own_directory() {
        let g = grid();
        assert_eq!(g.len(), 30);
        let names: std::collections::BTreeSet<String> = g.iter().map(|m| m.name()).collect();
        assert_eq!(names.len(), g.len(), "names are unique");
        let radii: Vec<f64> = g
            .iter()
            .filter_map(|m| if let Mechanism::Door { radius_m, .. } = m { Some(*radius_m) } else { None })
            .collect();
        assert_eq!((radii.iter().cloned().fold(f64::MAX, f64::min), radii.iter().cloned().fold(0.0, f64::max)), (0.25, 0.5));
        for m in &g {
            if let Mechanism::Drawer { azimuth_deg, slope_deg, .. } = m {
                let a = Mechanism::drawer_axis(*azimuth_deg, *slope_deg);
                let norm = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
                assert!((norm - 1.0).abs() < 1e-12);
                // The angle from −x is the azimuth (horizontal) or the slope (vertical).
                let off = (-a[0]).acos().to_degrees();
                assert!((off - azimuth_deg.abs().max(slope_deg.abs())).abs() < 1e-9, "{m:?}: {off}");
                assert!((a[2].asin().to_degrees() - slope_deg).abs() < 1e-9);
            }
        }
    }

    /// The mirrored start is the mirror image of GRID_Q0 by forward kinematics: the tool at
    /// (x, −y, z), pointing the same way, its y axis vertical (turned over).
    #[test]
    fn a_right_hinged_door_starts_from_the_mirror_image() {
        use strata_core::kinematics::pose;
        use strata_core::RobotModel;
        use strata_robots::{KUKA_LWR4_TOOL, KUKA_LWR4_URDF};
        let model = RobotModel::from_urdf_str(KUKA_LWR4_URDF, None, Some(KUKA_LWR4_TOOL)).unwrap();
        let right = Mechanism::Door { radius_m: 0.5, hinge: "right", spring_nm_per_rad: 1.0, mass_kg: 2.0 };
        let left = Mechanism::Door { radius_m: 0.5, hinge: "left", spring_nm_per_rad: 1.0, mass_kg: 2.0 };
        assert_eq!(left.start(), GRID_Q0);
        assert_eq!(Mechanism::Drawer { azimuth_deg: 30.0, slope_deg: 0.0, friction_n: 1.0 }.start(), GRID_Q0);
        let (a, b) = (pose(&model, &GRID_Q0, model.tip), pose(&model, &right.start(), model.tip));
        let (pa, pb) = (a.translation.vector, b.translation.vector);
        assert!((pa.x - pb.x).abs() < 1e-9 && (pa.y + pb.y).abs() < 1e-9 && (pa.z - pb.z).abs() < 1e-9, "{pa} vs {pb}");
        assert!((pa - nalgebra::Vector3::new(0.85, 0.0, 0.35)).norm() < 5e-3, "GRID_Q0's tool at {pa}");
        let axis = |p: &nalgebra::Isometry3<f64>, i: usize| p.rotation.to_rotation_matrix().matrix().column(i).into_owned();
        assert!((axis(&a, 2) - axis(&b, 2)).norm() < 1e-9, "the tool points the same way");
        assert!((axis(&a, 1).z - 1.0).abs() < 1e-6 && (axis(&b, 1).z + 1.0).abs() < 1e-6, "tool y vertical, turned over");
        let q0 = right.point().1.into_iter().find(|s| s.starts_with("hardware.q0=")).unwrap();
        assert!(q0.ends_with("-1.5708]"), "{q0}");
    }

    #[test]
    fn a_point_passes_only_when_it_opened_gently() {
        let ok = serde_json::json!({ "opening_goal_reached_s": 12.0, "internal_force_rms_n": 2.0, "grasp_force_max_n": 20.0 });
        assert!(verdict(&ok).1);
        for (key, value) in [
            ("opening_goal_reached_s", serde_json::Value::Null),
            ("internal_force_rms_n", serde_json::json!(5.1)),
            ("grasp_force_max_n", serde_json::json!(30.5)),
        ] {
            let mut m = ok.clone();
            m[key] = value;
            assert!(!verdict(&m).1, "{key}");
        }
    }
}
