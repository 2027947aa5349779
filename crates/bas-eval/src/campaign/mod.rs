//! Evaluation campaigns: tasks x conditions x arms x seeds x episodes of the frozen carrier, its
//! chunks calibrated by an arm (a mode, optionally with its own checkpoint). Episodes are appended
//! to `episodes.jsonl` as they finish, so a killed campaign resumes where it stopped: an episode
//! is counted once, by its key, and a torn last line is dropped and run again.
//!
//! The summary follows the paper's protocol: Break(clean) is the CLEAN task's success under the
//! break instruction; every break episode is New, Old or Other/timeout; binary rates carry
//! Wilson 95% score intervals.

mod plan;
mod store;
mod summary;

pub use plan::*;
pub use store::*;
pub use summary::*;

#[cfg(test)]
mod tests;
