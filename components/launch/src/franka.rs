//! A Franka set (`[hardware] kind = "franka"`, docs/FRANKA.md): before anything else
//! starts, franka-sim is started from the project's venv when the set says
//! `simulator = "franka-sim"`, and the robot — simulated or real — is asked for its URDF
//! (the robot is the one it serves; the deploy check resolves the tasks against it).

use crate::children::{Child, ChildRole, ChildSpec};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use strata_franka::config::FrankaConfig;

/// How long franka-sim may take to answer a connection (≈ 1.5 s here; its first start on
/// a machine compiles the MuJoCo model).
const SIM_START_TIMEOUT: Duration = Duration::from_secs(60);

/// The venv franka-sim is installed in: `$STRATA_VENV`, else `.venv` of the working
/// directory (the repository's, where `deploy/scripts/install_franka_sim.sh` puts it).
pub fn venv() -> PathBuf {
    std::env::var_os("STRATA_VENV").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(".venv"))
}

/// franka-sim's server and the hand-less FR3 model it reads offline, in `venv`.
pub fn franka_sim_files(venv: &Path) -> Result<(PathBuf, PathBuf), String> {
    let server = venv.join("bin/run-franka-sim-server");
    let model = venv.join("share/strata/fr3_arm.xml");
    for f in [&server, &model] {
        if !f.exists() {
            return Err(format!(
                "{} is missing: install franka-sim with `bash deploy/scripts/install_franka_sim.sh {}` (or point STRATA_VENV at a venv that has it)",
                f.display(),
                venv.display()
            ));
        }
    }
    Ok((server, model))
}

/// What `strata run` prepared for a Franka set.
pub struct Prepared {
    /// The robot's address, HOST:PORT.
    pub address: String,
    /// The URDF the robot serves.
    pub urdf: String,
    /// Whether the robot is franka-sim (the adapter then runs without realtime checks).
    pub simulated: bool,
    /// franka-sim, when this run started it; stopped last.
    pub simulator: Option<Child>,
}

/// For a Franka set's checked `[hardware]` (`file` for messages): starts franka-sim if
/// asked (log in `logs/franka-sim.log`), and asks the robot for its URDF.
pub fn prepare(file: &str, config: &FrankaConfig, logs: &Path, lockstep: bool) -> Result<Prepared, String> {
    if lockstep {
        return Err(format!("{file}: a Franka arm runs in realtime only (its 1 kHz cycle cannot wait for a Command): drop --lockstep"));
    }
    let (address, simulator) = match (&config.simulator, &config.robot_ip) {
        (Some(_), _) => {
            let (server, model) = franka_sim_files(&venv())?;
            let port = free_tcp_port()?;
            let spec = ChildSpec {
                name: "franka-sim".into(),
                role: ChildRole::Hardware,
                // Both enforce switches: a limit violation or 20 lost cycles abort the
                // motion, as the real robot does.
                args: ["--no-gripper", "--port", &port.to_string(), "--enforce-motion-limits", "--enforce-comm-constraints"]
                    .map(str::to_owned)
                    .to_vec(),
            };
            let child = Child::spawn_program(&server, &spec, logs, &[("FR3_MJCF", model.as_os_str())])?;
            (format!("127.0.0.1:{port}"), Some(child))
        }
        (None, Some(ip)) => (ip.clone(), None),
        (None, None) => return Err(format!("{file}: hardware: a Franka set needs robot_ip = \"HOST[:PORT]\" or simulator = \"franka-sim\"")),
    };
    let mut simulator = simulator;
    let urdf = match served_urdf(&address, simulator.as_mut()) {
        Ok(u) => u,
        Err(e) => {
            if let Some(c) = simulator.as_mut() {
                crate::children::stop_all(std::slice::from_mut(c));
            }
            return Err(e);
        }
    };
    Ok(Prepared { address, urdf, simulated: simulator.is_some(), simulator })
}

/// The URDF the robot at `address` serves; for a simulator just started, retried until it
/// answers (or exits, or [`SIM_START_TIMEOUT`]).
fn served_urdf(address: &str, mut simulator: Option<&mut Child>) -> Result<String, String> {
    let started = Instant::now();
    loop {
        // On a thread of its own: franka-rs raises the thread that connects to SCHED_FIFO
        // 99 where it may, and the launcher's children would inherit it.
        let asked = address.to_owned();
        let answer = std::thread::spawn(move || strata_franka::node::served_urdf(&asked))
            .join()
            .unwrap_or_else(|_| Err("asking for the URDF panicked".into()));
        match answer {
            Ok(urdf) => return Ok(urdf),
            Err(e) => {
                let Some(sim) = simulator.as_deref_mut() else {
                    return Err(e);
                };
                if let Some(status) = sim.poll() {
                    return Err(format!("franka-sim exited ({status}) before it answered; {}", sim.tail_text()));
                }
                if started.elapsed() > SIM_START_TIMEOUT {
                    return Err(format!("franka-sim at {address} did not answer within {SIM_START_TIMEOUT:?} ({e}); {}", sim.tail_text()));
                }
                std::thread::sleep(Duration::from_millis(200));
            }
        }
    }
}

/// A TCP port on loopback that was free a moment ago.
fn free_tcp_port() -> Result<u16, String> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").map_err(|e| format!("no free loopback port: {e}"))?;
    l.local_addr().map(|a| a.port()).map_err(|e| e.to_string())
}

/// A [`Prepared`] whose franka-sim is stopped when it goes out of scope (after every
/// other child of the run).
pub struct StopOnDrop(pub Option<Prepared>);

impl Drop for StopOnDrop {
    fn drop(&mut self) {
        if let Some(sim) = self.0.as_mut().and_then(|p| p.simulator.as_mut()) {
            crate::children::stop_all(std::slice::from_mut(sim));
        }
    }
}
