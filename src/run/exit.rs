//! The exit codes of `flexvln` (documented in docs/getting-started.md, "Exit codes"). `eval`,
//! `sweep` and `merge` say with them what happened, so a script can tell "done" from "go on
//! later" from "fix something first":
//!
//! | code | meaning | what to do |
//! |---|---|---|
//! | 0 | every selected episode has an outcome (recorded and scored) | nothing |
//! | 1 | an error: bad input, config or environment, an output refused, a write failed | fix it; nothing was run, or the run stopped |
//! | 2 | the command line itself is wrong (clap) | see `--help` |
//! | 3 | incomplete: every episode was tried, some failed on infrastructure (not recorded; `failures.jsonl`); for `merge`: selected episodes are in no run | `--resume` (for merge: finish the shards) |
//! | 4 | stopped by the circuit breaker (an outage) | `--resume` once it is over |
//! | 5 | stopped by the budget | `--resume` with a higher `--max-usd` |
//! | 6 | stopped by a fatal provider error (bad key, no quota, unknown model, shared limiter gone) | fix it, then `--resume` |
//! | 130 | stopped by SIGINT (gracefully; a second one exits at once) | `--resume` |
//! | 141 | stdout was closed (`… \| head`): the command ended quietly | nothing |
//! | 143 | stopped by SIGTERM (gracefully; a second one exits at once) | `--resume` |
//!
//! So a script retries an outage until the run is done, and stops on anything a retry
//! cannot fix:
//!
//! ```sh
//! flexvln eval --config exp.toml --out runs/x; rc=$?
//! while [ $rc -eq 3 ] || [ $rc -eq 4 ]; do sleep 60; flexvln eval --resume runs/x; rc=$?; done
//! ```

use super::prepare::{RunEnd, StopCause};

pub const SUCCESS: u8 = 0;
pub const ERROR: u8 = 1;
pub const USAGE: u8 = 2;
pub const INCOMPLETE: u8 = 3;
pub const BREAKER: u8 = 4;
pub const BUDGET: u8 = 5;
pub const FATAL: u8 = 6;
pub const BROKEN_PIPE: u8 = 141;

/// The exit code of a run (or a sweep) that ended this way.
pub fn code(end: &RunEnd) -> u8 {
    match end {
        RunEnd::Complete => SUCCESS,
        RunEnd::Incomplete { .. } => INCOMPLETE,
        RunEnd::Stopped(cause) => stop_code(cause),
    }
}

/// The exit code of a stop.
pub fn stop_code(cause: &StopCause) -> u8 {
    match cause {
        StopCause::Budget(_) => BUDGET,
        StopCause::Fatal(_) => FATAL,
        StopCause::Breaker { .. } => BREAKER,
        StopCause::Signal(n) => (128 + n).clamp(0, 255) as u8,
        StopCause::Write(_) => ERROR,
    }
}
