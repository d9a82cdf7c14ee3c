//! Realtime scheduling and CPU pinning for the control cycle's processes.
//!
//! On a shared machine the cycle's tail latency is mostly scheduling: a State, a
//! Contribution or a Command waits for a zenoh thread that the kernel has not yet run.
//! `SCHED_FIFO` lets those threads preempt ordinary work. The policy is set on the
//! calling thread *before* the zenoh session exists, so that every thread zenoh spawns
//! afterwards inherits it (Linux threads inherit the creator's policy and priority).
//! The kernel's realtime throttling (`sched_rt_runtime_us`, 95 % by default) still
//! leaves the rest of the machine some time should a realtime thread spin.

use std::fmt;

/// The highest `SCHED_FIFO` priority Linux accepts.
pub const MAX_PRIORITY: u8 = 99;

/// Why realtime scheduling could not be set.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RealtimeError {
    /// The priority is outside 1..=99.
    Range(u8),
    /// The kernel refused (typically EPERM: no CAP_SYS_NICE and no `rtprio` limit).
    Refused(String),
    /// Not available on this platform.
    Unsupported,
}

impl fmt::Display for RealtimeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RealtimeError::Range(p) => write!(f, "realtime priority {p} is outside 1..={MAX_PRIORITY}"),
            RealtimeError::Refused(e) => write!(
                f,
                "the kernel refused SCHED_FIFO: {e} (needs root, CAP_SYS_NICE, or an `rtprio` limit in /etc/security/limits.conf; `ulimit -r` shows it)"
            ),
            RealtimeError::Unsupported => f.write_str("realtime scheduling is only implemented on Linux"),
        }
    }
}

impl std::error::Error for RealtimeError {}

/// Puts the calling thread (and every thread it creates afterwards) under `SCHED_FIFO`
/// at `priority`. Call it before opening the bus.
pub fn set_fifo_priority(priority: u8) -> Result<(), RealtimeError> {
    if !(1..=MAX_PRIORITY).contains(&priority) {
        return Err(RealtimeError::Range(priority));
    }
    imp::set_fifo(priority)
}

/// Pins the calling thread (and every thread it creates afterwards) to `cpus`.
///
/// Measured on a 2-vCPU VM with both CPUs busy compiling: SCHED_FIFO alone cut a zenoh
/// round trip's p99 but raised its p50 (a woken realtime thread is pushed to the other
/// CPU, and a cross-CPU wake-up costs an inter-processor interrupt, slow in a VM);
/// SCHED_FIFO with every cycle process on one CPU gave p50 121 µs / p99 195 µs through a
/// router (`components/bus/examples/pingpong.rs`).
pub fn set_cpu_affinity(cpus: &[usize]) -> Result<(), RealtimeError> {
    imp::set_affinity(cpus)
}

/// A set of CPU indices, as given on the command line (`1`, `0,2-3`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CpuList(pub Vec<usize>);

impl std::str::FromStr for CpuList {
    type Err = String;
    fn from_str(text: &str) -> Result<Self, String> {
        parse_cpu_list(text).map(CpuList)
    }
}

/// Parses a CPU list such as `1` or `0,2-3`.
pub fn parse_cpu_list(text: &str) -> Result<Vec<usize>, String> {
    let mut cpus = Vec::new();
    for part in text.split(',').map(str::trim) {
        let range = match part.split_once('-') {
            Some((a, b)) => {
                let (a, b) = (cpu_index(a)?, cpu_index(b)?);
                if a > b {
                    return Err(format!("CPU range {part} runs backwards"));
                }
                a..=b
            }
            None => {
                let a = cpu_index(part)?;
                a..=a
            }
        };
        cpus.extend(range);
    }
    cpus.sort_unstable();
    cpus.dedup();
    Ok(cpus)
}

fn cpu_index(text: &str) -> Result<usize, String> {
    let cpu: usize = text.parse().map_err(|_| format!("{text:?} is not a CPU index (expected e.g. 1 or 0,2-3)"))?;
    if cpu >= 1024 {
        return Err(format!("CPU {cpu} is beyond the 1024 CPUs a cpu_set_t holds"));
    }
    Ok(cpu)
}

/// The calling thread's scheduling policy and priority, `(policy, priority)`, as the
/// kernel reports them (`SCHED_OTHER` = 0, `SCHED_FIFO` = 1).
pub fn current_policy() -> Option<(i32, i32)> {
    imp::current()
}

/// Gives the calling thread a `(policy, priority)` that [`current_policy`] reported (for
/// one thread to take another's; an unprivileged process can only lower its own).
pub fn set_policy((policy, priority): (i32, i32)) -> Result<(), RealtimeError> {
    imp::set_policy(policy, priority)
}

