//! Network namespaces for tests across hosts: a star of namespaces on one subnet, each
//! joined by a veth pair to a bridge in a hub namespace, with links that can be cut like a
//! cable; and the `delay_proxy` example (a fixed added one-way delay, as no netem is
//! available here).
//!
//! Everything a [`Net`] makes lives inside its own namespaces (the veths are created in
//! the hub and their other end placed straight into its namespace), so nothing touches
//! the machine's own namespace and two `Net`s, even of two test processes at once, cannot
//! collide: all use 10.77.0.0/24 (hub 10.77.0.1, then .2, .3, … in the order given).
//! Deleting the namespaces deletes the bridge and the veths with them.
//!
//! Processes started in a namespace ([`Net::command`], [`Net::spawn`]) are the caller's to
//! kill: hold them in a [`Proc`] (killed and reaped on drop, also when the test panics)
//! declared after the `Net`, so that they drop first. A namespace still holding a process
//! loses its name when the `Net` drops but lives on, unreachable, until that process ends.
//! Should the test process be killed outright (no drop runs), its children get SIGKILL
//! as it dies (see [`Net::command`]) and the next `Net` deletes the namespaces it left.
#![allow(dead_code)]

use super::Proc;
use std::fs::File;
use std::os::fd::AsRawFd;
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// Every namespace of these tests starts with this, then the pid of the test process that
/// made it: `strata-nt<pid>-<counter>-<name>`.
pub const PREFIX: &str = "strata-nt";

/// The subnet's first three octets: the hub is `.1`, the others follow from `.2`.
pub const SUBNET: &str = "10.77.0";

static COUNTER: AtomicUsize = AtomicUsize::new(0);

/// Why namespace tests cannot run here (not root, no `ip`, `ip netns add` refused), or
/// `None`. A test prints `skipped: …` and returns when it is `Some`. Found out once per
/// test process (tests running in parallel would trip over each other's probe).
pub fn skip_reason() -> Option<String> {
    static REASON: OnceLock<Option<String>> = OnceLock::new();
    REASON.get_or_init(probe).clone()
}

fn probe() -> Option<String> {
    // SAFETY: geteuid has no preconditions and cannot fail.
    let euid = unsafe { libc::geteuid() };
    if euid != 0 {
        return Some(format!("network namespaces need root (euid {euid})"));
    }
    match Command::new("ip").arg("-V").stdout(Stdio::null()).stderr(Stdio::null()).status() {
        Ok(s) if s.success() => {}
        Ok(s) => return Some(format!("`ip -V` failed ({s})")),
        Err(e) => return Some(format!("no `ip` command (iproute2): {e}")),
    }
    let probe = format!("{PREFIX}{}-probe", std::process::id());
    if let Err(e) = ip(&["netns", "add", &probe]) {
        return Some(format!("`ip netns add` refused: {e}"));
    }
    let _ = ip(&["netns", "delete", &probe]);
    None
}

/// `ip ARGS…`; its stderr as the error.
fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("ip {}: {e}", args.join(" ")))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!("ip {}: {} {}", args.join(" "), out.status, String::from_utf8_lossy(&out.stderr).trim()))
    }
}

/// The namespaces named `ip netns list` (first word of each line).
pub fn list_namespaces() -> Vec<String> {
    let out = Command::new("ip").args(["netns", "list"]).output().expect("ip netns list");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.split_whitespace().next())
        .map(str::to_owned)
        .collect()
}

/// Deletes the namespaces of test processes that are gone (killed before their `Net`
/// dropped), killing what still runs in them. Those of live processes, this one's
/// included, are left alone.
fn remove_stale() {
    for ns in list_namespaces() {
        let Some(rest) = ns.strip_prefix(PREFIX) else { continue };
        let pid: String = rest.chars().take_while(char::is_ascii_digit).collect();
        let Ok(pid) = pid.parse::<u32>() else { continue };
        if !std::path::Path::new(&format!("/proc/{pid}")).exists() {
            // Processes still inside would keep it alive, unnamed, after the delete.
            let pids = Command::new("ip").args(["netns", "pids", &ns]).output().map(|o| o.stdout).unwrap_or_default();
            for p in String::from_utf8_lossy(&pids).split_whitespace() {
                eprintln!("netns: killing pid {p}, left running in {ns}");
                let _ = Command::new("kill").args(["-KILL", p]).status();
            }
            match ip(&["netns", "delete", &ns]) {
                Ok(()) => eprintln!("netns: removed {ns}, left over by a test process that is gone"),
                Err(e) => eprintln!("netns: cannot remove stale {ns}: {e}"),
            }
        }
    }
}

