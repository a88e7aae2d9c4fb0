//! Offline datasets: the in-memory [`Dataset`] of episodes, D4RL's q-learning row view, the
//! D4RL HDF5 layout (read and write), Minari datasets (read), behaviour-policy generation for
//! the built-in environments, normalized scores, and preference labels (preflab's JSON Lines
//! and Uni-RLHF's pickle triples).

pub mod d4rl;
mod dataset;
pub mod generate;
mod hdf5_read;
pub use hdf5_read::MAX_TOTAL_BYTES;
pub mod labels;
pub mod minari;
pub mod pickle;
pub mod score;
pub mod uni_rlhf;

pub use dataset::{
    Dataset, DatasetInfo, Episode, Matrix, MetaValue, NO_TIMEOUTS, QLearningView, SourceFormat,
};

use std::path::{Path, PathBuf};

/// Errors of the data layer. Every message names the file and, where there is one, the key.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The file could not be opened, read or written.
    #[error("dataset {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not HDF5 at all.
    #[error("dataset {path}: not an HDF5 file (no HDF5 signature found)")]
    NotHdf5 {
        /// The file.
        path: PathBuf,
    },
    /// The HDF5 library refused the file: truncated, corrupted, or an unsupported feature.
    #[error("dataset {path}: cannot read HDF5{}: {detail}", key_suffix(.key))]
    Hdf5 {
        /// The file.
        path: PathBuf,
        /// The key being read, if any.
        key: Option<String>,
        /// What the HDF5 reader said.
        detail: String,
    },
    /// A required key is absent.
    #[error("dataset {path}: missing key {key:?}{}", hint_suffix(.hint))]
    MissingKey {
        /// The file.
        path: PathBuf,
        /// The key.
        key: String,
        /// What to do about it, if anything is known.
        hint: Option<String>,
    },
    /// A key holds data of the wrong shape, type or value.
    #[error("dataset {path}: key {key:?}: {problem}")]
    BadKey {
        /// The file.
        path: PathBuf,
        /// The key.
        key: String,
        /// What is wrong.
        problem: String,
    },
    /// An environment could not be made or stepped (unknown name, bad state).
    #[error(transparent)]
    Env(#[from] crate::envs::Error),
    /// The read was stopped (a cancel or a shutdown) before it finished.
    #[error("dataset {path}: the read was stopped before it finished")]
    Cancelled {
        /// The file.
        path: PathBuf,
    },
    /// A generation or loading option is out of range.
    #[error("{0}")]
    Config(String),
    /// Something about the file as a whole is wrong (a dataset, or a label file).
    #[error("{path}: {problem}")]
    Invalid {
        /// The file (or `<memory>`).
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
}

fn key_suffix(key: &Option<String>) -> String {
    key.as_ref().map(|k| format!(" key {k:?}")).unwrap_or_default()
}

fn hint_suffix(hint: &Option<String>) -> String {
    hint.as_ref().map(|h| format!(" ({h})")).unwrap_or_default()
}

/// Result type of the data layer.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Which on-disk layout a path holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// A flat D4RL file.
    D4rl,
    /// A Minari dataset (directory with `data/main_data.hdf5`, or that file).
    Minari,
}

/// Guesses the layout of `path`: a directory or a file whose root holds `episode_*` groups is
/// Minari, any other HDF5 file D4RL.
pub fn detect_layout(path: &Path) -> Result<Layout> {
    if path.is_dir() {
        return Ok(Layout::Minari);
    }
    let file = hdf5_read::open(path)?;
    let groups = file.root().groups().map_err(|e| hdf5_read::hdf5_err(path, None, e))?;
    if groups.iter().any(|g| g.starts_with("episode_")) { Ok(Layout::Minari) } else { Ok(Layout::D4rl) }
}

/// Loads a D4RL file or a Minari dataset, whichever `path` holds; its arrays may take at
/// most [`MAX_TOTAL_BYTES`] in all.
pub fn load(path: &Path) -> Result<Dataset> {
    load_within(path, hdf5_read::MAX_TOTAL_BYTES)
}

/// [`load`] with `max_bytes` as the most its arrays may declare in all (as float32), checked
/// before each array is read.
pub fn load_within(path: &Path, max_bytes: u64) -> Result<Dataset> {
    hdf5_read::with_total_budget(max_bytes, || match detect_layout(path)? {
        Layout::D4rl => d4rl::read(path),
        Layout::Minari => minari::read(path),
    })
}

/// [`load_within`] that stops, with [`Error::Cancelled`], within an array's read of `stop`
/// being set (a cancelled job, a shutdown).
pub fn load_until(
    path: &Path,
    max_bytes: u64,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> Result<Dataset> {
    hdf5_read::with_stop(stop, || load_within(path, max_bytes))
}

/// SHA-256 of a file, hex (dataset hashes in lineage and in the app's dataset rows).
pub fn sha256_file(path: &Path) -> std::io::Result<String> {
    use sha2::{Digest, Sha256};
    use std::io::Read;
    let mut f = std::fs::File::open(path)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(format!("{:x}", h.finalize()))
}
