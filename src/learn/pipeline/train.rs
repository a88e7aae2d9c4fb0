//! Training a policy from files: the spec (algorithm, dataset, reward source, steps, preset,
//! config overlay), the resolved config each learner gets, and the run (`run::run`) around it.

use super::{load_dataset, overlay};
use crate::data::{self, Dataset, score};
use crate::envs;
use crate::learn::dtr::{DtrConfig, DtrTrainer, PRESETS};
use crate::learn::iql::{Iql, IqlConfig};
use crate::learn::run::{self, Learner, Lineage, RunEvent, RunOptions, RunSummary};
use crate::learn::td3bc::{Td3Bc, Td3BcConfig};
use crate::learn::trajectories::{ActionScale, Trajectories};
use crate::learn::transitions::Transitions;
use crate::learn::{Error, Result};
use crate::nn::Backend;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use std::path::PathBuf;

/// Which learner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Algo {
    /// DTR: Decision Transformer + twin-Q n-step TD + dynamic coefficient, max-Q inference.
    #[default]
    Dtr,
    /// Pb-DT: the same Decision Transformer on behaviour cloning alone, one return target.
    Dt,
    /// Pb-TD3BC: TD3+BC (CORL settings).
    Td3bc,
    /// Pb-IQL: Implicit Q-Learning (CORL settings).
    Iql,
}

impl Algo {
    /// Every learner, in the order forms list them.
    pub const ALL: [Algo; 4] = [Algo::Dtr, Algo::Dt, Algo::Td3bc, Algo::Iql];

    /// The name in specs, run folders and bundles (`dtr`, `dt`, `td3bc`, `iql`).
    pub fn name(self) -> &'static str {
        match self {
            Algo::Dtr => "dtr",
            Algo::Dt => "dt",
            Algo::Td3bc => "td3bc",
            Algo::Iql => "iql",
        }
    }
}

impl std::str::FromStr for Algo {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        Algo::ALL
            .into_iter()
            .find(|a| a.name() == s)
            .ok_or_else(|| Error::Invalid(format!("unknown algo {s:?}; one of dtr, dt, td3bc, iql")))
    }
}

/// Which reward the policy learns from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RewardSource {
    /// The dataset's `rewards` (after relabeling: the learned reward).
    #[default]
    Dataset,
    /// The environment's reward (the oracle run): `infos/ground_truth_rewards` of a
    /// relabeled file, else `rewards`.
    GroundTruth,
}

impl std::str::FromStr for RewardSource {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        serde_json::from_value(Value::String(s.into()))
            .map_err(|_| Error::Invalid(format!("unknown reward source {s:?}; one of dataset, ground-truth")))
    }
}

/// Train (or resume) a policy run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainSpec {
    /// Learner.
    pub algo: Algo,
    /// The (relabeled) dataset.
    pub dataset: PathBuf,
    /// Environment for evaluation and action bounds (default: the dataset's task when built in).
    #[serde(default)]
    pub env: Option<String>,
    /// Gradient steps (default 50000).
    #[serde(default)]
    pub steps: Option<usize>,
    /// Seed of initialization, batches, dropout.
    #[serde(default)]
    pub seed: u64,
    /// The run folder; an existing run with the same settings resumes.
    pub out: PathBuf,
    /// DTR/DT preset: `d4rl-paper` or `episodes` (default: episodes for built-in environments).
    #[serde(default)]
    pub preset: Option<String>,
    /// Config fields over the preset (DTR/DT) or the learner's defaults (TD3+BC, IQL).
    #[serde(default)]
    pub config: Map<String, Value>,
    /// `NAME=VALUE` overrides after `config`.
    #[serde(default)]
    pub sets: Vec<String>,
    /// Reward to learn from.
    #[serde(default)]
    pub reward: RewardSource,
    /// Provenance beyond the dataset (label set, reward version, normalization); the dataset
    /// fields are filled in by [`train_policy`].
    #[serde(default)]
    pub lineage: Lineage,
    /// Evaluate every this many steps (default: steps / 10; 0: never).
    #[serde(default)]
    pub eval_every: Option<usize>,
    /// Episodes per evaluation.
    #[serde(default = "ten")]
    pub eval_episodes: usize,
    /// First environment seed of each evaluation.
    #[serde(default = "eval_seed")]
    pub eval_seed: u64,
    /// Checkpoint every this many steps (default: the evaluation interval).
    #[serde(default)]
    pub checkpoint_every: Option<usize>,
    /// Log the losses every this many steps.
    #[serde(default = "ten")]
    pub log_every: usize,
    /// Device (default: the config's).
    #[serde(default)]
    pub device: Option<Backend>,
}

