//! `strata ros2`: the ROS 2 face of a running set (docs/ROS2.md).
//!
//! Startup: query the hardware's Model, declare the ROS 2 node and its publishers (each
//! with its liveliness token, as rmw_zenoh does), publish `/robot_description` once
//! (transient local: later subscribers get it from the publisher's cache), subscribe to
//! State and Status. Then, at `--rate-hz`, the newest State becomes `/joint_states`,
//! `/tf` and `/wrench`, and each new Status `/diagnostics`.
//!
//! Off the critical path by construction: its own process; the zenoh callbacks only store
//! the newest message (a slot, never a queue), all encoding and publishing happens on the
//! main thread; its publishers run at zenoh's Data priority, below the cycle's RealTime,
//! and drop rather than block. A slow or absent ROS 2 subscriber costs the cycle nothing.

use crate::frames::RobotFrames;
use crate::msgs::{DiagnosticArray, DiagnosticStatus, Header, RosMessage, StringMsg, Time, DIAGNOSTIC_OK, DIAGNOSTIC_WARN};
use crate::rmw::{attachment, gid, Node, Qos, Topic};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use strata_bus::ros2::RosPublisher;
use strata_bus::{AliveToken, Bus};
use strata_runtime::{stop_flag, BusArgs, Exit};
use strata_schemas::{State, Status};

/// Options of `strata ros2`.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub bus: BusArgs,
    /// ROS domain id (ROS_DOMAIN_ID of the ROS 2 nodes that should see the arm), 0–232.
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u32).range(0..=MAX_DOMAIN_ID as i64))]
    pub domain_id: u32,
    /// ROS 2 node name.
    #[arg(long, default_value = "strata")]
    pub node: String,
    /// ROS 2 namespace of the node and its topics but `/tf`, which stays absolute as tf2's
    /// (`/` = none).
    #[arg(long, default_value = "/")]
    pub namespace: String,
    /// Rate of `/joint_states`, `/tf` and `/wrench` (Hz); each carries the newest State.
    #[arg(long, default_value_t = 100.0)]
    pub rate_hz: f64,
    /// How long to wait for the hardware's Model (s).
    #[arg(long, default_value_t = 30.0, value_name = "S")]
    pub model_timeout: f64,
}

/// The largest ROS domain id (ROS 2's limit for DDS; rmw_zenoh keeps it).
pub const MAX_DOMAIN_ID: u32 = 232;

/// A topic name under `namespace` (ROS 2's resolution of a relative name).
pub fn qualified(namespace: &str, name: &str) -> String {
    let ns = namespace.trim_end_matches('/');
    format!("{ns}/{name}")
}

/// Checks a ROS 2 name part (node name or namespace): letters, digits, `_` and, in a
/// namespace, `/` separators; not starting with a digit.
pub fn check_name(what: &str, s: &str, namespace: bool) -> Result<(), String> {
    let ok_char = |c: char| c.is_ascii_alphanumeric() || c == '_' || namespace && c == '/';
    let bad = if namespace {
        !s.starts_with('/') || s.len() > 1 && s.ends_with('/') || s.contains("//")
    } else {
        s.is_empty() || s.starts_with(|c: char| c.is_ascii_digit())
    };
    if bad || !s.chars().all(ok_char) || s.split('/').any(|p| p.starts_with(|c: char| c.is_ascii_digit())) {
        return Err(format!(
            "'{s}': not a ROS 2 {what} (letters, digits and _, not starting with a digit{})",
            if namespace { "; absolute, `/`-separated" } else { "" }
        ));
    }
    Ok(())
}

/// The publishing rate must be in (0, 1000] Hz.
pub fn check_rate(rate_hz: f64) -> Result<(), String> {
    if rate_hz > 0.0 && rate_hz <= 1000.0 {
        Ok(())
    } else {
        Err(format!("{rate_hz}: must be in (0, 1000] Hz"))
    }
}

/// One publisher with its token, GID and sequence number.
struct Outlet {
    topic: Topic,
    publisher: RosPublisher,
    _token: AliveToken,
    gid: [u8; 16],
    sequence: i64,
    failed: u64,
}

impl Outlet {
    fn declare(bus: &Bus, node: &Node, entity: u32, topic: Topic) -> Result<Outlet, Exit> {
        let key = topic.key(node.domain);
        let depth = topic.qos.transient_local.then_some(topic.qos.depth as usize);
        let publisher = bus.ros_publisher(&key, depth)?;
        let token_key = node.publisher_token(entity, &topic);
        let token = bus.raw_token(&token_key)?;
        Ok(Outlet { gid: gid(&token_key), topic, publisher, _token: token, sequence: 0, failed: 0 })
    }

    fn put<M: RosMessage>(&mut self, message: &M) {
        debug_assert_eq!(M::TYPE, self.topic.type_name);
        self.sequence += 1;
        let a = attachment(self.sequence, strata_bus::unix_time_ns() as i64, &self.gid);
        if let Err(e) = self.publisher.put(message.to_cdr(), a) {
            self.failed += 1;
            if self.failed == 1 {
                eprintln!("strata ros2: cannot publish on {}: {e}", self.topic.name);
            }
        }
    }
}

