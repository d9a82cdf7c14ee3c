//! The ROS 2 face (`strata ros2`, docs/ROS2.md) seen by independent clients, and the ROS 2
//! channels of the recording.
//!
//! - A live realtime set with `--ros2`: zenoh-ros2-sdk 0.1.8 (a Python ROS 2 client on zenoh
//!   that builds keys, tokens and type hashes the rmw_zenoh way) subscribes to every topic,
//!   `/robot_description` through its transient-local query; its discovery lists the node
//!   and the publishers; rosbags 0.11.9 decodes every raw payload with its own ROS 2 Jazzy
//!   definitions; the values equal the State's (decoded with the project's Python codec in
//!   the same client) and the transforms strata-core's forward kinematics computed here.
//! - The recording: `/robot_description`, `/tf` and `/joint_states` decoded by rosbags from
//!   the file's own ros2msg schemas (tests/tools/read_recording_ros2.py), every transform
//!   checked against forward kinematics at the recorded q.
//!
//! Needs the venv's Python with tests/tools/requirements.txt and the messages of
//! schemas/ros2/ installed for the SDK (tests/run_all.sh does both); fails, rather than
//! skips, without them.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};
use strata_core::kinematics::{forward_kinematics, frame_pose};
use strata_core::RobotModel;

mod common;

use common::{repo, start_run, wait_or_kill};

const URDF: &str = include_str!("../deploy/robots/kuka_lwr4.urdf");

fn dir(test: &str) -> PathBuf {
    common::test_dir("ros2", test)
}

fn python() -> PathBuf {
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    if venv.exists() {
        venv
    } else {
        PathBuf::from("python3")
    }
}

fn stderr_of(dir: &Path) -> String {
    std::fs::read_to_string(dir.join("run.err")).unwrap_or_default()
}

