//! Prints the Table II stack (surface tracking) at one LWR configuration as the input of
//! `strata solve`: `cargo run -p strata-core --example table2_stack > stack.json`.

use strata_core::paper::table2_surface_tracking;
use strata_core::{RobotModel, RobotState};
use strata_robots::{KUKA_LWR4_TOOL, KUKA_LWR4_URDF};

fn main() {
    let model = RobotModel::from_urdf_str(KUKA_LWR4_URDF, None, Some(KUKA_LWR4_TOOL)).expect("bundled URDF");
    // The arm pressing on a surface in front of it: q_v 0.02 rad beyond q in joints 2 and 4.
    let q = [0.1, 0.8, -0.1, -1.3, 0.1, 0.9, 0.0];
    let q_v = [0.1, 0.82, -0.1, -1.28, 0.1, 0.9, 0.0];
    let qdot = [0.0; 7];
    let stiffness = [400.0; 7];
    let state = RobotState { q: &q, qdot: &qdot, q_v: &q_v, stiffness: &stiffness, damping: &[], measured_wrench: None, measured_torque: None };
    let ids = ["wrench_x", "circle_yz", "joints_home"];
    let tasks: Vec<String> = table2_surface_tracking(&model, 0.1, 0.1)
        .iter()
        .zip(ids)
        .map(|(spec, id)| {
            let initial = spec.current_value(&model, &state);
            let out = spec.evaluate(&model, &state, 1.0, &initial);
            let rows: Vec<String> = out.a.row_iter().map(|r| format!("[{}]", join(r.iter()))).collect();
            format!("    {{\"id\": \"{id}\", \"priority\": {}, \"A\": [{}], \"lambda\": [{}]}}", spec.priority, rows.join(", "), join(out.lambda.iter()))
        })
        .collect();
    println!("{{\n  \"n\": 7,\n  \"method\": \"eq26\",\n  \"locked_joints\": [],\n  \"damping\": 0.0,\n  \"tasks\": [\n{}\n  ]\n}}", tasks.join(",\n"));
}

fn join<'a>(values: impl Iterator<Item = &'a f64>) -> String {
    values.map(|v| format!("{v:?}")).collect::<Vec<_>>().join(", ")
}
