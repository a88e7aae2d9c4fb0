//! Learning: scripted teachers, query samplers, the reward ensemble and relabeling (DTR's
//! phase I), the policies (DTR in `dtr`, the Pb-DT/Pb-IQL/Pb-TD3BC baselines), their training
//! loop with checkpoints and bundles (`run`), evaluation, and the pipeline that ties them to
//! files (`pipeline`). Synchronous library code: it takes configs and data, reports progress
//! through a callback, and knows no HTTP or SQL.

pub mod bias_map;
pub mod bundle;
pub mod checkpoint;
pub mod dtr;
mod error;
pub mod evaluate;
pub mod iql;
pub mod mutations;
pub mod optim;
pub mod pipeline;
pub mod relabel;
pub mod reward;
pub mod run;
pub mod samplers;
pub mod td3bc;
pub mod teachers;
pub mod trajectories;
pub mod transitions;

pub use error::{Error, Result};

/// The most memory one training run may be estimated to need (16 GiB). Each config's
/// `validate` estimates its run (weights with their Adam moments, targets and gradients, plus
/// one step's activations kept for the backward pass) and refuses one above this, so a size
/// that passes each field's own check cannot take the process down by asking for terabytes.
pub const MAX_TRAINING_BYTES: f64 = 16.0 * (1u64 << 30) as f64;

/// `Err` naming the estimate when `bytes` is above [`MAX_TRAINING_BYTES`].
pub(crate) fn check_training_memory(bytes: f64, what: &str) -> Result<()> {
    if bytes.is_finite() && bytes <= MAX_TRAINING_BYTES {
        return Ok(());
    }
    Err(Error::Invalid(format!(
        "{what} would need about {:.1} GiB to train, above the {:.0} GiB a run may use: make it smaller",
        bytes / (1u64 << 30) as f64,
        MAX_TRAINING_BYTES / (1u64 << 30) as f64
    )))
}

/// Bytes of an MLP's training state: `depth` hidden layers of `hidden` (weights, gradients,
/// two Adam moments and a target copy: 5 floats a weight) and `batch` rows of activations
/// (about 4 floats per unit per row, kept for backward).
pub(crate) fn mlp_training_bytes(hidden: usize, depth: usize, batch: usize, copies: usize) -> f64 {
    let (h, d, b) = (hidden as f64, depth.max(1) as f64, batch as f64);
    let weights = d * h * h + 2.0 * h;
    copies as f64 * 4.0 * (5.0 * weights + 4.0 * b * h * d)
}