fn model() -> RobotModel {
    RobotModel::from_urdf_str(URDF, Some("lwr_base_link"), Some("lwr_tool_link")).unwrap()
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

fn iso(t: &Value) -> Isometry3<f64> {
    let p = floats(&t["translation"]);
    let r = floats(&t["rotation"]);
    Isometry3::from_parts(Translation3::new(p[0], p[1], p[2]), UnitQuaternion::from_quaternion(Quaternion::new(r[3], r[0], r[1], r[2])))
}

/// Every base → link transform of one TFMessage (plain form: the list of its transforms)
/// against forward kinematics at `q`; the `world` → base transform against the identity
/// base pose of the shipped sets.
fn check_transforms(tf: &Value, q: &[f64]) {
    let m = model();
    let placements = forward_kinematics(&m, q);
    let transforms = tf.as_array().unwrap();
    assert_eq!(transforms.len(), m.frames.len(), "world → base plus one per other link");
    assert_eq!(transforms[0]["frame_id"], "world");
    assert_eq!(transforms[0]["child_frame_id"], "lwr_base_link");
    assert!(iso(&transforms[0]).translation.vector.norm() < 1e-12);
    for t in &transforms[1..] {
        assert_eq!(t["frame_id"], "lwr_base_link");
        let child = t["child_frame_id"].as_str().unwrap();
        let id = m.frame_id(child).unwrap_or_else(|| panic!("{child} is not a link of the URDF"));
        let fk = frame_pose(&m, &placements, id);
        let got = iso(t);
        assert!((got.translation.vector - fk.translation.vector).norm() < 1e-9, "{child}: {} vs {}", got.translation.vector, fk.translation.vector);
        assert!(got.rotation.angle_to(&fk.rotation) < 1e-9, "{child}");
    }
}

fn wait_for(what: &str, timeout: Duration, mut f: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !f() {
        assert!(t0.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn a_live_set_is_seen_by_a_ros2_client_with_its_values() {
    let d = dir("live");
    let out = d.join("out");
    let mut run =
        start_run(&d, &[&repo("deploy/surface_tracking.toml"), "--ros2", "--duration", "12", "--no-plots", "--record", "off", "--out", out.to_str().unwrap()]);
    let ros2_log = out.join("logs/ros2.log");
    wait_for("the ROS 2 face", Duration::from_secs(90), || std::fs::read_to_string(&ros2_log).is_ok_and(|t| t.contains("publishing")));
    let endpoint = std::fs::read_to_string(out.join("endpoint")).unwrap();
    let report = d.join("listen.json");
    let o = Command::new(python())
        .arg(repo("tests/tools/ros2_listen.py"))
        .args(["--endpoint", endpoint.trim(), "--robot", "lwr", "--seconds", "3", "--out", report.to_str().unwrap()])
        .output()
        .expect("python");
    assert!(o.status.success(), "ros2_listen.py: {}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    let status = wait_or_kill(&mut run, Duration::from_secs(60)).expect("strata run did not finish");
    assert_eq!(status.code(), Some(0), "{}", stderr_of(&d));
    let log = std::fs::read_to_string(&ros2_log).unwrap();
    assert!(log.contains("stopped; published"), "{log}");

    // Every topic through the SDK, the URDF through its transient-local query.
    let topics = &r["topics"];
    for (topic, at_least) in [("/joint_states", 100), ("/tf", 100), ("/wrench", 100), ("/diagnostics", 10)] {
        let n = topics[topic]["count"].as_u64().unwrap();
        assert!(n >= at_least, "{topic}: {n} messages in 3 s");
        assert_eq!(topics[topic]["convert_errors"], 0, "{topic}");
    }
    assert_eq!(topics["/robot_description"]["count"], 1);
    assert_eq!(topics["/robot_description"]["messages"][0]["data"], URDF);

    // Raw: the keys, attachments and payloads as rmw_zenoh writes them, decoded by rosbags.
    let raw = &r["raw"];
    for (topic, ty, hash) in [
        ("joint_states", "sensor_msgs::msg::dds_::JointState_", "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"),
        ("tf", "tf2_msgs::msg::dds_::TFMessage_", "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"),
        ("wrench", "geometry_msgs::msg::dds_::WrenchStamped_", "RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77"),
        ("diagnostics", "diagnostic_msgs::msg::dds_::DiagnosticArray_", "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e"),
    ] {
        let t = &raw[format!("/{topic}")];
        let n = t["count"].as_u64().unwrap();
        assert!(n > 0, "/{topic}: nothing raw");
        assert_eq!(t["keys"], serde_json::json!([format!("0/{topic}/{ty}/{hash}")]), "/{topic}");
        assert_eq!(t["decoded"].as_u64(), Some(n), "/{topic}: {}", t["first_decode_error"]);
        assert_eq!(t["attachment_valid"].as_u64(), Some(n), "/{topic}: {}", t["first_bad_attachment"]);
        assert_eq!(t["seq_violations"], 0, "/{topic}");
        assert!(t["hash_matches_jazzy"].as_object().unwrap().values().all(|v| v == true), "/{topic}");
        assert_eq!(t["publishers"].as_object().unwrap().len(), 1, "/{topic}: one GID");
    }

    // Discovery: the node and its five publishers, with their types and hashes.
    let disc = &r["discovery"];
    assert!(
        disc["liveliness_nodes"]
            .as_array()
            .unwrap()
            .iter()
            .any(|n| n["name"] == "strata" && n["namespace"] == "/"),
        "{disc}"
    );
    let pubs: Vec<&Value> = disc["sdk"]["publishers"].as_array().unwrap().iter().filter(|p| p["node"] == "strata").collect();
    let mut names: Vec<&str> = pubs.iter().map(|p| p["topic"].as_str().unwrap()).collect();
    names.sort();
    assert_eq!(names, ["/diagnostics", "/joint_states", "/robot_description", "/tf", "/wrench"], "{disc}");
    // The QoS as rmw_zenoh reads it (an empty depth would be its default, 42), in the raw
    // tokens: reliable, volatile, depth 10; transient local depth 1; tf depth 100.
    let tokens: Vec<&str> = disc["liveliness_keys"].as_array().unwrap().iter().map(|k| k.as_str().unwrap()).collect();
    for (topic, qos) in [
        ("%joint_states", "::,10:,:,:,,"),
        ("%robot_description", ":1:,1:,:,:,,"),
        ("%tf", "::,100:,:,:,,"),
        ("%wrench", "::,10:,:,:,,"),
        ("%diagnostics", "::,10:,:,:,,"),
    ] {
        assert!(
            tokens
                .iter()
                .any(|t| t.contains("/MP/%/%/strata/") && t.contains(&format!("/{topic}/")) && t.ends_with(&format!("/{qos}"))),
            "{topic} {qos} in {tokens:?}"
        );
    }
    assert!(
        pubs.iter()
            .any(|p| p["topic"] == "/robot_description" && p["qos"].as_str().unwrap().starts_with(":1:")),
        "transient local in the SDK's view"
    );

    // Values: each JointState, transform and wrench equals the State with the same stamp.
    let states: Vec<&Value> = r["strata_states"]["messages"].as_array().unwrap().iter().collect();
    let by_stamp = |stamp: u64| states.iter().find(|s| s["sent_ns"].as_u64() == Some(stamp)).copied();
    let mut matched = 0;
    for js in topics["/joint_states"]["messages"].as_array().unwrap() {
        let Some(s) = by_stamp(js["stamp_ns"].as_u64().unwrap()) else { continue };
        matched += 1;
        assert_eq!(js["name"], serde_json::json!((1..=7).map(|i| format!("lwr_joint_{i}")).collect::<Vec<_>>()));
        assert_eq!(floats(&js["position"]), floats(&s["q"]));
        assert_eq!(floats(&js["velocity"]), floats(&s["qdot"]));
        assert_eq!(floats(&js["effort"]), floats(&s["tau_measured"]));
    }
    assert!(matched >= 50, "only {matched} JointStates matched a State by stamp");
    let mut tf_matched = 0;
    for tf in topics["/tf"]["messages"].as_array().unwrap().iter().take(200) {
        let stamp = tf[0]["stamp_ns"].as_u64().unwrap();
        let Some(s) = by_stamp(stamp) else { continue };
        tf_matched += 1;
        check_transforms(tf, &floats(&s["q"]));
    }
    assert!(tf_matched >= 50, "only {tf_matched} TFMessages matched a State");
    let mut w_matched = 0;
    for w in topics["/wrench"]["messages"].as_array().unwrap() {
        let Some(s) = by_stamp(w["stamp_ns"].as_u64().unwrap()) else { continue };
        w_matched += 1;
        assert_eq!(w["frame_id"], "lwr_tool_link");
        let o = floats(&s["tool_pose"]["orientation"]);
        let r = UnitQuaternion::from_quaternion(Quaternion::new(o[3], o[0], o[1], o[2]));
        let wr = floats(&s["wrench"]);
        let f = r.inverse() * Vector3::new(wr[0], wr[1], wr[2]);
        let got = floats(&w["force"]);
        assert!((Vector3::new(got[0], got[1], got[2]) - f).norm() < 1e-9, "{got:?} vs {f}");
        let m = r.inverse() * Vector3::new(wr[3], wr[4], wr[5]);
        let got = floats(&w["torque"]);
        assert!((Vector3::new(got[0], got[1], got[2]) - m).norm() < 1e-9, "{got:?} vs {m}");
    }
    assert!(w_matched >= 50);
    // Contact: the tool presses the surface, so the wrench is not zero.
    let last = topics["/wrench"]["messages"].as_array().unwrap().last().unwrap();
    assert!(floats(&last["force"]).iter().map(|x| x * x).sum::<f64>().sqrt() > 1.0, "{last}");

    // Diagnostics: the combiner and each of the set's tasks.
    let diag = topics["/diagnostics"]["messages"].as_array().unwrap().last().unwrap();
    let names: Vec<&str> = diag["statuses"].as_array().unwrap().iter().map(|s| s["name"].as_str().unwrap()).collect();
    assert!(names.contains(&"strata: combiner"), "{names:?}");
    assert_eq!(names.iter().filter(|n| n.starts_with("strata: task ")).count(), 3, "{names:?}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn the_recording_carries_the_urdf_and_every_link_transform() {
    let d = dir("record");
    let out = d.join("out");
    let mut run = start_run(&d, &[&repo("deploy/surface_tracking.toml"), "--lockstep", "--duration", "1.5", "--no-plots", "--out", out.to_str().unwrap()]);
    let status = wait_or_kill(&mut run, Duration::from_secs(120)).expect("strata run did not finish");
    assert_eq!(status.code(), Some(0), "{}", stderr_of(&d));
    let o = Command::new(python())
        .arg(repo("tests/tools/read_recording_ros2.py"))
        .arg(out.join("recording.mcap"))
        .output()
        .expect("python");
    assert!(o.status.success(), "read_recording_ros2.py: {}", String::from_utf8_lossy(&o.stderr));
    let r: Value = serde_json::from_slice(&o.stdout).unwrap();
    let ros2 = &r["ros2"];
    assert_eq!(ros2["/robot_description"]["schema"], "std_msgs/msg/String");
    assert_eq!(ros2["/robot_description"]["count"], 1);
    assert_eq!(ros2["/robot_description"]["messages"][0]["data"], URDF);
    for topic in ["/tf", "/joint_states", "/robot_description"] {
        assert_eq!(ros2[topic]["hash_matches_jazzy"], true, "{topic}: the file's schema hashes to {}", ros2[topic]["hash"]);
    }
    // 100 Hz of simulated time: 1.5 s gives about 150 (the Model is asked for after the
    // first State, and the set runs a little past its end before it is stopped).
    let n = ros2["/tf"]["count"].as_u64().unwrap();
    assert!((120..=200).contains(&n), "{n} transforms for 1.5 s");
    assert_eq!(ros2["/joint_states"]["count"].as_u64(), Some(n));
    // The arm for Foxglove's 3D panel without a URDF layer: one entity per link, in the
    // link's frame and following it.
    let robot = &r["foxglove"]["/robot"];
    assert_eq!(robot["count"], 1, "{robot}");
    let entities = robot["first"]["entities"].as_array().unwrap();
    assert_eq!(entities.len(), model().frames.len(), "one per link");
    for e in entities {
        let link = e["frame_id"].as_str().unwrap();
        assert_eq!(e["id"], format!("robot/{link}"));
        assert!(model().frame_id(link).is_some(), "{link}");
        assert_eq!(e["frame_locked"], true);
    }
    let joints = ros2["/joint_states"]["messages"].as_array().unwrap();
    for (k, tf) in ros2["/tf"]["messages"].as_array().unwrap().iter().enumerate() {
        let js = &joints[k];
        assert_eq!(js["stamp_ns"], tf[0]["stamp_ns"]);
        check_transforms(tf, &floats(&js["position"]));
    }
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn bad_ros2_settings_are_refused_before_anything_starts() {
    let d = dir("bad");
    let base = std::fs::read_to_string(repo("deploy/surface_tracking.toml")).unwrap();
    for (section, needle) in [
        ("[ros2]\ndomain_id = 300\n", "ros2.domain_id: 300: ROS 2 domain ids are 0–232"),
        ("[ros2]\nnode = \"9arm\"\n", "ros2.node: '9arm': not a ROS 2 node"),
        ("[ros2]\nrate_hz = 0\n", "ros2.rate_hz: 0: must be in (0, 1000] Hz"),
        ("[ros2]\nqos = \"fast\"\n", "unknown field `qos`"),
    ] {
        let file = d.join("set.toml");
        std::fs::write(&file, format!("{base}\n{section}")).unwrap();
        // The base's lines, the blank line, `[ros2]`: the key is on the line after.
        let key_line = base.lines().count() + 3;
        let o = Command::new(env!("CARGO_BIN_EXE_strata"))
            .args(["run", file.to_str().unwrap(), "--out", d.join("o").to_str().unwrap()])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains(needle), "{err}");
        assert!(err.contains(&format!("set.toml:{key_line}: ")), "{err}");
    }
    let o = Command::new(env!("CARGO_BIN_EXE_strata"))
        .args(["run", &repo("deploy/surface_tracking.toml"), "--ros2", "--secure", "--out", d.join("o").to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--ros2: the ROS 2 face in a secure set"), "{}", String::from_utf8_lossy(&o.stderr));
    // In a file, the refusal names its line; with --lockstep too.
    let file = d.join("lockstep.toml");
    std::fs::write(&file, format!("{base}\n[ros2]\ndomain_id = 1\n")).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_strata"))
        .args(["run", file.to_str().unwrap(), "--lockstep", "--out", d.join("o").to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains(&format!("lockstep.toml:{}: ros2: the ROS 2 face with --lockstep", base.lines().count() + 2)), "{err}");
    let o = Command::new(env!("CARGO_BIN_EXE_strata")).args(["ros2", "--namespace", "lab"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--namespace 'lab': not a ROS 2 namespace"), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!d.join("o").join("metrics.json").exists());
    let _ = std::fs::remove_dir_all(&d);
}

/// A broken or hostile peer on the State key (bytes that are no State, a State of another
/// robot's size) costs the face a log line per kind, nothing else: it goes on publishing
/// the good States, every JointState it puts has the robot's 7 joints, and it stops
/// cleanly. The Model is served by the test, so that every State the face sees is the
/// test's (it keeps only the newest, and a hardware at 500 Hz would hide the bad ones).
#[test]
fn bad_states_are_skipped_and_the_face_goes_on() {
    use strata_ros2::cdr::CdrReader;
    use strata_schemas::{Matrix, Model, Pose, State};
    use zenoh::Wait;

    let mut set = common::Set::start("ros2-hostile");
    let bus = set.client();
    let model = Model {
        robot: "lwr".into(),
        urdf: URDF.into(),
        base_link: "lwr_base_link".into(),
        tool_link: "lwr_tool_link".into(),
        joint_names: (1..=7).map(|i| format!("lwr_joint_{i}")).collect(),
        base_pose: Pose::IDENTITY,
        stiffness: vec![1000.0; 7],
        damping: vec![10.0; 7],
        rate_hz: 500.0,
    };
    let _served = bus.serve::<Model, _>(&bus.keys().model(), move || model.clone()).unwrap();
    let face = set.spawn("ros2", "ros2", &[]);
    wait_for("the ROS 2 face", Duration::from_secs(30), || set.procs[face].log_text().contains("publishing"));
    let positions = std::sync::Arc::new(std::sync::Mutex::new(Vec::<usize>::new()));
    let seen = positions.clone();
    let _sub = bus
        .session()
        .declare_subscriber("0/joint_states/**")
        .callback(move |s| {
            let bytes = s.payload().to_bytes();
            let mut r = CdrReader::new(&bytes).expect("a CDR payload");
            let (_sec, _ns, _frame) = (r.i32().unwrap(), r.u32().unwrap(), r.string().unwrap());
            let _names = r.string_sequence().unwrap();
            seen.lock().unwrap().push(r.f64_sequence().unwrap().len());
        })
        .wait()
        .unwrap();
    let states = bus.publisher::<State>(&bus.keys().state()).unwrap();
    let state = |seq: u64, n: usize| State {
        seq,
        time: seq as f64 * 0.002,
        command_seq: State::NO_COMMAND,
        q: vec![0.1; n],
        qdot: vec![0.0; n],
        q_v: vec![0.1; n],
        tau_measured: vec![0.0; n],
        wrench: [0.0; 6],
        tool_pose: Pose::IDENTITY,
        tool_pose_virtual: Pose::IDENTITY,
        jacobian: Matrix { rows: 0, cols: 0, data: vec![] },
        jacobian_virtual: Matrix { rows: 0, cols: 0, data: vec![] },
        flags: 0,
        sent_ns: 0,
    };
    // Each 25 ms apart: more than the face's 10 ms period, so that it sees every one.
    let pause = || std::thread::sleep(Duration::from_millis(25));
    let good = 20;
    for i in 0..good {
        states.put_raw(vec![0xde, 0xad, 0xbe, 0xef]).unwrap();
        pause();
        states.put(&state(1000 + i, 3)).unwrap();
        pause();
        states.put(&state(i + 1, 7)).unwrap();
        pause();
    }
    std::thread::sleep(Duration::from_millis(300));
    assert!(set.procs[face].running(), "the face died: {}", set.procs[face].log_text());
    let got = positions.lock().unwrap().clone();
    assert!(got.iter().all(|&n| n == 7), "a JointState of another size: {got:?}");
    // Every good State, give or take one the face's period let the next overtake.
    assert!(got.len() as u64 >= good - 2, "only {} JointStates for {good} good States", got.len());
    let code = set.procs[face].terminate(Duration::from_secs(10));
    let log = set.procs[face].log_text();
    assert_eq!(code, Some(0), "{log}");
    assert_eq!(log.matches("does not decode").count(), 1, "said once: {log}");
    assert_eq!(log.matches("joint positions for a 7-joint robot").count(), 1, "said once: {log}");
    let skipped: u64 = log
        .split(" puts failed, ")
        .nth(1)
        .and_then(|t| t.split(' ').next())
        .and_then(|n| n.parse().ok())
        .expect("the stop line counts them");
    assert!(skipped >= good - 2, "{skipped} malformed States skipped: {log}");
}