/// One namespace of a [`Net`].
struct Node {
    name: String,
    namespace: String,
    address: String,
    /// The hub-side end of its veth pair (in the hub's namespace, in the bridge); empty for
    /// the hub.
    hub_port: String,
}

/// A star of network namespaces: the first is the hub, holding a bridge (`br0`,
/// 10.77.0.1/24); every other one has `eth0` (10.77.0.N/24), one end of a veth pair whose
/// other end (`to-NAME`, or `to-INDEX` for long names) is a port of the bridge. `lo` is up
/// everywhere. Dropping it deletes the namespaces, and with them the bridge and veths.
pub struct Net {
    nodes: Vec<Node>,
    /// Logs of processes started with [`Net::spawn`]; removed on drop unless panicking.
    pub dir: PathBuf,
}

/// The hosts' neighbour (ARP) retransmission time, ms.
pub const NEIGHBOUR_RETRANS_MS: &str = "100";

impl Net {
    /// The star of `names`: `names[0]` is the hub (10.77.0.1), the others get .2, .3, … in
    /// order. Names are short words (letters, digits, `-`, `_`), distinct. Stale namespaces
    /// of killed earlier runs are removed first.
    pub fn star(names: &[&str]) -> Result<Net, String> {
        if names.is_empty() || names.len() > 253 {
            return Err(format!("a star needs 1 to 253 namespaces, not {}", names.len()));
        }
        for (i, n) in names.iter().enumerate() {
            if n.is_empty() || !n.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
                return Err(format!("namespace name {n:?}: use letters, digits, - and _"));
            }
            if names[..i].contains(n) {
                return Err(format!("namespace name {n:?} given twice"));
            }
        }
        remove_stale();
        let tag = format!("{PREFIX}{}-{}", std::process::id(), COUNTER.fetch_add(1, Ordering::Relaxed));
        let nodes = names
            .iter()
            .enumerate()
            .map(|(i, n)| {
                let hub_port = match i {
                    0 => String::new(),
                    _ if n.len() <= 12 => format!("to-{n}"),
                    _ => format!("to-{i}"),
                };
                Node { name: (*n).to_owned(), namespace: format!("{tag}-{n}"), address: format!("{SUBNET}.{}", i + 1), hub_port }
            })
            .collect();
        let dir = std::env::temp_dir().join(tag);
        std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        // From here on, a failure drops `net`, which deletes what was made.
        let net = Net { nodes, dir };
        net.build()?;
        Ok(net)
    }

    fn build(&self) -> Result<(), String> {
        for n in &self.nodes {
            ip(&["netns", "add", &n.namespace])?;
            ip(&["-n", &n.namespace, "link", "set", "lo", "up"])?;
        }
        let hub = &self.nodes[0];
        let h = hub.namespace.as_str();
        ip(&["-n", h, "link", "add", "br0", "type", "bridge"])?;
        ip(&["-n", h, "addr", "add", &format!("{}/24", hub.address), "dev", "br0"])?;
        ip(&["-n", h, "link", "set", "br0", "up"])?;
        for n in &self.nodes[1..] {
            let port = n.hub_port.as_str();
            ip(&["-n", h, "link", "add", port, "type", "veth", "peer", "name", "eth0", "netns", &n.namespace])?;
            ip(&["-n", h, "link", "set", port, "master", "br0"])?;
            ip(&["-n", h, "link", "set", port, "up"])?;
            ip(&["-n", &n.namespace, "addr", "add", &format!("{}/24", n.address), "dev", "eth0"])?;
            ip(&["-n", &n.namespace, "link", "set", "eth0", "up"])?;
        }
        // A host whose link comes back re-resolves its neighbours only every
        // `retrans_time` (Linux: 1 s), which alone would add up to a second to every rejoin
        // after a cut; these hosts are set as docs/SECURITY.md advises for a robot's
        // network: 100 ms.
        for (namespace, dev) in self
            .nodes
            .iter()
            .map(|n| (n.namespace.as_str(), if n.hub_port.is_empty() { "br0" } else { "eth0" }))
        {
            ip(&["-n", namespace, "ntable", "change", "name", "arp_cache", "dev", dev, "retrans", NEIGHBOUR_RETRANS_MS])?;
        }
        Ok(())
    }

    fn node(&self, name: &str) -> &Node {
        self.nodes
            .iter()
            .find(|n| n.name == name)
            .unwrap_or_else(|| panic!("no namespace {name:?} in this Net"))
    }

    /// The IPv4 address of `name` (10.77.0.N).
    pub fn address(&self, name: &str) -> &str {
        &self.node(name).address
    }

    /// The kernel's name of namespace `name` (for `ip -n …` or `ip netns exec …`).
    pub fn namespace(&self, name: &str) -> &str {
        &self.node(name).namespace
    }

    /// `program` run inside namespace `name` (`ip netns exec NS program`; add arguments to
    /// it). `ip netns exec` execs the program, so the child's pid is the program's: killing
    /// the child kills it. The child also gets SIGKILL when the thread that started it
    /// ends (PR_SET_PDEATHSIG, kept across exec), so that a test process killed outright
    /// leaves no server running in a namespace; start long-lived processes from the test's
    /// own thread, not from a helper thread that returns early.
    pub fn command(&self, name: &str, program: &str) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", self.namespace(name), program]);
        // SAFETY: prctl is async-signal-safe and touches nothing of the parent's.
        unsafe {
            c.pre_exec(|| {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        c
    }

    /// Starts `program ARGS…` in namespace `name`, stdout null and stderr to
    /// `dir/LABEL.log`; the returned [`Proc`] kills it on drop (and prints the log's tail if
    /// the test panicked).
    pub fn spawn(&self, name: &str, label: &str, program: &str, args: &[&str]) -> Proc {
        let log = self.dir.join(format!("{label}.log"));
        let err = File::create(&log).expect("log file");
        let child = self
            .command(name, program)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(err)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {label} in {name}: {e}"));
        Proc { child, name: label.to_owned(), log }
    }

    /// `f` run on a new thread switched into namespace `name` (setns), its result returned.
    /// Sockets made there belong to the namespace and work from any thread afterwards: a
    /// test can connect from inside a namespace without a process of its own there.
    pub fn run_in<T: Send + 'static>(&self, name: &str, f: impl FnOnce() -> T + Send + 'static) -> T {
        let path = format!("/run/netns/{}", self.namespace(name));
        let ns = File::open(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
        std::thread::spawn(move || {
            // SAFETY: a valid descriptor of a network namespace; setns changes only this
            // thread's namespace, which ends with the thread.
            let rc = unsafe { libc::setns(ns.as_raw_fd(), libc::CLONE_NEWNET) };
            assert_eq!(rc, 0, "setns {path}: {}", std::io::Error::last_os_error());
            f()
        })
        .join()
        .unwrap_or_else(|e| std::panic::resume_unwind(e))
    }

    /// Cuts (`up == false`) or restores the link of `name` to the hub by setting the
    /// bridge-side end of its veth down or up. Inside `name`, `eth0` keeps its address and
    /// route but loses its carrier, so packets vanish like on a pulled cable: a TCP connect
    /// hangs (SYN retransmits) rather than failing. (Setting `eth0` itself down instead
    /// would remove its route, and a connect would fail at once with "network unreachable".)
    /// Restoring waits (up to 2 s) until `eth0` has its carrier back. Like after a real
    /// cable is plugged back in, the first packet to a peer that was tried during the cut
    /// may wait up to ~1 s for ARP (the neighbour entry left INCOMPLETE is retried each
    /// second); established connections resume with TCP's next retransmission.
    pub fn set_link(&self, name: &str, up: bool) {
        let node = self.node(name);
        assert!(!node.hub_port.is_empty(), "{name} is the hub: it has no link of its own to cut");
        let state = if up { "up" } else { "down" };
        ip(&["-n", &self.nodes[0].namespace, "link", "set", &node.hub_port, state]).unwrap_or_else(|e| panic!("{e}"));
        if up {
            let deadline = Instant::now() + Duration::from_secs(2);
            loop {
                let out = Command::new("ip")
                    .args(["-n", &node.namespace, "link", "show", "eth0"])
                    .output()
                    .expect("ip link show");
                if String::from_utf8_lossy(&out.stdout).contains("LOWER_UP") {
                    break;
                }
                assert!(Instant::now() < deadline, "eth0 of {name} has no carrier 2 s after set_link(up)");
                std::thread::sleep(Duration::from_millis(10));
            }
        }
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        // The hub first: its veth ends take their peers with them.
        for n in &self.nodes {
            if let Err(e) = ip(&["netns", "delete", &n.namespace]) {
                if list_namespaces().contains(&n.namespace) {
                    eprintln!("netns: {e}");
                }
            }
        }
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// The `delay_proxy` example of this build ([`super::example_bin`]).
pub fn delay_proxy_bin() -> PathBuf {
    super::example_bin("delay_proxy")
}

impl Net {
    /// [`Net::spawn`] with stdout in `dir/LABEL.out` (a report the program prints) too.
    pub fn spawn_with_stdout(&self, name: &str, label: &str, program: &str, args: &[&str]) -> Proc {
        let log = self.dir.join(format!("{label}.log"));
        let out = File::create(log.with_extension("out")).expect("out file");
        let err = File::create(&log).expect("log file");
        let child = self
            .command(name, program)
            .args(args)
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {label} in {name}: {e}"));
        Proc { child, name: label.to_owned(), log }
    }
}