pub(super) fn ten() -> usize {
    10
}
pub(super) fn eval_seed() -> u64 {
    1_000_000
}

impl TrainSpec {
    /// A spec with the defaults for everything but what must be said.
    pub fn new(algo: Algo, dataset: PathBuf, out: PathBuf) -> TrainSpec {
        serde_json::from_value(serde_json::json!({"algo": algo, "dataset": dataset, "out": out}))
            .expect("algo, dataset and out deserialize with the defaults")
    }
}

/// The environment to evaluate in: `env`, else the dataset's task when it is built in.
pub(super) fn env_for(ds: &Dataset, env: Option<&str>) -> Result<Option<String>> {
    if let Some(e) = env {
        envs::spec_of(e).map_err(|err| Error::Invalid(format!("env {e}: {err}")))?;
        return Ok(Some(e.to_string()));
    }
    Ok(ds.task.clone().filter(|t| envs::is_env_name(t)))
}

/// The resolved config of a learner as JSON: what [`train_policy`] will train with (a form
/// shows it as the defaults; `run.json` records it).
pub fn resolve_config(spec: &TrainSpec, env: Option<&str>) -> Result<Value> {
    let v = match spec.algo {
        Algo::Dtr | Algo::Dt => serde_json::to_value(dtr_config(spec, env)?),
        Algo::Td3bc => serde_json::to_value(td3bc_config(spec)?),
        Algo::Iql => serde_json::to_value(iql_config(spec)?),
    };
    Ok(v.expect("configs serialize"))
}

/// The choices of each config field that takes one of a few names (an enum: `selection`,
/// `eta_schedule`, `device`, ...), found by asking the config itself: a field set to a name
/// no variant has is refused by serde with the list (`unknown variant ..., expected `argmax`
/// or `softmax``), so the list cannot drift from the enums. Free-text fields are left out.
pub fn config_choices(spec: &TrainSpec, env: Option<&str>) -> Vec<(String, Vec<String>)> {
    let Ok(Value::Object(defaults)) = resolve_config(spec, env) else { return Vec::new() };
    let mut out = Vec::new();
    for (name, value) in &defaults {
        if !value.is_string() {
            continue;
        }
        let mut probe = spec.clone();
        probe.config.insert(name.clone(), Value::String("\u{1}".into()));
        let Err(e) = resolve_config(&probe, env) else { continue };
        let message = e.to_string();
        let Some((_, expected)) = message.split_once("expected ") else { continue };
        let names: Vec<String> = expected.split('`').skip(1).step_by(2).map(str::to_string).collect();
        if !names.is_empty() {
            out.push((name.clone(), names));
        }
    }
    out
}

/// What [`train_policy`] would train `spec` with, as `run.json` records it (the dataset is
/// read only when the environment must come from its task; a named environment is not made,
/// so this needs neither the dataset nor Python).
pub fn resolved_config(spec: &TrainSpec) -> Result<Value> {
    let env = match &spec.env {
        Some(e) => Some(e.clone()),
        None => env_for(&load_dataset(&spec.dataset)?, None)?,
    };
    resolve_config(spec, env.as_deref())
}

