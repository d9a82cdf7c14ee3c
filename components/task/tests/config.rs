//! The task config files: the deploy examples parse to the paper's specs, bad files name
//! file, line and key.

use nalgebra::{DMatrix, DVector};
use std::path::PathBuf;
use strata_core::{paper, DesiredIn, Feedback, Gain, RobotModel, Subspace, TaskKind, TaskSpec, Trajectory};
use strata_robots::{KUKA_LWR4_TOOL, KUKA_LWR4_URDF};
use strata_task::config::{read, RawConfig};

fn model() -> RobotModel {
    RobotModel::from_urdf_str(KUKA_LWR4_URDF, None, Some(KUKA_LWR4_TOOL)).unwrap()
}

fn deploy(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../deploy/tasks").join(name)
}

fn gain_matrix(g: &Gain, m: usize) -> DMatrix<f64> {
    match g {
        Gain::Scalar(k) => DMatrix::identity(m, m) * *k,
        Gain::Diagonal(d) => DMatrix::from_diagonal(d),
        Gain::Full(f) => f.clone(),
    }
}

/// Equal specs, the gain compared as the matrix Λ it stands for (0.6 and 0.6 I₇ are the
/// same gain).
fn assert_same(a: &TaskSpec, b: &TaskSpec) {
    let m = a.subspace.rows();
    assert_eq!(gain_matrix(&a.gain, m), gain_matrix(&b.gain, m), "gain");
    let mut a = a.clone();
    a.gain = b.gain.clone();
    assert_eq!(&a, b);
}

#[test]
fn table2_files_parse_to_the_reference_stack() {
    let model = model();
    let reference = paper::table2_surface_tracking(&model, 0.05, 0.1);
    let files = ["table2_wrench.toml", "table2_circle.toml", "table2_joints.toml"];
    for (file, expected) in files.iter().zip(&reference) {
        let config = read(&deploy(file)).unwrap().resolve(&model, Some(KUKA_LWR4_TOOL), None).unwrap();
        assert_same(&config.spec, expected);
        assert!(config.from_constraint.is_none());
    }
}

#[test]
fn table6_files_parse() {
    let model = model();
    let weak = read(&deploy("table6_weak_joint.toml")).unwrap().resolve(&model, None, None).unwrap();
    assert_eq!(weak.id, "weak_joint");
    assert_eq!(
        weak.spec,
        TaskSpec {
            priority: 2,
            kind: TaskKind::JointTorque { feedback: Feedback::Model },
            subspace: Subspace::axes(7, &[5]),
            gain: Gain::Scalar(1.0),
            desired: Trajectory::constant(DVector::from_element(1, 0.0)),
            desired_in: DesiredIn::Subspace,
            feedforward: false,
        }
    );
    let door = read(&deploy("table6_door_force.toml")).unwrap().resolve(&model, None, Some("door2")).unwrap();
    assert_eq!(door.id, "door2");
    let from = door.from_constraint.unwrap();
    assert_eq!((from.estimator.as_str(), from.magnitude), ("door", 10.0));
    assert_eq!(from.desired([0.0, 1.0, 0.0], from.magnitude).as_slice(), &[0.0, 10.0, 0.0, 0.0, 0.0, 0.0]);
    assert_eq!(from.pull, None, "Table VI's task pulls a constant 10 N");
    assert_eq!(door.spec.subspace, Subspace::axes(6, &[0, 1, 2]));
    assert!(matches!(door.spec.kind, TaskKind::Wrench { .. }));
}