/// The newest message of a kind, handed from a zenoh callback to the main thread.
struct Slot<M>(Mutex<Option<M>>);

impl<M> Slot<M> {
    fn new() -> Arc<Self> {
        Arc::new(Slot(Mutex::new(None)))
    }
    fn put(&self, m: M) {
        *self.0.lock().unwrap_or_else(|e| e.into_inner()) = Some(m);
    }
    fn take(&self) -> Option<M> {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).take()
    }
}

/// diagnostic_msgs/DiagnosticArray of a combiner Status: one entry for the combiner, one
/// per task (WARN when the task's contribution is older than the newest, or anything was
/// refused).
pub fn diagnostics(status: &Status, robot: &str, stamp: Time) -> DiagnosticArray {
    let kv = |k: &str, v: String| (k.to_owned(), v);
    let mut out = vec![DiagnosticStatus {
        level: if status.rejected_total > 0 { DIAGNOSTIC_WARN } else { DIAGNOSTIC_OK },
        name: "strata: combiner".into(),
        message: format!("{} tasks, {} cycles, {} deadline misses", status.tasks.len(), status.cycles, status.deadline_misses),
        hardware_id: robot.to_owned(),
        values: vec![
            kv("cycles", status.cycles.to_string()),
            kv("deadline_misses", status.deadline_misses.to_string()),
            kv("latency_us", format!("{:.1}", status.latency_ns as f64 / 1e3)),
            kv("compute_us", format!("{:.1}", status.compute_ns as f64 / 1e3)),
            kv("rejected_total", status.rejected_total.to_string()),
        ],
    }];
    for t in &status.tasks {
        out.push(DiagnosticStatus {
            level: if t.age_cycles > 0 { DIAGNOSTIC_WARN } else { DIAGNOSTIC_OK },
            name: format!("strata: task {}", t.task_id),
            message: format!("priority {}, error {:.4}", t.priority, t.error_norm),
            hardware_id: robot.to_owned(),
            values: vec![
                kv("priority", t.priority.to_string()),
                kv("rows", t.rows.to_string()),
                kv("projected_rank", t.projected_rank.to_string()),
                kv("age_cycles", t.age_cycles.to_string()),
                kv("residual", format!("{:e}", t.residual)),
                kv("error_norm", format!("{:e}", t.error_norm)),
            ],
        });
    }
    for r in &status.rejected {
        out.push(DiagnosticStatus {
            level: DIAGNOSTIC_WARN,
            name: format!("strata: refused from {}", r.task_id),
            message: format!("{} × {}", r.count, r.reason),
            hardware_id: robot.to_owned(),
            values: vec![kv("reason", r.reason.clone()), kv("count", r.count.to_string())],
        });
    }
    DiagnosticArray { header: Header { stamp, frame_id: String::new() }, status: out }
}

