//! The one concurrency pattern of the callback-driven nodes (task, estimator, combiner).
//!
//! Every input is handled inside the zenoh callback that brought it, under one lock on
//! the node's state, and the answer is published from there: a hop to another thread
//! costs a context switch per cycle, and those, not the math, are most of a node's CPU
//! (the README's cycle benchmark; docs/ARCHITECTURE.md §8). The main thread does only the
//! timed work (a wait that times out, Status) and ends the node cleanly: inputs
//! undeclared, the answer under way finished, then the liveliness token withdrawn, then
//! the session closed — so that nothing is answered after the token is gone.

use crate::Exit;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;
use strata_bus::{AliveToken, Bus, BusError, Keys, Liveliness, Received, Role, Subscription};
use strata_schemas::Message;

/// A node's state while it runs; `None` once the node has ended (a callback still under
/// way in zenoh then does nothing).
struct Slot<S> {
    state: Option<S>,
    /// The first failure of a callback (a publish that failed): the node ends with it.
    failed: Option<Exit>,
}

type Shared<S> = Arc<Mutex<Slot<S>>>;

/// Runs `handler` on the node's state unless the node has ended, keeping its first failure.
fn handle<S, T>(shared: &Shared<S>, input: T, handler: impl FnOnce(&mut S, T) -> Result<(), Exit>) {
    let mut slot = shared.lock().expect("node state");
    let Some(state) = slot.state.as_mut() else { return };
    if let Err(e) = handler(state, input) {
        slot.failed.get_or_insert(e);
    }
}

/// A node's session, its inputs, its liveliness token and its state `S`, shared between
/// the zenoh callbacks (which answer) and the main thread (timed work); see the module
/// docs. Declare inputs and the token in the order the node's contract needs, then call
/// [`NodeShell::run_until_stopped`].
pub struct NodeShell<S> {
    bus: Bus,
    stop: Arc<AtomicBool>,
    shared: Shared<S>,
    inputs: Vec<Subscription>,
    token: Option<AliveToken>,
    /// Whether ending the node closes the session (not when other nodes of the process
    /// share it: their owner closes it once all have ended).
    owns_session: bool,
}

