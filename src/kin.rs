//! `strata kin`: pose, Jacobian and gravity torques of a URDF chain as JSON
//! (docs/ARCHITECTURE.md §9).

use serde_json::json;
use std::path::PathBuf;
use strata_core::kinematics::{forward_kinematics, frame_pose, gravity_torques, jacobian, GRAVITY};
use strata_core::RobotModel;
use strata_robots::{KUKA_LWR4_TOOL, KUKA_LWR4_URDF};
use strata_runtime::Exit;

#[derive(clap::Args)]
pub struct Args {
    /// URDF file; the bundled KUKA LWR-IV (deploy/robots/kuka_lwr4.urdf) when omitted.
    #[arg(long)]
    urdf: Option<PathBuf>,
    /// Link whose pose and Jacobian to report; the bundled robot's tool link, or the deepest
    /// link of the URDF. The chain (q, gravity) stays the whole robot's.
    #[arg(long)]
    tip: Option<String>,
    /// Joint positions q1,..,qn in rad (m for prismatic joints), comma-separated.
    #[arg(long, allow_hyphen_values = true)]
    q: String,
}

pub fn run(args: Args) -> Result<String, Exit> {
    let (text, source, default_tip) = match &args.urdf {
        Some(path) => {
            let text = std::fs::read_to_string(path).map_err(|e| Exit::Input(format!("{}: {e}", path.display())))?;
            (text, path.display().to_string(), None)
        }
        None => (KUKA_LWR4_URDF.to_owned(), "bundled kuka_lwr4.urdf".to_owned(), Some(KUKA_LWR4_TOOL)),
    };
    let refuse = |e: strata_core::model::ModelError| Exit::Input(format!("{source}: {e}"));
    // The robot's whole chain (to its tool link, or the URDF's deepest link), so that q,
    // the Jacobian's columns and the gravity torques are the robot's; `--tip` only picks
    // the frame on it. A tip off that chain (another branch) makes the chain end there.
    let (model, frame) = match (RobotModel::from_urdf_str(&text, None, default_tip), args.tip.as_deref()) {
        (Ok(model), None) => {
            let frame = model.tip;
            (model, frame)
        }
        (Err(e), None) => return Err(refuse(e)),
        (Ok(model), Some(tip)) if model.frame_id(tip).is_some() => {
            let frame = model.frame_id(tip).expect("checked");
            (model, frame)
        }
        (_, Some(tip)) => {
            let model = RobotModel::from_urdf_str(&text, None, Some(tip)).map_err(refuse)?;
            let frame = model.tip;
            (model, frame)
        }
    };
    let q = parse_q(&args.q, model.dof())?;
    let placements = forward_kinematics(&model, &q);
    let pose = frame_pose(&model, &placements, frame).to_homogeneous();
    let jac = jacobian(&model, &placements, frame);
    let gravity = gravity_torques(&model, &placements, &GRAVITY);
    let rows = |m: &nalgebra::DMatrix<f64>| -> Vec<Vec<f64>> { m.row_iter().map(|r| r.iter().copied().collect()).collect() };
    let pose_rows: Vec<Vec<f64>> = (0..4).map(|r| (0..4).map(|c| pose[(r, c)]).collect()).collect();
    let out = json!({
        "joint_names": model.joint_names(),
        "pose": pose_rows,
        "jacobian": rows(&jac),
        "gravity": gravity.iter().copied().collect::<Vec<f64>>(),
    });
    Ok(out.to_string())
}

fn parse_q(text: &str, n: usize) -> Result<Vec<f64>, Exit> {
    let q: Vec<f64> = text
        .split(',')
        .enumerate()
        .map(|(i, s)| {
            let v: f64 = s
                .trim()
                .parse()
                .map_err(|_| Exit::Input(format!("--q: entry {} ('{}') is not a number", i + 1, s.trim())))?;
            if v.is_finite() {
                Ok(v)
            } else {
                Err(Exit::Input(format!("--q: entry {} is {v}, not a finite number", i + 1)))
            }
        })
        .collect::<Result<_, _>>()?;
    if q.len() != n {
        return Err(Exit::Input(format!("--q has {} entries, the chain has {n} joints", q.len())));
    }
    Ok(q)
}
