//! The learning core's one error type: what can stop a teacher, a sampler, a trainer, a run,
//! an evaluation or a pipeline step. Each variant carries what a caller needs to act on it
//! (the setting, the file, the step), so the job runner and the CLI map by variant instead of
//! reading messages.

use std::path::{Path, PathBuf};

/// Why a learning step stopped.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The caller asked to stop (a run has checkpointed first, so it resumes from there).
    #[error("cancelled")]
    Cancelled,
    /// A setting, a spec or the data cannot be trained on; the message names which.
    #[error("{0}")]
    Invalid(String),
    /// A file of the run (checkpoint, bundle, metrics, model) could not be read or written,
    /// or does not hold what it should.
    #[error("{}: {problem}", path.display())]
    File {
        /// The file or folder.
        path: PathBuf,
        /// What failed.
        problem: String,
    },
    /// A loss stopped being a finite number.
    #[error(
        "training diverged at step {step}: the {loss} loss is not a finite number \
         (a learning rate, η or reward scale too large?)"
    )]
    Diverged {
        /// The steps done when the losses stopped being finite.
        step: usize,
        /// The first such loss, by name.
        loss: String,
    },
    /// An environment failed while evaluating (a Gymnasium worker died, a step timed out).
    #[error("environment: {0}")]
    Env(String),
    /// A dataset or label file could not be read.
    #[error(transparent)]
    Data(#[from] crate::data::Error),
    /// A network could not be built or placed on its device.
    #[error(transparent)]
    Nn(#[from] crate::nn::Error),
}

/// Result of the learning core.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// [`Error::File`] from anything that displays (an I/O error, a parse error).
    pub fn file(path: &Path, problem: impl std::fmt::Display) -> Error {
        Error::File { path: path.to_path_buf(), problem: problem.to_string() }
    }

    /// [`Error::Invalid`] from a message.
    pub fn invalid(message: impl Into<String>) -> Error {
        Error::Invalid(message.into())
    }
}
