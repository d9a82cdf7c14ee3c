//! The launcher's children: their command lines, built once as typed [`ChildSpec`]s from
//! the set and the run's options ([`specs`], [`task_spec`]), and their supervision
//! ([`Child`]: own process group, killed with the launcher; [`stop_all`]: SIGTERM, a grace
//! period, SIGKILL, reap; `DIR/children.json`). Roles and their options:
//! docs/ARCHITECTURE.md §6 and §9.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use crate::deploy::Deploy;

/// Grace period between SIGTERM and SIGKILL.
pub const GRACE: Duration = Duration::from_secs(3);

/// What a child is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChildRole {
    Router,
    Hardware,
    Task,
    Estimator,
    Combiner,
    /// The ROS 2 face (`[ros2]`).
    Ros2,
}

/// One child process to start: `strata <args…>`, its log `DIR/logs/<name>.log`.
#[derive(Debug, Clone, PartialEq)]
pub struct ChildSpec {
    pub name: String,
    pub role: ChildRole,
    pub args: Vec<String>,
}

/// In a mesh the hardware and the combiner listen on their own endpoints and the cycle's
/// other ends link to them directly (docs/ARCHITECTURE.md §5).
#[derive(Debug, Clone, PartialEq)]
pub struct Mesh {
    pub hardware: String,
    pub combiner: String,
    /// Whether the tasks and the estimator link to them too (on loopback). Across hosts
    /// only the hardware and the combiner, on one host, link directly; the others reach
    /// them through the router.
    pub tasks: bool,
}

impl Mesh {
    /// Two loopback endpoints (`scheme` `tcp` or `quic`) on ports that were free a moment
    /// ago, for the whole set.
    pub fn on_free_ports(scheme: &str) -> Mesh {
        Mesh { hardware: free_endpoint(scheme), combiner: free_endpoint(scheme), tasks: true }
    }

    /// The hardware and the combiner of a set across hosts, on the host they share.
    pub fn hardware_and_combiner(scheme: &str) -> Mesh {
        Mesh { tasks: false, ..Mesh::on_free_ports(scheme) }
    }
}

/// What every child's command line is made of, besides the set itself.
#[derive(Debug, Clone, PartialEq)]
pub struct Launch {
    /// The robot name, passed to every child as `--robot`.
    pub robot: String,
    /// The router's endpoint.
    pub endpoint: String,
    pub mesh: Option<Mesh>,
    pub lockstep: bool,
    /// `--rt-priority` / `--cpus` as given to `strata run`, for every child of the set.
    pub scheduling: Vec<String>,
    /// `--certs DIR` (the secure profile) or `--insecure`, for every child, the router
    /// included; empty on loopback in the clear.
    pub security: Vec<String>,
    /// A Franka set: the robot's address and whether it is franka-sim (the adapter then
    /// skips franka-rs's realtime checks).
    pub franka: Option<(String, bool)>,
    /// `strata run --colocate-tasks`: the set's tasks run in one `strata task` process
    /// ([`COLOCATED_TASKS`]) instead of one process each.
    pub colocate_tasks: bool,
    /// `strata run --colocate-combiner`: the set's tasks run inside the combiner's process
    /// (`strata combiner --task …`).
    pub colocate_combiner: bool,
}

/// The child name of the process that runs a set's tasks co-located
/// (`strata run --colocate-tasks`).
pub const COLOCATED_TASKS: &str = "tasks";

/// How a task joins: with the set at the start, or added to a running set by
/// `strata add-task`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Joining {
    AtStart,
    /// Added later: it links through the router alone, takes no scheduling options and is
    /// given its id on the command line.
    Added,
}

fn owned(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| (*s).to_owned()).collect()
}

/// The router: `strata router --listen ENDPOINT`.
pub fn router_spec(launch: &Launch) -> ChildSpec {
    let mut args = owned(&["router", "--listen", &launch.endpoint]);
    args.extend(launch.scheduling.iter().cloned());
    args.extend(launch.security.iter().cloned());
    ChildSpec { name: "router".into(), role: ChildRole::Router, args }
}