pub fn run(args: Args) -> Result<(), Exit> {
    check_name("node", &args.node, false).map_err(|e| Exit::Input(format!("--node {e}")))?;
    check_name("namespace", &args.namespace, true).map_err(|e| Exit::Input(format!("--namespace {e}")))?;
    check_rate(args.rate_hz).map_err(|e| Exit::Input(format!("--rate-hz {e}")))?;
    if args.bus.security.certs.is_some() {
        return Err(Exit::Input(
            "--certs: the ROS 2 face does not run in a secure set: its keys (<domain>/…, @ros2_lv/…) are outside the set's access control (docs/ROS2.md)"
                .into(),
        ));
    }
    let stop = stop_flag()?;
    // No certificate is presented (secure sets are refused above); the identity only names it.
    let bus = args.bus.open_as(&strata_security::Identity::Operator)?;
    let model = strata_runtime::wait_for_model_as(&bus, "strata ros2", args.model_timeout, &stop)?;
    let frames = RobotFrames::from_model(&model).map_err(|e| Exit::Failure(format!("the Model on {}: {e}", bus.keys().model())))?;
    let robot = args.bus.robot.clone();
    let node = Node { domain: args.domain_id, zid: bus.zid(), id: 0, namespace: args.namespace.clone(), name: args.node.clone(), enclave: "/".into() };
    let _node_token = bus.raw_token(&node.token())?;
    let topic = |name: &str, ty: &str, qos: Qos| Topic::new(&qualified(&args.namespace, name), ty, qos).map_err(|e| Exit::Failure(e.to_string()));
    let mut description = Outlet::declare(&bus, &node, 1, topic("robot_description", StringMsg::TYPE, Qos::LATCHED)?)?;
    let mut joints = Outlet::declare(&bus, &node, 2, topic("joint_states", crate::msgs::JointState::TYPE, Qos::DEFAULT)?)?;
    // `/tf` is absolute whatever the namespace, as tf2_ros broadcasts it.
    let tf_topic = Topic::new("/tf", crate::msgs::TfMessage::TYPE, Qos::TF).map_err(|e| Exit::Failure(e.to_string()))?;
    let mut tf = Outlet::declare(&bus, &node, 3, tf_topic)?;
    let mut wrench = Outlet::declare(&bus, &node, 4, topic("wrench", crate::msgs::WrenchStamped::TYPE, Qos::DEFAULT)?)?;
    let mut diag = Outlet::declare(&bus, &node, 5, topic("diagnostics", DiagnosticArray::TYPE, Qos::DEFAULT)?)?;
    description.put(&StringMsg { data: model.urdf.clone() });

    let states = Slot::<State>::new();
    let statuses = Slot::<Status>::new();
    let bad = Arc::new(AtomicBool::new(false));
    let (s, b) = (states.clone(), bad.clone());
    let _state_sub = bus.subscribe::<State, _>(&bus.keys().state(), move |r| match r.message {
        Ok(m) => s.put(m),
        Err(e) => {
            if !b.swap(true, Ordering::Relaxed) {
                eprintln!("strata ros2: a State on {} does not decode: {e}", r.key);
            }
        }
    })?;
    let st = statuses.clone();
    let _status_sub = bus.subscribe::<Status, _>(&bus.keys().status(), move |r| {
        if let Ok(m) = r.message {
            st.put(m)
        }
    })?;
    let names: Vec<String> = [&description, &joints, &tf, &wrench, &diag].iter().map(|o| o.topic.name.clone()).collect();
    eprintln!("strata ros2: node {} in domain {} publishing {}", qualified(&args.namespace, &args.node), args.domain_id, names.join(", "));

    let period = Duration::from_secs_f64(1.0 / args.rate_hz);
    let mut next = Instant::now();
    let mut last_seq = None;
    let mut malformed = 0u64;
    while !stop.load(Ordering::SeqCst) {
        if let Some(s) = states.take() {
            // A State older than the last one published (a hardware restart starts over
            // at seq 0, and is published: only exact repeats are skipped).
            let n = frames.model.dof();
            if [s.q.len(), s.qdot.len(), s.tau_measured.len()] != [n; 3] {
                // Not this robot's State (a broken or hostile peer): skipped, said once.
                malformed += 1;
                if malformed == 1 {
                    eprintln!("strata ros2: skipped a State of seq {} with {} joint positions for a {n}-joint robot", s.seq, s.q.len());
                }
            } else if last_seq != Some(s.seq) {
                last_seq = Some(s.seq);
                let stamp = Time::from_ns(if s.sent_ns > 0 { s.sent_ns } else { strata_bus::unix_time_ns() });
                joints.put(&frames.joint_state(&s, stamp));
                tf.put(&frames.transforms(&s.q, stamp));
                wrench.put(&frames.tool_wrench(&s, stamp));
            }
        }
        if let Some(s) = statuses.take() {
            diag.put(&diagnostics(&s, &robot, Time::from_ns(strata_bus::unix_time_ns())));
        }
        next += period;
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else {
            next = now;
        }
    }
    eprintln!(
        "strata ros2: stopped; published {} joint_states, {} tf, {} wrench, {} diagnostics ({} puts failed, {malformed} States skipped as malformed)",
        joints.sequence,
        tf.sequence,
        wrench.sequence,
        diag.sequence,
        [&description, &joints, &tf, &wrench, &diag].iter().map(|o| o.failed).sum::<u64>()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use strata_schemas::TaskStatus;

    #[test]
    fn names_resolve_under_the_namespace() {
        assert_eq!(qualified("/", "joint_states"), "/joint_states");
        assert_eq!(qualified("/lab/arm", "tf"), "/lab/arm/tf");
    }

    #[test]
    fn bad_names_are_refused() {
        assert!(check_name("node", "strata", false).is_ok());
        assert!(check_name("namespace", "/lab/arm_2", true).is_ok());
        for (what, s, ns) in [
            ("node", "", false),
            ("node", "9x", false),
            ("node", "a-b", false),
            ("namespace", "lab", true),
            ("namespace", "/lab/", true),
            ("namespace", "//x", true),
        ] {
            assert!(check_name(what, s, ns).is_err(), "{s}");
        }
    }

    #[test]
    fn a_stale_task_is_a_warning() {
        let t = |id: &str, age| TaskStatus { task_id: id.into(), priority: 1, rows: 3, projected_rank: 3, age_cycles: age, residual: 0.0, error_norm: 0.01 };
        let s = Status {
            seq: 1,
            cycles: 100,
            latency_ns: 1000,
            compute_ns: 500,
            deadline_misses: 0,
            tasks: vec![t("pose", 0), t("joints", 3)],
            rejected_total: 0,
            rejected: vec![],
        };
        let d = diagnostics(&s, "lwr", Time::default());
        let levels: Vec<(String, u8)> = d.status.iter().map(|x| (x.name.clone(), x.level)).collect();
        assert_eq!(levels, vec![("strata: combiner".into(), 0), ("strata: task pose".into(), 0), ("strata: task joints".into(), 1)]);
    }
}