#[cfg(target_os = "linux")]
mod imp {
    use super::RealtimeError;

    pub fn set_fifo(priority: u8) -> Result<(), RealtimeError> {
        let param = libc::sched_param { sched_priority: i32::from(priority) };
        // pid 0: the calling thread.
        let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
        if rc == 0 {
            Ok(())
        } else {
            Err(RealtimeError::Refused(std::io::Error::last_os_error().to_string()))
        }
    }

    pub fn set_affinity(cpus: &[usize]) -> Result<(), RealtimeError> {
        if cpus.is_empty() {
            return Err(RealtimeError::Refused("an empty CPU list".into()));
        }
        let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        for &cpu in cpus {
            unsafe { libc::CPU_SET(cpu, &mut set) };
        }
        let rc = unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) };
        if rc == 0 {
            Ok(())
        } else {
            Err(RealtimeError::Refused(format!("CPUs {cpus:?}: {}", std::io::Error::last_os_error())))
        }
    }

    pub fn set_policy(policy: i32, priority: i32) -> Result<(), RealtimeError> {
        let param = libc::sched_param { sched_priority: priority };
        // pid 0: the calling thread.
        let rc = unsafe { libc::sched_setscheduler(0, policy, &param) };
        if rc == 0 {
            Ok(())
        } else {
            Err(RealtimeError::Refused(std::io::Error::last_os_error().to_string()))
        }
    }

    pub fn current() -> Option<(i32, i32)> {
        let policy = unsafe { libc::sched_getscheduler(0) };
        let mut param = libc::sched_param { sched_priority: 0 };
        let rc = unsafe { libc::sched_getparam(0, &mut param) };
        (policy >= 0 && rc == 0).then_some((policy, param.sched_priority))
    }
}

#[cfg(not(target_os = "linux"))]
mod imp {
    use super::RealtimeError;

    pub fn set_fifo(_priority: u8) -> Result<(), RealtimeError> {
        Err(RealtimeError::Unsupported)
    }

    pub fn set_affinity(_cpus: &[usize]) -> Result<(), RealtimeError> {
        Err(RealtimeError::Unsupported)
    }

    pub fn set_policy(_policy: i32, _priority: i32) -> Result<(), RealtimeError> {
        Err(RealtimeError::Unsupported)
    }

    pub fn current() -> Option<(i32, i32)> {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_priority_outside_the_fifo_range_is_refused_before_asking_the_kernel() {
        assert_eq!(set_fifo_priority(0), Err(RealtimeError::Range(0)));
        assert_eq!(set_fifo_priority(100), Err(RealtimeError::Range(100)));
    }

    #[test]
    fn cpu_lists_parse_singles_and_ranges_and_name_what_is_wrong() {
        assert_eq!(parse_cpu_list("1"), Ok(vec![1]));
        assert_eq!(parse_cpu_list("3, 0-1,1"), Ok(vec![0, 1, 3]));
        assert!(parse_cpu_list("a").unwrap_err().contains("\"a\""));
        assert!(parse_cpu_list("2-1").unwrap_err().contains("backwards"));
        assert!(parse_cpu_list("4096").unwrap_err().contains("1024"));
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn affinity_is_inherited_by_threads_created_afterwards() {
        std::thread::spawn(|| {
            set_cpu_affinity(&[0]).expect("CPU 0 exists");
            let child = std::thread::spawn(|| {
                let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
                assert_eq!(unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) }, 0);
                (0..libc::CPU_SETSIZE as usize).filter(|&c| unsafe { libc::CPU_ISSET(c, &set) }).collect::<Vec<_>>()
            });
            assert_eq!(child.join().unwrap(), vec![0]);
        })
        .join()
        .unwrap();
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn fifo_is_inherited_by_threads_created_afterwards_or_refused_with_a_reason() {
        // Run in a fresh thread so that the test harness's own threads keep their policy.
        std::thread::spawn(|| match set_fifo_priority(5) {
            Ok(()) => {
                assert_eq!(current_policy(), Some((libc::SCHED_FIFO, 5)));
                let child = std::thread::spawn(current_policy).join().unwrap();
                assert_eq!(child, Some((libc::SCHED_FIFO, 5)), "a thread created afterwards inherits the policy");
            }
            Err(RealtimeError::Refused(reason)) => {
                // Unprivileged machine: the error must say why, and nothing changed.
                assert!(!reason.is_empty());
                assert_eq!(current_policy().map(|p| p.0), Some(libc::SCHED_OTHER));
            }
            Err(other) => panic!("unexpected error {other}"),
        })
        .join()
        .unwrap();
    }
}