/// The first arguments of every component: its role, `--robot NAME`, `--connect ROUTER`.
fn component(launch: &Launch, role: &str) -> Vec<String> {
    let mut args = owned(&[role, "--robot", &launch.robot, "--connect", &launch.endpoint]);
    args.extend(launch.security.iter().cloned());
    args
}

/// One task, with its config file `config` (`--id` given when it is [`Joining::Added`]).
pub fn task_spec(launch: &Launch, id: &str, config: &Path, joining: Joining) -> ChildSpec {
    let named = (joining == Joining::Added).then_some(id);
    ChildSpec { name: format!("task-{id}"), ..task_process(launch, &[config], named, joining) }
}

/// Whether `strata run` puts the tasks of `set` in one process: asked for, and more than
/// one task to share it (or, in the combiner's process, any task).
pub fn colocates(launch: &Launch, set: &Deploy) -> bool {
    (launch.colocate_tasks && set.tasks.len() > 1) || (launch.colocate_combiner && !set.tasks.is_empty())
}

/// One `strata task` process for the tasks of `configs` (several: co-located), named
/// [`COLOCATED_TASKS`]; `id` overrides the id of a single file.
fn task_process(launch: &Launch, configs: &[&Path], id: Option<&str>, joining: Joining) -> ChildSpec {
    let mut args = component(launch, "task");
    if let (Some(m), Joining::AtStart) = (launch.mesh.as_ref().filter(|m| m.tasks), joining) {
        args.extend(owned(&["--connect", &m.hardware, "--connect", &m.combiner]));
    }
    for config in configs {
        args.extend(["--config".to_owned(), config.display().to_string()]);
    }
    if let Some(id) = id {
        args.extend(["--id".to_owned(), id.to_owned()]);
    }
    if launch.lockstep {
        args.push("--lockstep".into());
    }
    if joining == Joining::AtStart {
        args.extend(launch.scheduling.iter().cloned());
    }
    ChildSpec { name: COLOCATED_TASKS.into(), role: ChildRole::Task, args }
}

/// The hardware's role and child name: `lwr-sim` or `franka`.
pub fn hardware_name(set: &Deploy) -> &'static str {
    match set.hardware {
        crate::deploy::Hardware::LwrSim => "lwr-sim",
        crate::deploy::Hardware::Franka(_) => "franka",
    }
}

