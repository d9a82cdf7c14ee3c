//! One rule for answering a repeated State, shared by the estimator and the combiner.
//!
//! A lockstep hardware republishes State(k) every 50 ms while it waits for the cycle to
//! close (docs/ARCHITECTURE.md §2). Every node answers such a repeat again with the answer
//! it gave, byte for byte: the combiner takes a bit-identical contribution as a repeat and
//! a different one as a second publisher with the same id, and a component that started
//! late still finds the answer. [`Answered`] holds the last State seq answered and that
//! answer; each node says once what it does with an older seq ([`Older`]). The task does
//! not store its answer: it computes a repeat anew from its current inputs, which gives the
//! same bytes unless a Constraint arrived in between (then the newer input is taken up).

/// What a node does with a State whose seq is below the last one it answered.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Older {
    /// Answer it anew: the hardware started over (the combiner; the task does the same).
    StartOver,
    /// Leave it unanswered: the answers are one function of the States in seq order (the
    /// estimator, whose estimate integrates the path).
    Ignore,
}

/// How a State stands against the last answer given.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Seen {
    /// Not answered yet: compute its answer.
    New,
    /// The State last answered, again: send the same answer.
    Repeat,
    /// Older than the last answer, and the node leaves such States alone.
    Ignored,
}

/// What [`Answered::answer`] did with one State.
#[derive(Debug, PartialEq)]
pub enum Answer<'a, M> {
    /// A State not answered before: its answer, just computed.
    New(&'a M),
    /// The State last answered: the answer it got then.
    Repeat(&'a M),
    /// No answer: an older State the node ignores, or the computation gave none.
    None,
}

impl<'a, M> Answer<'a, M> {
    /// The message to send, new or repeated.
    pub fn message(&self) -> Option<&'a M> {
        match *self {
            Answer::New(m) | Answer::Repeat(m) => Some(m),
            Answer::None => None,
        }
    }
}

/// The last State seq a node answered and its answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Answered<M> {
    older: Older,
    last: Option<(u64, M)>,
}

impl<M> Answered<M> {
    /// Nothing answered yet; `older` says what becomes of a State older than the last answer.
    pub fn new(older: Older) -> Self {
        Answered { older, last: None }
    }

    /// The last seq answered and its answer.
    pub fn last(&self) -> Option<(u64, &M)> {
        self.last.as_ref().map(|(seq, m)| (*seq, m))
    }

    /// How State `seq` stands against the last answer.
    pub fn seen(&self, seq: u64) -> Seen {
        match &self.last {
            Some((last, _)) if seq == *last => Seen::Repeat,
            Some((last, _)) if seq < *last && self.older == Older::Ignore => Seen::Ignored,
            _ => Seen::New,
        }
    }

    /// The answer given to `seq`, when `seq` is the State last answered.
    pub fn repeat(&self, seq: u64) -> Option<&M> {
        match &self.last {
            Some((last, m)) if *last == seq => Some(m),
            _ => None,
        }
    }

    /// Keeps `answer` as the answer to State `seq` (a node whose answer is computed later
    /// than the State arrives, the combiner's, records it when it is sent).
    pub fn record(&mut self, seq: u64, answer: M) -> &M {
        &self.last.insert((seq, answer)).1
    }

    /// The whole rule: a repeat gets the answer it got before, an ignored older State none,
    /// any other State `compute()`, kept as the answer to `seq` unless it is `None`.
    pub fn answer(&mut self, seq: u64, compute: impl FnOnce() -> Option<M>) -> Answer<'_, M> {
        match self.seen(seq) {
            Seen::Repeat => Answer::Repeat(&self.last.as_ref().expect("a repeat has a last answer").1),
            Seen::Ignored => Answer::None,
            Seen::New => match compute() {
                Some(m) => Answer::New(self.record(seq, m)),
                None => Answer::None,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use strata_schemas::{encode, Command};

    fn command(seq: u64, x: f64) -> Command {
        Command { seq, q_v: vec![x, -x, 0.1 + x], qdot_v: vec![x / 3.0, 0.0, -x], combiner_id: "main".into() }
    }

    #[test]
    fn a_repeat_gets_the_identical_bytes_without_computing_again() {
        let mut a = Answered::new(Older::StartOver);
        let first = encode(a.answer(7, || Some(command(7, 0.25))).message().expect("computed"));
        assert_eq!(first, encode(&command(7, 0.25)));
        let mut computed = false;
        let again = a.answer(7, || {
            computed = true;
            Some(command(7, 99.0))
        });
        assert!(matches!(again, Answer::Repeat(_)), "{again:?}");
        assert_eq!(encode(again.message().unwrap()), first, "byte-identical");
        assert!(!computed, "a repeat is not computed again");
        assert_eq!(encode(a.repeat(7).unwrap()), first);
        assert_eq!(a.repeat(6), None);
    }

    #[test]
    fn a_new_seq_computes_and_becomes_the_last_answer() {
        let mut a = Answered::new(Older::Ignore);
        assert_eq!(a.seen(0), Seen::New);
        assert!(matches!(a.answer(0, || Some(command(0, 1.0))), Answer::New(c) if *c == command(0, 1.0)));
        assert!(matches!(a.answer(3, || Some(command(3, 2.0))), Answer::New(c) if *c == command(3, 2.0)));
        assert_eq!(a.last(), Some((3, &command(3, 2.0))));
        assert_eq!(a.seen(3), Seen::Repeat);
        assert_eq!(a.seen(4), Seen::New);
    }

    #[test]
    fn an_older_seq_is_ignored_or_answered_anew_as_the_node_says() {
        let mut ignore = Answered::new(Older::Ignore);
        ignore.answer(5, || Some(command(5, 1.0)));
        let mut computed = false;
        let older = ignore.answer(4, || {
            computed = true;
            Some(command(4, 1.0))
        });
        assert_eq!(older, Answer::None);
        assert!(!computed, "an ignored State is not computed");
        assert_eq!(ignore.last(), Some((5, &command(5, 1.0))), "the last answer stays");

        // The hardware started over: State 0 after State 5 is a new State.
        let mut restart = Answered::new(Older::StartOver);
        restart.answer(5, || Some(command(5, 1.0)));
        assert_eq!(restart.seen(0), Seen::New);
        assert!(matches!(restart.answer(0, || Some(command(0, 2.0))), Answer::New(c) if *c == command(0, 2.0)));
        assert_eq!(restart.last(), Some((0, &command(0, 2.0))));
        assert_eq!(restart.seen(5), Seen::New, "the old run's answer is forgotten");
    }

    #[test]
    fn no_answer_keeps_the_previous_one_and_the_state_is_tried_again() {
        let mut a = Answered::new(Older::StartOver);
        a.answer(1, || Some(command(1, 1.0)));
        assert_eq!(a.answer(2, || None), Answer::None);
        assert_eq!(a.last(), Some((1, &command(1, 1.0))));
        assert_eq!(a.seen(2), Seen::New, "a State that got no answer is computed when it comes again");
        assert_eq!(a.seen(1), Seen::Repeat);
    }

    #[test]
    fn an_answer_recorded_later_is_repeated_like_a_computed_one() {
        let mut a = Answered::new(Older::StartOver);
        assert_eq!(a.repeat(9), None);
        a.record(9, command(9, 0.5));
        assert_eq!(a.repeat(9).map(encode), Some(encode(&command(9, 0.5))));
        assert!(matches!(a.answer(9, || None), Answer::Repeat(_)));
    }
}