#[test]
fn a_governed_pull_takes_its_settings_and_defaults() {
    let model = model();
    let file = |fc: &str| format!("id = \"pull\"\npriority = 1\ntype = \"wrench\"\ngain = 10\nfrom_constraint = {fc}\n[subspace]\naxes = [0, 1, 2]\n");
    let resolve = |fc: &str| {
        RawConfig::parse("x.toml", &file(fc))
            .unwrap()
            .resolve(&model, None, None)
            .unwrap()
            .from_constraint
            .unwrap()
    };
    let g = resolve(r#"{ estimator = "door", magnitude = 25.0, speed_m_per_s = 0.03 }"#);
    assert_eq!(
        g.pull,
        Some(strata_task::pull::PullSettings { max_n: 25.0, speed_m_per_s: 0.03, holding_n: 2.0, rate_n_per_s: 10.0 }),
        "defaults: holding 2 N, 10 N/s"
    );
    let g = resolve(r#"{ estimator = "door", magnitude = 20, speed_m_per_s = 0.05, holding_n = 1, rate_n_per_s = 4 }"#);
    assert_eq!(g.pull, Some(strata_task::pull::PullSettings { max_n: 20.0, speed_m_per_s: 0.05, holding_n: 1.0, rate_n_per_s: 4.0 }));
    for (fc, message) in [
        (r#"{ estimator = "door", magnitude = 25.0, speed_m_per_s = 0.0 }"#, "x.toml:5: from_constraint.speed_m_per_s: 0 is not a positive speed (m/s)"),
        (
            r#"{ estimator = "door", magnitude = 25.0, speed_m_per_s = 0.03, holding_n = 30 }"#,
            "x.toml:5: from_constraint.holding_n: 30 N is not in [0, magnitude = 25 N)",
        ),
        (
            r#"{ estimator = "door", magnitude = 25.0, speed_m_per_s = 0.03, rate_n_per_s = -1 }"#,
            "x.toml:5: from_constraint.rate_n_per_s: -1 is not a positive rate (N/s)",
        ),
        (r#"{ estimator = "door", magnitude = 25.0, holding_n = 3 }"#, "x.toml:5: from_constraint.holding_n: only with speed_m_per_s (a governed pull)"),
        (r#"{ estimator = "door", magnitude = 25.0, speed_m_per_s = "fast" }"#, "x.toml:5: from_constraint.speed_m_per_s: \"fast\" is not a finite number"),
    ] {
        assert_eq!(error_of(&file(fc)), message, "{fc}");
    }
}

fn error_of(text: &str) -> String {
    let model = model();
    match RawConfig::parse("x.toml", text) {
        Err(e) => e.to_string(),
        Ok(raw) => raw.resolve(&model, None, None).expect_err("should fail").to_string(),
    }
}

#[test]
fn bad_files_name_file_line_and_key() {
    let head = "id = \"t\"\npriority = 1\ntype = \"joint_position\"\n";
    assert_eq!(error_of(&format!("{head}gain = -1\n[desired]\nbase = 0.0\n")), "x.toml:4: gain: -1 is not a positive number");
    assert_eq!(error_of(&format!("{head}gain = [1, 2]\n[desired]\nbase = 0.0\n")), "x.toml:4: gain: has 2 entries, the task 7 rows");
    assert_eq!(
        error_of(&format!("{head}gain = [[1, 0], [0, -1]]\n[subspace]\naxes = [0, 1]\n[desired]\nbase = 0.0\n")),
        "x.toml:4: gain: gain is not positive definite (smallest eigenvalue of its symmetric part -1.000e0)"
    );
    assert_eq!(
        error_of("id = \"t\"\npriority = 0\ntype = \"pose\"\ngain = 1\n[desired]\nbase = \"initial\"\n"),
        "x.toml:2: priority: 0 is not a priority (1 is the highest)"
    );
    assert_eq!(
        error_of("id = \"t\"\npriority = 1\ntype = \"twist\"\n"),
        "x.toml:3: type: unknown task type 'twist' (expected \"pose\", \"joint_position\", \"wrench\" or \"joint_torque\")"
    );
    assert_eq!(error_of("id = \"t\"\npriority = 1\n"), "x.toml: type: missing (required)");
    let e = error_of(&format!("{head}gain = 1\ngian = 2\n"));
    assert!(e.starts_with("x.toml:5: ") && e.contains("gian"), "{e}");
    let e = error_of("id = \"t\"\npriority = 1\ntype = \"pose\"\ngain = 1\n[desired\n");
    assert!(e.starts_with("x.toml:5: "), "{e}");
    assert_eq!(
        error_of("id = \"t\"\npriority = 1\ntype = \"pose\"\nframe = \"hand\"\ngain = 1\n[desired]\nbase = \"initial\"\n")
            .split(" (links")
            .next()
            .unwrap(),
        "x.toml:4: frame: the robot has no link 'hand' on its chain"
    );
    assert_eq!(
        error_of("id = \"t\"\npriority = 1\ntype = \"pose\"\ngain = 1\n[subspace]\naxes = [1, 6]\n[desired]\nbase = \"initial\"\n"),
        "x.toml:6: subspace.axes: axis 6 is outside the task space (0-based, 0 to 5)"
    );
    assert_eq!(
        error_of("id = \"t\"\npriority = 1\ntype = \"pose\"\ngain = 1\n[desired]\nbase = \"initial\"\nterms = [{ circle = { axes = [1, 1], radius = 0.1, frequency_hz = 1 } }]\n"),
        "x.toml:5: desired: term 0 (circle): both axes are 1; a planar motion needs two different axes"
    );
    assert_eq!(
        error_of("id = \"t\"\npriority = 1\ntype = \"wrench\"\ngain = 1\n[desired]\nbase = [1, 2]\nin = \"subspace\"\n"),
        "x.toml:6: desired.base: has 2 entries, the subspace 6"
    );
    assert_eq!(
        error_of("id = \"t\"\npriority = 1\ntype = \"pose\"\ngain = 1\nfrom_constraint = { estimator = \"door\", magnitude = 1 }\n"),
        "x.toml:5: from_constraint: only a wrench task can take σ_d from a constraint"
    );
    assert_eq!(
        error_of("id = \"t\"\npriority = 1\ntype = \"wrench\"\ngain = 1\nfeedback = \"damped\"\n[desired]\nbase = 0.0\n"),
        "x.toml:5: feedback: expected \"model\", \"model_damped\" or \"measured\", found \"damped\""
    );
    assert_eq!(
        error_of("id = \"a/b\"\npriority = 1\ntype = \"pose\"\ngain = 1\n[desired]\nbase = \"initial\"\n"),
        "x.toml:1: id: id 'a/b' contains '/', which key expressions reserve"
    );
    assert_eq!(
        error_of("id = \"t\"\npriority = 1\ntype = \"pose\"\ngain = 1\n[subspace]\nbasis = [[1, 1], [0, 0], [0, 0], [0, 0], [0, 0], [0, 1]]\n[desired]\nbase = \"initial\"\n"),
        "x.toml:5: subspace: the columns of S are not orthonormal (‖SᵀS − I‖ = 1.000e0)"
    );
}

#[test]
fn explicit_basis_and_matrix_gain_and_terms() {
    let model = model();
    let text = r#"
id = "wipe"
priority = 2
type = "pose"
gain = [[10, 0, 0, 0, 0], [0, 10, 0, 0, 0], [0, 0, 10, 0, 0], [0, 0, 0, 10, 0], [0, 0, 0, 0, 10]]
feedforward = true
[subspace]
basis = [[0, 0, 0, 0, 0], [1, 0, 0, 0, 0], [0, 1, 0, 0, 0], [0, 0, 1, 0, 0], [0, 0, 0, 1, 0], [0, 0, 0, 0, 1]]
tool_frame = true
[desired]
base = "initial"
terms = [{ wiping = { axes = [1, 2], radii = [0.1, 0.05], frequencies_hz = [0.2, 0.4] } },
         { ramp = { delta = [0, 0, 0.1, 0, 0, 0], duration_s = 2 } }]
"#;
    let c = RawConfig::parse("w.toml", text).unwrap().resolve(&model, None, None).unwrap();
    assert_eq!(c.spec.subspace.rows(), 5);
    assert!(c.spec.subspace.tool_frame && c.spec.feedforward);
    assert_eq!(c.spec.gain, Gain::Full(DMatrix::identity(5, 5) * 10.0));
    assert_eq!(c.spec.desired.terms.len(), 2);
}

#[test]
fn feedback_names_its_source() {
    let model = model();
    for (text, expected) in [
        ("", Feedback::Model),
        ("feedback = \"model\"\n", Feedback::Model),
        ("feedback = \"model_damped\"\n", Feedback::ModelDamped),
        ("feedback = \"measured\"\n", Feedback::Measured),
    ] {
        let file = format!("id = \"t\"\npriority = 1\ntype = \"joint_torque\"\ngain = 1\n{text}[desired]\nbase = 0.0\n");
        let config = RawConfig::parse("x.toml", &file).unwrap().resolve(&model, None, None).unwrap();
        assert_eq!(config.spec.kind, TaskKind::JointTorque { feedback: expected }, "{text}");
    }
}
