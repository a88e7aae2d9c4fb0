//! Evaluating a saved policy bundle from files: the spec and the call into `learn::evaluate`.

use crate::data::score;
use crate::envs;
use crate::learn::evaluate::{self, EvalReport, McapOptions};
use crate::learn::{Error, Result};
use crate::nn::Backend;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Evaluate a run's policy (or a bundle) for some episodes, optionally logging MCAP.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalSpec {
    /// A run folder (its last policy) or a policy bundle.
    pub policy: PathBuf,
    /// With a run folder: the best evaluation's policy instead of the last.
    #[serde(default)]
    pub best: bool,
    /// Environment.
    pub env: String,
    /// Episodes.
    pub episodes: usize,
    /// Seed of episode 0 (episode e uses seed + e).
    #[serde(default)]
    pub seed: u64,
    /// Write `episode-NNNN.mcap` and `index.json` here.
    #[serde(default)]
    pub mcap: Option<PathBuf>,
    /// How the rollout files name the policy (default: `policy` as given; the server names
    /// the run by its path in the data folder, never the server's own path).
    #[serde(default)]
    pub policy_name: Option<String>,
    /// Device.
    #[serde(default)]
    pub device: Backend,
}

/// The largest number of episodes one evaluation may ask for.
pub const MAX_EVAL_EPISODES: usize = 1000;

/// Runs the evaluation of `spec`.
pub fn evaluate(spec: &EvalSpec, cancel: &dyn Fn() -> bool) -> Result<EvalReport> {
    if !(1..=MAX_EVAL_EPISODES).contains(&spec.episodes) {
        return Err(Error::Invalid(format!("episodes {}: must be 1 to {MAX_EVAL_EPISODES}", spec.episodes)));
    }
    let (mut policy, bundle) = crate::learn::bundle::load_policy(&spec.policy, spec.best, spec.device)?;
    let s = envs::spec_of(&spec.env).map_err(|e| Error::Invalid(format!("env {}: {e}", spec.env)))?;
    if s.observation_space.dim() != bundle.obs_dim || s.action_space.dim() != bundle.act_dim {
        return Err(Error::Invalid(format!(
            "env {} has {} observation and {} action dimensions, the policy {} and {}",
            spec.env,
            s.observation_space.dim(),
            s.action_space.dim(),
            bundle.obs_dim,
            bundle.act_dim
        )));
    }
    if cancel() {
        return Err(Error::Cancelled);
    }
    let mcap = spec.mcap.as_deref().map(|dir| McapOptions {
        dir,
        policy: format!(
            "{} ({}, {} steps)",
            spec.policy_name.clone().unwrap_or_else(|| spec.policy.display().to_string()),
            bundle.algo,
            bundle.steps
        ),
    });
    evaluate::evaluate(
        &spec.env,
        policy.as_mut(),
        spec.episodes,
        spec.seed,
        score::reference(&spec.env),
        mcap,
    )
}