/// The set's components in start order — hardware, tasks, estimator (if the set has
/// one), combiner — with their configs in `config_dir` (`hardware.toml`, `<id>.toml`,
/// `estimator.toml`).
pub fn specs(set: &Deploy, config_dir: &Path, launch: &Launch) -> Vec<ChildSpec> {
    let config = |file: &str| config_dir.join(file).display().to_string();
    let name = hardware_name(set);
    let mut sim = component(launch, name);
    if let Some(m) = &launch.mesh {
        sim.extend(owned(&["--listen", &m.hardware]));
    }
    sim.extend(["--config".to_owned(), config("hardware.toml")]);
    if let Some((address, simulated)) = &launch.franka {
        sim.extend(["--robot-ip".to_owned(), address.clone()]);
        if *simulated {
            sim.extend(owned(&["--realtime", "ignore"]));
        }
    }
    if launch.lockstep {
        sim.push("--lockstep".into());
    }
    sim.extend(launch.scheduling.iter().cloned());
    let mut specs = vec![ChildSpec { name: name.into(), role: ChildRole::Hardware, args: sim }];
    let task_configs: Vec<PathBuf> = set.tasks.iter().map(|t| config_dir.join(format!("{}.toml", t.id))).collect();
    let hosted = launch.colocate_combiner && !set.tasks.is_empty();
    if hosted {
        // In the combiner's process, below.
    } else if colocates(launch, set) {
        specs.push(task_process(launch, &task_configs.iter().map(PathBuf::as_path).collect::<Vec<_>>(), None, Joining::AtStart));
    } else {
        for (t, config) in set.tasks.iter().zip(&task_configs) {
            specs.push(task_spec(launch, &t.id, config, Joining::AtStart));
        }
    }
    if set.estimator.is_some() {
        let mut a = component(launch, "estimator");
        if let Some(m) = launch.mesh.as_ref().filter(|m| m.tasks) {
            a.extend(owned(&["--connect", &m.hardware]));
        }
        a.extend(["--config".to_owned(), config("estimator.toml")]);
        if launch.lockstep {
            a.push("--lockstep".into());
        }
        a.extend(launch.scheduling.iter().cloned());
        specs.push(ChildSpec { name: "estimator".into(), role: ChildRole::Estimator, args: a });
    }
    let mut comb = component(launch, "combiner");
    if let Some(m) = &launch.mesh {
        comb.extend(owned(&["--listen", &m.combiner, "--connect", &m.hardware]));
    }
    comb.extend(owned(&["--method", &set.method, "--max-age", &set.max_age.to_string(), "--blend-s", &format!("{:?}", set.blend_s)]));
    let given = [
        ("--max-stall", set.max_stall.map(|v| v.to_string())),
        ("--damping", set.damping.map(|v| format!("{v:?}"))),
        ("--status-hz", set.status_hz.map(|v| format!("{v:?}"))),
        ("--limits", set.limits.clone()),
        ("--limit-band-rad", set.limit_band_rad.map(|v| format!("{v:?}"))),
        ("--max-spring-energy-j", set.max_spring_energy_j.map(|v| format!("{v:?}"))),
    ];
    for (option, value) in given {
        if let Some(v) = value {
            comb.extend([option.to_owned(), v]);
        }
    }
    if launch.lockstep {
        comb.push("--lockstep".into());
    }
    // The first cycle waits for every task of the set, realtime too: tasks that come up at
    // different times (a loaded machine starts processes tens of ms apart) would otherwise
    // join one by one, each with a blend, while the first ones act alone.
    for t in &set.tasks {
        comb.extend(["--expect".to_owned(), t.id.clone()]);
    }
    if hosted {
        for config in &task_configs {
            comb.extend(["--task".to_owned(), config.display().to_string()]);
        }
    }
    comb.extend(launch.scheduling.iter().cloned());
    specs.push(ChildSpec { name: "combiner".into(), role: ChildRole::Combiner, args: comb });
    // The ROS 2 face: a client of the router, off the cycle (never realtime-scheduled).
    if let Some(r) = &set.ros2 {
        let mut a = component(launch, "ros2");
        a.extend(r.args());
        specs.push(ChildSpec { name: "ros2".into(), role: ChildRole::Ros2, args: a });
    }
    specs
}

/// `--rt-priority` / `--cpus` for a child.
pub fn scheduling_args(rt_priority: Option<u8>, cpus: Option<&strata_runtime::realtime::CpuList>) -> Vec<String> {
    let mut a = Vec::new();
    if let Some(p) = rt_priority {
        a.extend(["--rt-priority".to_owned(), p.to_string()]);
    }
    if let Some(cpus) = cpus {
        a.extend(["--cpus".to_owned(), cpus.0.iter().map(|c| c.to_string()).collect::<Vec<_>>().join(",")]);
    }
    a
}

/// A loopback endpoint (`scheme` `tcp` or `quic`) on a port that was free a moment ago.
pub fn free_endpoint(scheme: &str) -> String {
    strata_bus::free_loopback_endpoint(scheme).unwrap_or_else(|_| format!("{scheme}/127.0.0.1:0"))
}

/// A child process in its own process group.
pub struct Child {
    pub name: String,
    process: std::process::Child,
    pub log: PathBuf,
    pub exited: Option<ExitStatus>,
}

impl Child {
    /// Starts `exe` with `spec`'s arguments, stderr to `logs/<name>.log`.
    pub fn spawn(exe: &Path, spec: &ChildSpec, logs: &Path) -> Result<Child, String> {
        Self::start(exe, spec, logs, &[], false)
    }