/// The preset a DTR or DT run gets when none is named: `cpu` for a built-in environment on a
/// CPU device, `episodes` for one on a GPU, `d4rl-paper` for other data.
pub fn default_preset(env: Option<&str>, device: Option<Backend>) -> &'static str {
    match (env, device.unwrap_or_default()) {
        (None, _) => "d4rl-paper",
        (Some(_), Backend::Flex | Backend::Ndarray) => "cpu",
        (Some(_), _) => "episodes",
    }
}

/// The steps a run trains for when none are asked for: the preset's for DTR and DT (10k for
/// `cpu`, 50k for the others), 50k for TD3+BC and IQL.
pub fn default_steps(algo: Algo, preset: Option<&str>, env: Option<&str>, device: Option<Backend>) -> usize {
    match algo {
        Algo::Dtr | Algo::Dt => {
            crate::learn::dtr::preset_steps(preset.unwrap_or_else(|| default_preset(env, device)))
        }
        Algo::Td3bc | Algo::Iql => 50_000,
    }
}

/// Preset, then the learner's flags (steps, seed, device), then `config`, then `sets`.
pub(super) fn dtr_config(spec: &TrainSpec, env: Option<&str>) -> Result<DtrConfig> {
    let max_steps = env
        .map(|e| envs::spec_of(e).map(|x| x.max_episode_steps))
        .transpose()
        .map_err(|e| Error::Invalid(e.to_string()))?
        .unwrap_or(1000);
    let preset = spec.preset.clone().unwrap_or_else(|| default_preset(env, spec.device).into());
    if !PRESETS.contains(&preset.as_str()) {
        return Err(Error::Invalid(format!("preset {preset:?}: unknown; one of {}", PRESETS.join(", "))));
    }
    let steps = spec.steps.unwrap_or_else(|| crate::learn::dtr::preset_steps(&preset));
    let mut c = DtrConfig::preset(&preset, steps, max_steps)?;
    if spec.algo == Algo::Dt {
        c = c.as_plain_dt();
    }
    c.steps = steps;
    c.seed = spec.seed;
    if let Some(d) = spec.device {
        c.device = d;
    }
    let c = overlay(c, &spec.config, &spec.sets)?;
    c.validate().map_err(|e| Error::Invalid(format!("config: {e}")))?;
    Ok(c)
}

pub(super) fn td3bc_config(spec: &TrainSpec) -> Result<Td3BcConfig> {
    let mut c = Td3BcConfig { seed: spec.seed, ..Default::default() };
    c.steps = spec.steps.unwrap_or(c.steps);
    c.device = spec.device.unwrap_or(c.device);
    let c = overlay(c, &spec.config, &spec.sets)?;
    c.validate().map_err(|e| Error::Invalid(format!("config: {e}")))?;
    Ok(c)
}

pub(super) fn iql_config(spec: &TrainSpec) -> Result<IqlConfig> {
    let mut c = IqlConfig { seed: spec.seed, ..Default::default() };
    c.steps = spec.steps.unwrap_or(c.steps);
    c.device = spec.device.unwrap_or(c.device);
    let c = overlay(c, &spec.config, &spec.sets)?;
    c.validate().map_err(|e| Error::Invalid(format!("config: {e}")))?;
    Ok(c)
}

/// The dataset with the chosen reward in `rewards`.
pub(super) fn with_reward(mut ds: Dataset, source: RewardSource) -> Result<Dataset> {
    if source == RewardSource::GroundTruth
        && let Some(gt) = ds.infos.remove("ground_truth_rewards")
    {
        ds.rewards = Some(gt.data);
    }
    if ds.rewards.is_none() {
        return Err(Error::Invalid(
            "the dataset has no rewards: relabel it first (or learn from the ground truth)".into(),
        ));
    }
    Ok(ds)
}

