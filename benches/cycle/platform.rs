//! What the machine does to a 2 ms cycle by itself, measured beside the sets.
//!
//! [`StallProbe`]: one thread per CPU, pinned to it and (when the kernel allows)
//! SCHED_FIFO at 99, sleeping [`PROBE_PERIOD`] in a loop. Such a thread can only wake late
//! when its CPU was not running the guest at all (the hypervisor gave the vCPU away) or
//! was in interrupt context; every late wake-up of at least [`STALL_THRESHOLD`] is kept as
//! a [`Stall`] (the shorter ones from [`SHORT_STALL_THRESHOLD`] on, apart). A deadline miss of the set that overlaps a stall is then the platform's,
//! not the software's — and the fraction of *all* cycles that overlap one says how often
//! that happens by chance.
//!
//! [`CpuUse`]: CPU time (utime + stime) and context switches of a process, from /proc, to
//! show what each role costs per cycle.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long each probe thread sleeps per round, unless `--probe-period` says otherwise.
pub const PROBE_PERIOD: Duration = Duration::from_micros(500);
/// A wake-up at least this late (beyond the sleep) is a stall.
pub const STALL_THRESHOLD: Duration = Duration::from_micros(500);
/// A wake-up at least this late is kept too, as a shorter stall: a stall that begins
/// while a probe thread sleeps delays its wake-up by less than its length, so with the
/// 500 µs sleep only those of 1 ms or more are sure to show as ≥ 500 µs, while every one
/// of 650 µs or more shows as ≥ 150 µs.
pub const SHORT_STALL_THRESHOLD: Duration = Duration::from_micros(150);

/// One late wake-up of a probe thread.
#[derive(Debug, Clone, Copy)]
pub struct Stall {
    pub cpu: usize,
    /// When the thread should have woken.
    pub from: Instant,
    /// How much later it woke.
    pub length: Duration,
}

impl Stall {
    fn until(&self) -> Instant {
        self.from + self.length
    }
}

/// The probe threads; stopped and joined on drop.
pub struct StallProbe {
    stalls: Arc<Mutex<Vec<Stall>>>,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
    /// Whether there are probe threads and every one got SCHED_FIFO 99 (else the stalls include the guest's
    /// own scheduling delays and say nothing certain about the platform).
    pub fifo: bool,
}

impl StallProbe {
    /// No probe threads: no stalls are seen (`--no-probe`, to show what the probe costs).
    pub fn off() -> StallProbe {
        StallProbe { stalls: Default::default(), stop: Default::default(), threads: Vec::new(), fifo: false }
    }

    /// Probe threads sleeping `period` per round: a stall of length L that begins while
    /// one sleeps delays its wake-up by between L − `period` and L, so the shorter the
    /// period, the surer a stall shows at its length (at `period`'s cost in wake-ups).
    pub fn start(period: Duration) -> StallProbe {
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        let stalls = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let (tx, rx) = std::sync::mpsc::channel();
        let threads = (0..cpus)
            .map(|cpu| {
                let (stalls, stop, tx) = (stalls.clone(), stop.clone(), tx.clone());
                std::thread::spawn(move || {
                    let pinned = strata_runtime::realtime::set_cpu_affinity(&[cpu]).is_ok();
                    let fifo = strata_runtime::realtime::set_fifo_priority(99).is_ok();
                    let _ = tx.send(pinned && fifo);
                    while !stop.load(Ordering::Relaxed) {
                        let before = Instant::now();
                        std::thread::sleep(period);
                        let late = before.elapsed().saturating_sub(period);
                        if late >= SHORT_STALL_THRESHOLD {
                            stalls.lock().unwrap().push(Stall { cpu, from: before + period, length: late });
                        }
                    }
                })
            })
            .collect();
        let fifo = (0..cpus).all(|_| rx.recv().unwrap_or(false));
        StallProbe { stalls, stop, threads, fifo }
    }

    /// The stalls (≥ [`SHORT_STALL_THRESHOLD`]) that overlap `[from, to]`; those of
    /// [`STALL_THRESHOLD`] or more are what the bench calls stalls.
    pub fn between(&self, from: Instant, to: Instant) -> Vec<Stall> {
        self.stalls.lock().unwrap().iter().filter(|s| s.until() >= from && s.from <= to).copied().collect()
    }
}

impl Drop for StallProbe {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// How many of `stalls` each CPU had, as "cpu0 3, cpu1 5".
pub fn per_cpu(stalls: &[Stall]) -> String {
    let mut counts = std::collections::BTreeMap::new();
    for s in stalls {
        *counts.entry(s.cpu).or_insert(0usize) += 1;
    }
    counts.iter().map(|(cpu, n)| format!("cpu{cpu} {n}")).collect::<Vec<_>>().join(", ")
}

/// Whether any of `stalls` overlaps `[from, to]`.
pub fn overlaps(stalls: &[Stall], from: Instant, to: Instant) -> bool {
    stalls.iter().any(|s| s.until() >= from && s.from <= to)
}

/// Stolen time of the whole machine so far (ms): the `steal` column of /proc/stat, which
/// the guest kernel fills from the hypervisor's accounting in 10 ms ticks.
pub fn steal_ms() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let cpu = stat.lines().find(|l| l.starts_with("cpu "))?;
    let steal: f64 = cpu.split_whitespace().nth(8)?.parse().ok()?;
    Some(steal * 1000.0 / clock_ticks_per_second())
}

fn clock_ticks_per_second() -> f64 {
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if hz > 0 {
        hz as f64
    } else {
        100.0
    }
}

/// CPU time and context switches of one process so far.
#[derive(Debug, Clone, Copy, Default)]
pub struct CpuUse {
    pub cpu_s: f64,
    pub switches: u64,
}

impl CpuUse {
    /// Reads /proc/PID/stat (utime + stime of every thread, exited ones included) and the
    /// context switches of the threads alive now; `None` once the process is gone.
    pub fn of(pid: u32) -> Option<CpuUse> {
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
        // Fields after the command name in parentheses (which may hold spaces).
        let rest = &stat[stat.rfind(')')? + 2..];
        let fields: Vec<&str> = rest.split_whitespace().collect();
        let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
        let mut switches = 0;
        for task in std::fs::read_dir(format!("/proc/{pid}/task")).ok()?.flatten() {
            let Ok(status) = std::fs::read_to_string(task.path().join("status")) else { continue };
            for line in status.lines() {
                if let Some(v) = line
                    .strip_prefix("voluntary_ctxt_switches:")
                    .or_else(|| line.strip_prefix("nonvoluntary_ctxt_switches:"))
                {
                    switches += v.trim().parse::<u64>().unwrap_or(0);
                }
            }
        }
        Some(CpuUse { cpu_s: ticks / clock_ticks_per_second(), switches })
    }

    /// (CPU µs, context switches) per cycle from `self` (earlier) to `later`.
    pub fn per_cycle(&self, later: &CpuUse, cycles: u64) -> (f64, f64) {
        let n = cycles.max(1) as f64;
        ((later.cpu_s - self.cpu_s).max(0.0) * 1e6 / n, later.switches.saturating_sub(self.switches) as f64 / n)
    }
}