    /// A program other than strata (franka-sim): `env` added to its environment, and its
    /// standard output into the log too.
    pub fn spawn_program(exe: &Path, spec: &ChildSpec, logs: &Path, env: &[(&str, &std::ffi::OsStr)]) -> Result<Child, String> {
        Self::start(exe, spec, logs, env, true)
    }

    fn start(exe: &Path, spec: &ChildSpec, logs: &Path, env: &[(&str, &std::ffi::OsStr)], stdout_to_log: bool) -> Result<Child, String> {
        let name = &spec.name;
        let log = logs.join(format!("{name}.log"));
        let err = File::create(&log).map_err(|e| format!("{}: {e}", log.display()))?;
        let out = if stdout_to_log { Stdio::from(err.try_clone().map_err(|e| format!("{}: {e}", log.display()))?) } else { Stdio::null() };
        let mut cmd = Command::new(exe);
        cmd.args(&spec.args).envs(env.iter().copied()).stdin(Stdio::null()).stdout(out).stderr(err);
        {
            use std::os::unix::process::CommandExt;
            // Own process group: a terminal's Ctrl-C reaches only the launcher, which
            // then stops the children in order.
            cmd.process_group(0);
            #[cfg(target_os = "linux")]
            unsafe {
                // Should the launcher itself be killed, the kernel kills the children.
                cmd.pre_exec(|| {
                    libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
                    Ok(())
                });
            }
        }
        let process = cmd.spawn().map_err(|e| format!("cannot start {name}: {e}"))?;
        Ok(Child { name: name.clone(), process, log, exited: None })
    }

    pub fn pid(&self) -> u32 {
        self.process.id()
    }

    /// Has it exited (reaped)?
    pub fn poll(&mut self) -> Option<ExitStatus> {
        if self.exited.is_none() {
            if let Ok(Some(s)) = self.process.try_wait() {
                self.exited = Some(s);
            }
        }
        self.exited
    }

    fn signal(&self, sig: i32) {
        if self.exited.is_none() {
            // The whole group (the child is its leader), then the child itself.
            unsafe {
                libc::kill(-(self.pid() as i32), sig);
                libc::kill(self.pid() as i32, sig);
            }
        }
    }

    /// The last `n` lines of its log.
    pub fn tail(&self, n: usize) -> Vec<String> {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(n)..].iter().map(|s| s.to_string()).collect()
    }

    /// "last lines of LOG:" and the last 15 lines, indented.
    pub fn tail_text(&self) -> String {
        format!("last lines of {}:\n    {}", self.log.display(), self.tail(15).join("\n    "))
    }
}

/// SIGTERM to all, wait up to GRACE, SIGKILL the rest, reap all.
pub fn stop_all(children: &mut [Child]) {
    for c in children.iter_mut() {
        c.poll();
        c.signal(libc::SIGTERM);
    }
    let deadline = Instant::now() + GRACE;
    while Instant::now() < deadline && children.iter_mut().any(|c| c.poll().is_none()) {
        std::thread::sleep(Duration::from_millis(20));
    }
    for c in children.iter_mut() {
        if c.poll().is_none() {
            eprintln!("strata run: {} did not stop within {GRACE:?}; killing it", c.name);
            c.signal(libc::SIGKILL);
            if let Ok(s) = c.process.wait() {
                c.exited = Some(s);
            }
        }
    }
}