/// Trains (or resumes) the run of `spec` to its last step; `progress` sees every step and
/// evaluation. On cancel the run checkpoints and returns [`Error::Cancelled`]; started again
/// with the same spec it continues from there.
pub fn train_policy(
    spec: &TrainSpec,
    progress: &mut dyn FnMut(&RunEvent),
    cancel: &dyn Fn() -> bool,
) -> Result<RunSummary> {
    if spec.preset.is_some() && matches!(spec.algo, Algo::Td3bc | Algo::Iql) {
        return Err(Error::Invalid(
            "a preset applies to dtr and dt; td3bc and iql take config fields".into(),
        ));
    }
    let ds = load_dataset(&spec.dataset)?;
    let env = env_for(&ds, spec.env.as_deref())?;
    let scale = match &env {
        Some(e) => {
            let spec_env = envs::spec_of(e).map_err(|err| Error::Invalid(err.to_string()))?;
            if spec_env.action_space.dim() != ds.act_dim() || spec_env.observation_space.dim() != ds.obs_dim()
            {
                return Err(Error::Invalid(format!(
                    "env {e} has {} observation and {} action dimensions, the dataset {} and {}",
                    spec_env.observation_space.dim(),
                    spec_env.action_space.dim(),
                    ds.obs_dim(),
                    ds.act_dim()
                )));
            }
            ActionScale::from_bounds(&spec_env.action_space.low, &spec_env.action_space.high)
        }
        None => None,
    };
    let ds = with_reward(ds, spec.reward)?;
    // What the data does not allow is said of the dataset file.
    let bad_data = |e: Error| match e {
        Error::Invalid(m) => Error::file(&spec.dataset, m),
        e => e,
    };
    let mut learner: Box<dyn Learner> = match spec.algo {
        Algo::Dtr | Algo::Dt => {
            let config = dtr_config(spec, env.as_deref())?;
            let data = Trajectories::build(
                &ds,
                config.segmentation,
                config.chunk_len,
                config.action_clip as f32,
                scale,
            )
            .map_err(bad_data)?;
            Box::new(DtrTrainer::new(config, data)?)
        }
        Algo::Td3bc => {
            let c = td3bc_config(spec)?;
            let data = Transitions::build(&ds, scale, 1e-3, c.action_clip as f32).map_err(bad_data)?;
            Box::new(Td3Bc::new(c, data, &ds.episode_returns().unwrap_or_default())?)
        }
        Algo::Iql => {
            let c = iql_config(spec)?;
            let data = Transitions::build(&ds, scale, 1e-3, c.action_clip as f32).map_err(bad_data)?;
            let task = crate::learn::iql::Task {
                name: env.clone().or_else(|| ds.task.clone()),
                max_episode_steps: match &env {
                    Some(e) => {
                        envs::spec_of(e).map_err(|err| Error::Invalid(err.to_string()))?.max_episode_steps
                    }
                    None => 1000,
                },
            };
            Box::new(Iql::new(c, data, &ds.episode_returns().unwrap_or_default(), &task)?)
        }
    };
    let total = learner.total_steps();
    let mut lineage = spec.lineage.clone();
    lineage.dataset = spec.dataset.display().to_string();
    lineage.dataset_sha256 = data::sha256_file(&spec.dataset).map_err(|e| Error::file(&spec.dataset, e))?;
    if spec.reward == RewardSource::GroundTruth && lineage.reward_model.is_none() {
        lineage.reward_model = Some("ground-truth".into());
    }
    lineage.preflab_version = env!("CARGO_PKG_VERSION").into();
    let eval_every = spec.eval_every.filter(|e| *e > 0).unwrap_or((total / 10).max(1));
    let opts = RunOptions {
        out: spec.out.clone(),
        score: env.as_deref().and_then(score::reference),
        env: if spec.eval_every == Some(0) { None } else { env },
        eval_every,
        eval_episodes: spec.eval_episodes,
        eval_seed: spec.eval_seed,
        checkpoint_every: spec.checkpoint_every.filter(|c| *c > 0).unwrap_or(eval_every),
        log_every: spec.log_every,
        lineage,
        algo: spec.algo.name().into(),
    };
    run::run(learner.as_mut(), &opts, progress, cancel)
}
