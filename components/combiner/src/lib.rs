//! # strata-combiner
//!
//! The combiner: every cycle, the newest valid contribution of every live subtask,
//! stacked by priority and combined by eq. 26 (default) or eq. 27, q_v integrated and a
//! Command published (the cycle and its messages: docs/ARCHITECTURE.md §2, §4).
//!
//! [`machine`] is the whole logic as a pure, deterministic state machine; [`node`] is the
//! thin zenoh shell around it (`strata combiner`), run by strata-runtime's `NodeShell` like
//! every callback-driven node.

pub mod machine;
pub mod node;
pub mod refusals;

pub use machine::{Combined, Combiner, Config, Refusal};
pub use refusals::RefusalCounts;