/// DIR/children.json: name and pid of every child started so far.
pub fn write_children(out: &Path, children: &[Child]) {
    let list: Vec<_> = children.iter().map(|c| serde_json::json!({"name": c.name, "pid": c.pid()})).collect();
    let _ = std::fs::write(out.join("children.json"), serde_json::to_string_pretty(&list).unwrap() + "\n");
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set() -> Deploy {
        let text = "name = \"s\"\nduration_s = 2\n[hardware]\n[hardware.scene]\nkind = \"free_space\"\n[estimator]\nid = \"door\"\n[combiner]\nmethod = \"eq27\"\nmax_age = 3\nblend_s = 0.5\n[[task]]\nid = \"a\"\npriority = 1\ntype = \"joint_position\"\ngain = 1.0\n[task.desired]\nbase = 0.0\n[[task]]\nid = \"b\"\npriority = 2\ntype = \"joint_position\"\ngain = 1.0\n[task.desired]\nbase = 0.0\n";
        Deploy::parse("s.toml", text).unwrap()
    }

    fn launch(mesh: bool, lockstep: bool) -> Launch {
        Launch {
            franka: None,
            robot: "arm2".into(),
            endpoint: "tcp/127.0.0.1:1".into(),
            mesh: mesh.then(|| Mesh { hardware: "tcp/127.0.0.1:2".into(), combiner: "tcp/127.0.0.1:3".into(), tasks: true }),
            lockstep,
            scheduling: vec!["--cpus".into(), "1".into()],
            security: Vec::new(),
            colocate_tasks: false,
            colocate_combiner: false,
        }
    }

    fn line(spec: &ChildSpec) -> String {
        spec.args.join(" ")
    }

    #[test]
    fn a_mesh_lockstep_set_in_start_order() {
        let s = specs(&set(), Path::new("/o/config"), &launch(true, true));
        let names: Vec<_> = s.iter().map(|c| (c.name.as_str(), c.role)).collect();
        assert_eq!(
            names,
            [
                ("lwr-sim", ChildRole::Hardware),
                ("task-a", ChildRole::Task),
                ("task-b", ChildRole::Task),
                ("estimator", ChildRole::Estimator),
                ("combiner", ChildRole::Combiner)
            ]
        );
        let ep = "--robot arm2 --connect tcp/127.0.0.1:1";
        assert_eq!(line(&s[0]), format!("lwr-sim {ep} --listen tcp/127.0.0.1:2 --config /o/config/hardware.toml --lockstep --cpus 1"));
        assert_eq!(line(&s[1]), format!("task {ep} --connect tcp/127.0.0.1:2 --connect tcp/127.0.0.1:3 --config /o/config/a.toml --lockstep --cpus 1"));
        assert_eq!(line(&s[3]), format!("estimator {ep} --connect tcp/127.0.0.1:2 --config /o/config/estimator.toml --lockstep --cpus 1"));
        assert_eq!(
            line(&s[4]),
            format!("combiner {ep} --listen tcp/127.0.0.1:3 --connect tcp/127.0.0.1:2 --method eq27 --max-age 3 --blend-s 0.5 --lockstep --expect a --expect b --cpus 1")
        );
    }

    /// Across hosts (`Mesh::tasks` false) the hardware and the combiner link directly on
    /// their host; the tasks and the estimator reach them through the router.
    #[test]
    fn across_hosts_only_the_hardware_and_the_combiner_link_directly() {
        let mut l = launch(true, false);
        l.mesh.as_mut().unwrap().tasks = false;
        let s = specs(&set(), Path::new("c"), &l);
        let ep = "--robot arm2 --connect tcp/127.0.0.1:1";
        assert_eq!(line(&s[0]), format!("lwr-sim {ep} --listen tcp/127.0.0.1:2 --config c/hardware.toml --cpus 1"));
        assert_eq!(line(&s[1]), format!("task {ep} --config c/a.toml --cpus 1"));
        assert_eq!(line(&s[3]), format!("estimator {ep} --config c/estimator.toml --cpus 1"));
        assert_eq!(
            line(&s[4]),
            format!("combiner {ep} --listen tcp/127.0.0.1:3 --connect tcp/127.0.0.1:2 --method eq27 --max-age 3 --blend-s 0.5 --expect a --expect b --cpus 1")
        );
    }

    #[test]
    fn a_router_set_links_through_the_router_alone() {
        let s = specs(&set(), Path::new("c"), &launch(false, false));
        assert_eq!(line(&s[0]), "lwr-sim --robot arm2 --connect tcp/127.0.0.1:1 --config c/hardware.toml --cpus 1");
        assert_eq!(line(&s[2]), "task --robot arm2 --connect tcp/127.0.0.1:1 --config c/b.toml --cpus 1");
        assert_eq!(line(&s[4]), "combiner --robot arm2 --connect tcp/127.0.0.1:1 --method eq27 --max-age 3 --blend-s 0.5 --expect a --expect b --cpus 1");
        assert_eq!(line(&router_spec(&launch(false, false))), "router --listen tcp/127.0.0.1:1 --cpus 1");
    }

    /// `max_stall`, `damping` and `status_hz` reach the combiner only when the file gives
    /// them.
    #[test]
    fn the_combiners_other_settings_pass_when_given() {
        let mut set = set();
        (set.max_stall, set.status_hz) = (Some(40), Some(50.0));
        let s = specs(&set, Path::new("c"), &launch(false, false));
        assert_eq!(
            line(&s[4]),
            "combiner --robot arm2 --connect tcp/127.0.0.1:1 --method eq27 --max-age 3 --blend-s 0.5 --max-stall 40 --status-hz 50.0 --expect a --expect b --cpus 1"
        );
    }

    #[test]
    fn an_added_task_names_its_id_and_links_through_the_router() {
        let t = task_spec(&launch(true, true), "extra", Path::new("c/extra.toml"), Joining::Added);
        assert_eq!(t.name, "task-extra");
        assert_eq!(line(&t), "task --robot arm2 --connect tcp/127.0.0.1:1 --config c/extra.toml --id extra --lockstep");
    }

    /// `--colocate-tasks`: the set's tasks in one process named `tasks`, a `--config` each,
    /// linked as one task process would be; the combiner still expects each task.
    #[test]
    fn co_located_tasks_are_one_process_with_a_config_each() {
        let mut l = launch(true, true);
        l.colocate_tasks = true;
        let s = specs(&set(), Path::new("c"), &l);
        let names: Vec<_> = s.iter().map(|c| (c.name.as_str(), c.role)).collect();
        assert_eq!(
            names,
            [("lwr-sim", ChildRole::Hardware), (COLOCATED_TASKS, ChildRole::Task), ("estimator", ChildRole::Estimator), ("combiner", ChildRole::Combiner)]
        );
        let ep = "--robot arm2 --connect tcp/127.0.0.1:1";
        assert_eq!(
            line(&s[1]),
            format!("task {ep} --connect tcp/127.0.0.1:2 --connect tcp/127.0.0.1:3 --config c/a.toml --config c/b.toml --lockstep --cpus 1")
        );
        assert!(line(&s[3]).ends_with("--expect a --expect b --cpus 1"), "{}", line(&s[3]));
    }

    /// `--colocate-combiner`: no task process; the combiner runs every task of the set
    /// (`--task` each), still expecting each, and the estimator keeps its own process.
    #[test]
    fn the_combiner_hosts_the_sets_tasks() {
        let mut l = launch(true, true);
        l.colocate_combiner = true;
        let s = specs(&set(), Path::new("c"), &l);
        let names: Vec<_> = s.iter().map(|c| (c.name.as_str(), c.role)).collect();
        assert_eq!(names, [("lwr-sim", ChildRole::Hardware), ("estimator", ChildRole::Estimator), ("combiner", ChildRole::Combiner)]);
        assert!(line(&s[2]).ends_with("--expect a --expect b --task c/a.toml --task c/b.toml --cpus 1"), "{}", line(&s[2]));
        let mut one = set();
        one.tasks.truncate(1);
        assert!(colocates(&l, &one), "one task in the combiner's process is co-located too");
    }

    /// A set of one task has nothing to co-locate: its process keeps its usual name.
    #[test]
    fn one_task_is_not_co_located() {
        let mut set = set();
        set.tasks.truncate(1);
        let mut l = launch(false, false);
        l.colocate_tasks = true;
        let s = specs(&set, Path::new("c"), &l);
        assert_eq!(s[1].name, "task-a");
        assert_eq!(line(&s[1]), "task --robot arm2 --connect tcp/127.0.0.1:1 --config c/a.toml --cpus 1");
    }
}
