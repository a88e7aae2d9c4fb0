//! Gymnasium environments through a Python worker: `gym:<id>` (`gym:Hopper-v4`,
//! `gym:AdroitHandPen-v1`) wherever a built-in environment name is accepted.
//!
//! preflab starts `python -c <worker.py> <id> <n>` (the worker's source is compiled in, so
//! the binary needs no files beside it; the interpreter is `PREFLAB_PYTHON`, else `python3`)
//! and exchanges binary frames with it over its stdin and stdout; the protocol is described at
//! the top of `worker.py`. A worker holds a batch of `n` environments ([`GymBatch`]); a
//! [`GymEnv`] is a batch of one behind the [`Env`] trait.
//!
//! Failures are named: Python missing (which interpreter, how to set another), a package
//! missing (which, and the pip line), an unknown id, and a worker that died (its exit status
//! and the end of its stderr). Every reply's size is checked against what the request must
//! produce before anything is allocated. The worker dies with preflab: it exits at EOF on its
//! stdin, Linux kills it when preflab dies (`PR_SET_PDEATHSIG`), and dropping the handle kills it.

mod batch;
mod draw;
mod env;
mod protocol;
mod worker;

pub use batch::GymBatch;
pub use draw::{DrawPool, Drawing};
pub use env::GymEnv;
pub use protocol::{BatchStep, GeomInfo, GymInfo};

/// The prefix that marks a Gymnasium environment id.
pub const PREFIX: &str = "gym:";

/// The worker's source, run with `python -c`.
pub(super) const WORKER_SOURCE: &str = include_str!("worker.py");

/// The most environments one worker runs.
pub const MAX_BATCH: usize = 256;

/// The most bytes of the worker's description (its first reply).
pub(super) const MAX_INFO_BYTES: usize = 16 << 20;

/// The most bytes of an error message from the worker.
pub(super) const MAX_ERROR_BYTES: usize = 1 << 20;

/// The most states one geometry request may carry.
pub const MAX_DRAW_ROWS: usize = 20_000;

/// How much of the worker's stderr is kept for error messages.
pub(super) const STDERR_TAIL: usize = 4096;

/// Whether `id` has the form of a Gymnasium id: 1 to 200 letters, digits and `-_/:.` (what a
/// worker is started with; a newline, a space or a path never reaches Python).
pub fn is_valid_id(id: &str) -> bool {
    !id.is_empty() && id.len() <= 200 && id.chars().all(|c| c.is_ascii_alphanumeric() || "-_/:.".contains(c))
}

/// The Python interpreter that runs workers: `PREFLAB_PYTHON`, else `python3`.
pub fn python() -> String {
    std::env::var("PREFLAB_PYTHON").unwrap_or_else(|_| "python3".into())
}