impl<S: Send + 'static> NodeShell<S> {
    /// A shell around `state` on `bus`, ending when `stop` is set ([`crate::stop_flag`]).
    pub fn new(bus: Bus, stop: Arc<AtomicBool>, state: S) -> Self {
        NodeShell { bus, stop, shared: Arc::new(Mutex::new(Slot { state: Some(state), failed: None })), inputs: Vec::new(), token: None, owns_session: true }
    }

    /// A shell like [`NodeShell::new`] on a session other nodes of this process share
    /// (a clone of their [`Bus`]): ending it undeclares its inputs and withdraws its token
    /// but leaves the session open for the others.
    pub fn sharing(bus: Bus, stop: Arc<AtomicBool>, state: S) -> Self {
        NodeShell { owns_session: false, ..NodeShell::new(bus, stop, state) }
    }

    /// The session, for publishers and queries.
    pub fn bus(&self) -> &Bus {
        &self.bus
    }

    /// The key expressions of this robot.
    pub fn keys(&self) -> &Keys {
        self.bus.keys()
    }

    /// Handles every payload on `key` with `handler(state, received)` in the zenoh
    /// callback that brought it. An `Err` from the handler ends the node with it.
    pub fn subscribe<M, F>(&mut self, key: &str, handler: F) -> Result<(), BusError>
    where
        M: Message + Send + 'static,
        F: Fn(&mut S, Received<M>) -> Result<(), Exit> + Send + Sync + 'static,
    {
        let shared = self.shared.clone();
        let sub = self.bus.subscribe::<M, _>(key, move |r| handle(&shared, r, &handler))?;
        self.inputs.push(sub);
        Ok(())
    }

    /// [`NodeShell::subscribe`] with a size limit per key checked before decoding (see
    /// [`Bus::subscribe_with_limit`]).
    pub fn subscribe_with_limit<M, L, F>(&mut self, key: &str, limit: L, handler: F) -> Result<(), BusError>
    where
        M: Message + Send + 'static,
        L: Fn(&str) -> usize + Send + Sync + 'static,
        F: Fn(&mut S, Received<M>) -> Result<(), Exit> + Send + Sync + 'static,
    {
        let shared = self.shared.clone();
        let sub = self.bus.subscribe_with_limit::<M, _, _>(key, limit, move |r| handle(&shared, r, &handler))?;
        self.inputs.push(sub);
        Ok(())
    }

    /// Handles every appearance and disappearance of a component of `role` (see
    /// [`Bus::watch_alive`]) with `handler(state, liveliness)`, like [`NodeShell::subscribe`].
    pub fn watch_alive<F>(&mut self, role: Option<Role>, handler: F) -> Result<(), BusError>
    where
        F: Fn(&mut S, Liveliness) -> Result<(), Exit> + Send + Sync + 'static,
    {
        let shared = self.shared.clone();
        let sub = self.bus.watch_alive(role, move |l| handle(&shared, l, &handler))?;
        self.inputs.push(sub);
        Ok(())
    }

    /// Declares this node alive as `role`/`id` until it ends.
    pub fn declare_alive(&mut self, role: Role, id: &str) -> Result<(), BusError> {
        self.token = Some(self.bus.alive_token(role, id)?);
        Ok(())
    }

    /// Runs `timed(state)` on the main thread, under the same lock as the callbacks, until
    /// the stop flag is set; `timed` returns when it is due again. Ends the node cleanly
    /// (see the module docs) and returns its state; or the first failure, of `timed` or of
    /// a callback, after ending the node the same way.
    pub fn run_until_stopped(self, timed: impl FnMut(&mut S) -> Result<Instant, Exit>) -> Result<S, Exit> {
        self.run_until_stopped_then(timed, |_| Ok(()))
    }

    /// [`NodeShell::run_until_stopped`], with `last(state)` run once the inputs are
    /// undeclared and the answer under way has finished, while the token and the session
    /// still stand: what the node still has to say (the combiner's last TaskErrors). A
    /// failure of `last` is logged; the node ends all the same.
    pub fn run_until_stopped_then(
        self,
        mut timed: impl FnMut(&mut S) -> Result<Instant, Exit>,
        last: impl FnOnce(&mut S) -> Result<(), Exit>,
    ) -> Result<S, Exit> {
        let ended = loop {
            if self.stop.load(Ordering::SeqCst) {
                break Ok(());
            }
            let wake = {
                let mut slot = self.shared.lock().expect("node state");
                if let Some(e) = slot.failed.take() {
                    break Err(e);
                }
                match timed(slot.state.as_mut().expect("the node runs")) {
                    Ok(wake) => wake,
                    Err(e) => break Err(e),
                }
            };
            std::thread::sleep(wake.saturating_duration_since(Instant::now()));
        };
        let state = self.end(last);
        ended.map(|()| state)
    }

    /// Inputs undeclared; the answer under way finished (the lock) and no other one begun
    /// (the state taken); `last` said; then the token withdrawn and the session closed
    /// (when this node owns it).
    fn end(mut self, last: impl FnOnce(&mut S) -> Result<(), Exit>) -> S {
        self.inputs.clear();
        let mut state = self.shared.lock().expect("node state").state.take().expect("ended once");
        if let Err(e) = last(&mut state) {
            eprintln!("strata: ending the node: {e}");
        }
        drop(self.token.take());
        if !self.owns_session {
            return state;
        }
        if let Err(e) = self.bus.close() {
            eprintln!("strata: closing the session: {e}");
        }
        state
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::mpsc;
    use std::time::Duration;
    use strata_bus::{BusOptions, Publisher, SessionMode};
    use strata_schemas::Command;

    /// A session of its own (a peer that links to nobody), under a robot name no other
    /// test uses.
    fn lone_bus(robot: &str) -> Bus {
        Bus::open(&BusOptions::new(robot, SessionMode::Peer)).expect("a local session")
    }

    fn command(seq: u64) -> Command {
        Command { seq, q_v: vec![seq as f64], qdot_v: vec![0.0], combiner_id: "main".into() }
    }

    struct Echo {
        out: Publisher<Command>,
        seen: Vec<u64>,
        threads: Vec<std::thread::ThreadId>,
        timed: u64,
    }

    /// Puts `command(seq)` on `key` every 10 ms from another thread until `done` or 10 s.
    fn feed(input: Publisher<Command>, done: Arc<AtomicBool>) -> std::thread::JoinHandle<()> {
        std::thread::spawn(move || {
            let deadline = Instant::now() + Duration::from_secs(10);
            let mut seq = 1;
            while !done.load(Ordering::SeqCst) && Instant::now() < deadline {
                input.put(&command(seq)).unwrap();
                seq += 1;
                std::thread::sleep(Duration::from_millis(10));
            }
        })
    }

    #[test]
    fn inputs_are_answered_in_the_callback_and_the_state_comes_back_at_the_end() {
        let bus = lone_bus("runtime-test-echo");
        let (in_key, out_key) = ("strata/runtime-test-echo/test/in".to_owned(), "strata/runtime-test-echo/test/out".to_owned());
        let input = bus.publisher::<Command>(&in_key).unwrap();
        let (tx, rx) = mpsc::channel();
        let _answers = bus.subscribe::<Command, _>(&out_key, move |r| tx.send(r.message.unwrap()).unwrap()).unwrap();
        let echo = Echo { out: bus.publisher::<Command>(&out_key).unwrap(), seen: Vec::new(), threads: Vec::new(), timed: 0 };
        let stop = Arc::new(AtomicBool::new(false));
        let mut shell = NodeShell::new(bus, stop.clone(), echo);
        shell
            .subscribe::<Command, _>(&in_key, |e, r| {
                let c = r.message.expect("decodes");
                e.seen.push(c.seq);
                e.threads.push(std::thread::current().id());
                e.out.put(&Command { seq: c.seq * 10, ..c }).map_err(Exit::from)
            })
            .unwrap();
        shell.declare_alive(Role::Task, "echo").unwrap();
        let done = Arc::new(AtomicBool::new(false));
        let feeder = feed(input, done.clone());
        // Stop once an answer came and the timed work ran (on a busy machine the answer can
        // come before the main loop's first turn).
        let turns = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let turned = turns.clone();
        let stopper = std::thread::spawn(move || {
            let answer = rx.recv_timeout(Duration::from_secs(10)).expect("an answer within 10 s");
            let deadline = Instant::now() + Duration::from_secs(10);
            while turned.load(Ordering::SeqCst) == 0 && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(1));
            }
            done.store(true, Ordering::SeqCst);
            stop.store(true, Ordering::SeqCst);
            answer
        });
        let main = std::thread::current().id();
        let echo = shell
            .run_until_stopped(|e| {
                e.timed += 1;
                turns.fetch_add(1, Ordering::SeqCst);
                Ok(Instant::now() + Duration::from_millis(5))
            })
            .expect("a clean stop");
        let answer = stopper.join().unwrap();
        feeder.join().unwrap();
        assert_eq!(answer.seq % 10, 0, "{answer:?}");
        assert!(echo.seen.contains(&(answer.seq / 10)), "{:?} answered {}", echo.seen, answer.seq);
        assert!(echo.threads.iter().all(|t| *t != main), "answered on zenoh's thread, not the main one");
        assert!(echo.timed >= 1, "the timed work ran");
    }

    #[test]
    fn a_failing_callback_ends_the_node_with_its_failure() {
        let bus = lone_bus("runtime-test-fail");
        let key = "strata/runtime-test-fail/test/in".to_owned();
        let input = bus.publisher::<Command>(&key).unwrap();
        let mut shell = NodeShell::new(bus, Arc::new(AtomicBool::new(false)), 0u64);
        shell
            .subscribe::<Command, _>(&key, |n, _| {
                *n += 1;
                Err(Exit::Failure(format!("publish {n} failed")))
            })
            .unwrap();
        let done = Arc::new(AtomicBool::new(false));
        let feeder = feed(input, done.clone());
        let ended = shell.run_until_stopped(|_| Ok(Instant::now() + Duration::from_millis(5)));
        done.store(true, Ordering::SeqCst);
        feeder.join().unwrap();
        assert_eq!(ended.map(|_| ()), Err(Exit::Failure("publish 1 failed".into())), "the first failure wins");
    }

    #[test]
    fn a_failing_timed_step_ends_the_node_with_its_failure() {
        let shell = NodeShell::new(lone_bus("runtime-test-timed"), Arc::new(AtomicBool::new(false)), 0u64);
        let ended = shell.run_until_stopped(|n| {
            *n += 1;
            if *n == 3 {
                Err(Exit::Failure("Status not sent".into()))
            } else {
                Ok(Instant::now())
            }
        });
        assert_eq!(ended.map(|_| ()), Err(Exit::Failure("Status not sent".into())));
    }

    /// `last` runs once, on the node's state, after the timed work has stopped, and what it
    /// publishes goes out: the session still stands.
    #[test]
    fn the_last_word_goes_out_before_the_session_closes() {
        let bus = lone_bus("runtime-test-last");
        let out_key = "strata/runtime-test-last/test/out".to_owned();
        let (tx, rx) = mpsc::channel();
        let _said = bus.subscribe::<Command, _>(&out_key, move |r| tx.send(r.message.unwrap().seq).unwrap()).unwrap();
        let out = bus.publisher::<Command>(&out_key).unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let shell = NodeShell::new(bus, stop.clone(), (0u64, out));
        let (turns, _) = shell
            .run_until_stopped_then(
                |(turns, _)| {
                    *turns += 1;
                    if *turns == 3 {
                        stop.store(true, Ordering::SeqCst);
                    }
                    Ok(Instant::now() + Duration::from_millis(5))
                },
                |(turns, out)| out.put(&command(*turns + 1000)).map_err(Exit::from),
            )
            .expect("a clean stop");
        assert_eq!(turns, 3, "the timed work ran until the stop");
        assert_eq!(rx.recv_timeout(Duration::from_secs(5)), Ok(1003), "the last word went out, after the timed work");
    }

    #[test]
    fn a_callback_after_the_end_does_nothing() {
        let shared: Shared<Vec<u64>> = Arc::new(Mutex::new(Slot { state: Some(Vec::new()), failed: None }));
        handle(&shared, 1, |v, x| {
            v.push(x);
            Ok(())
        });
        assert_eq!(shared.lock().unwrap().state, Some(vec![1]));
        shared.lock().unwrap().state.take();
        let mut ran = false;
        handle(&shared, 2, |_, _| {
            ran = true;
            Err(Exit::Failure("late".into()))
        });
        assert!(!ran, "no answer after the end");
        assert_eq!(shared.lock().unwrap().failed, None);
    }
}
