//! The pipeline both front ends run: fit or fine-tune a reward ensemble, relabel a dataset,
//! train a policy, evaluate it. Each step is a serde spec (the CLI builds one from its flags,
//! an app job reads one from its payload), takes a progress sink and a cancel check, and
//! returns a typed [`Error`] (`Cancelled` included), so the CLI and the job worker share one
//! path from files to results.

use super::dtr::{DtrConfig, DtrTrainer, PRESETS};
use super::evaluate::{self, EvalReport, McapOptions};
use super::iql::{Iql, IqlConfig};
use super::relabel::{self, Normalization, RelabelReport};
use super::reward::{self, RewardConfig, RewardEnsemble, TrainReport};
use super::run::{self, Learner, Lineage, RunEvent, RunOptions, RunSummary};
use super::td3bc::{Td3Bc, Td3BcConfig};
use super::trajectories::{ActionScale, Trajectories};
use super::transitions::Transitions;
use crate::data::{self, Dataset, MetaValue, d4rl, labels, score};
use crate::envs;
use crate::learn::{Error, Result};
use crate::nn::Backend;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use std::path::{Path, PathBuf};

/// Config fields over `base`: first `fields` (a JSON object: a `--config` file, a form), then
/// `sets` (`NAME=VALUE`, the value read as JSON, else as a string). A name the config does
/// not have is refused with the list of those it has. The one overlay of every config.
pub fn overlay<T: Serialize + DeserializeOwned>(
    base: T,
    fields: &Map<String, Value>,
    sets: &[String],
) -> Result<T> {
    let mut v = serde_json::to_value(base).map_err(|e| Error::Invalid(format!("config: {e}")))?;
    let obj = v.as_object_mut().ok_or_else(|| Error::invalid("configs are JSON objects"))?;
    let unknown = |what: String, obj: &Map<String, Value>| {
        let names: Vec<&str> = obj.keys().map(|s| s.as_str()).collect();
        Error::Invalid(format!("{what}: no such field; fields: {}", names.join(", ")))
    };
    for (name, value) in fields {
        if !obj.contains_key(name) {
            return Err(unknown(format!("config field {name:?}"), obj));
        }
        obj.insert(name.clone(), value.clone());
    }
    for s in sets {
        let Some((name, value)) = s.split_once('=') else {
            return Err(Error::Invalid(format!("--set {s:?}: expected NAME=VALUE")));
        };
        if !obj.contains_key(name) {
            return Err(unknown(format!("--set {name}"), obj));
        }
        let parsed = serde_json::from_str(value).unwrap_or_else(|_| Value::String(value.to_string()));
        obj.insert(name.to_string(), parsed);
    }
    serde_json::from_value(v).map_err(|e| Error::Invalid(format!("config: {e}")))
}

/// A JSON file of config fields, for [`overlay`].
pub fn read_fields(path: &Path) -> Result<Map<String, Value>> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Error::Invalid(format!("config {}: {e}", path.display())))?;
    match serde_json::from_str(&text) {
        Ok(Value::Object(m)) => Ok(m),
        Ok(_) => Err(Error::Invalid(format!("config {}: a config file is a JSON object", path.display()))),
        Err(e) => Err(Error::Invalid(format!("config {}: {e}", path.display()))),
    }
}

fn load_dataset(path: &Path) -> Result<Dataset> {
    Ok(data::load(path)?)
}

// ---------------------------------------------------------------------------------------------
// Reward

/// Fit a reward ensemble from scratch, or fine-tune a saved one (incremental retraining).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RewardSpec {
    /// The dataset the labels refer to.
    pub dataset: PathBuf,
    /// preflab JSON Lines labels (skips are left out).
    pub labels: PathBuf,
    /// Output folder (`config.json` + `members.safetensors`).
    pub out: PathBuf,
    /// Config fields over [`RewardConfig`]'s defaults (a fine-tune keeps the saved model's
    /// architecture; only `seed` and `validation_fraction` apply).
    #[serde(default)]
    pub config: Map<String, Value>,
    /// `NAME=VALUE` overrides after `config`.
    #[serde(default)]
    pub sets: Vec<String>,
    /// Continue a saved model instead of fresh weights.
    #[serde(default)]
    pub fine_tune: Option<FineTuneSpec>,
}

/// How a fine-tune runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FineTuneSpec {
    /// The saved model to continue.
    pub init: PathBuf,
    /// Minibatch steps per member.
    pub steps: usize,
    /// Share of each minibatch replayed from `replay_labels`.
    pub replay: f64,
    /// Labels the saved model already learned (replayed so they are not forgotten); `labels`
    /// are then only the new ones.
    pub replay_labels: Option<PathBuf>,
    /// Stop early, as training from scratch does, once a pass over the new pairs has a mean
    /// training accuracy above the model's `stop_accuracy`; `steps` is then the most.
    #[serde(default)]
    pub early_stop: bool,
}

/// What [`fit_reward`] made.
#[derive(Debug, Clone, Serialize)]
pub struct RewardOutcome {
    /// The training report (held-out accuracy included).
    pub report: TrainReport,
    /// The config the model has.
    pub config: RewardConfig,
    /// Labels read (skips included).
    pub labels: usize,
}

/// Fits or fine-tunes the ensemble of `spec` and saves it in `spec.out`. Held-out pairs are
/// chosen by [`reward::holdout`], a split that depends only on each pair, so a fine-tune
/// never trains on a pair an earlier version was scored on.
pub fn fit_reward(
    spec: &RewardSpec,
    progress: &mut dyn FnMut(&reward::Progress),
    cancel: &dyn Fn() -> bool,
) -> Result<RewardOutcome> {
    let ds = load_dataset(&spec.dataset)?;
    let all = labels::read_jsonl(&spec.labels)?;
    labels::check_against(&all, &ds, &spec.labels)?;
    let cfg = overlay(RewardConfig::default(), &spec.config, &spec.sets)?;
    let (ensemble, report) = match &spec.fine_tune {
        None => reward::train(&cfg, &ds, &all, &mut |p| progress(&p), cancel)?,
        Some(ft) => {
            let prev = RewardEnsemble::load(&ft.init, None)?;
            let old = match &ft.replay_labels {
                Some(p) => {
                    let l = labels::read_jsonl(p)?;
                    labels::check_against(&l, &ds, p)?;
                    l
                }
                None => Vec::new(),
            };
            let run = reward::Retrain { steps: ft.steps, replay: ft.replay, early_stop: ft.early_stop };
            reward::fine_tune(
                &prev,
                cfg.seed,
                cfg.validation_fraction,
                &ds,
                &all,
                &old,
                run,
                &mut |p| progress(&p),
                cancel,
            )?
        }
    };
    if cancel() {
        return Err(Error::Cancelled);
    }
    ensemble.save(&spec.out, Some(&report))?;
    Ok(RewardOutcome { report, config: ensemble.config.clone(), labels: all.len() })
}

// ---------------------------------------------------------------------------------------------
// Relabel

/// Relabel a dataset with a saved ensemble and write it as D4RL HDF5.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RelabelSpec {
    /// The dataset to relabel.
    pub dataset: PathBuf,
    /// The saved reward model.
    pub reward: PathBuf,
    /// Eq. (10) ensemble normalization, or one of the alternatives.
    pub norm: Normalization,
    /// The D4RL file to write (replaced whole, atomically).
    pub out: PathBuf,
    /// Device (default: the one the model was trained on).
    #[serde(default)]
    pub device: Option<Backend>,
    /// Text written into the file's `metadata/` group (a lineage card, say).
    #[serde(default)]
    pub metadata: std::collections::BTreeMap<String, String>,
}

/// Relabels `spec.dataset` into `spec.out`.
pub fn relabel(spec: &RelabelSpec, cancel: &dyn Fn() -> bool) -> Result<RelabelReport> {
    let mut ds = load_dataset(&spec.dataset)?;
    let model = RewardEnsemble::load(&spec.reward, spec.device)?;
    let report = relabel::relabel(&mut ds, &model, spec.norm)?;
    for (k, v) in &spec.metadata {
        ds.metadata.insert(k.clone(), MetaValue::Text(v.clone()));
    }
    if cancel() {
        return Err(Error::Cancelled);
    }
    let precision = if matches!(ds.source, data::SourceFormat::D4rl { float64: true }) {
        d4rl::Precision::F64
    } else {
        d4rl::Precision::F32
    };
    let tmp = spec.out.with_extension("hdf5.tmp");
    d4rl::write(&ds, &tmp, precision)?;
    std::fs::rename(&tmp, &spec.out).map_err(|e| Error::file(&spec.out, e))?;
    Ok(report)
}

// ---------------------------------------------------------------------------------------------
// Train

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

fn ten() -> usize {
    10
}
fn eval_seed() -> u64 {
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
fn env_for(ds: &Dataset, env: Option<&str>) -> Result<Option<String>> {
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
            super::dtr::preset_steps(preset.unwrap_or_else(|| default_preset(env, device)))
        }
        Algo::Td3bc | Algo::Iql => 50_000,
    }
}

/// Preset, then the learner's flags (steps, seed, device), then `config`, then `sets`.
fn dtr_config(spec: &TrainSpec, env: Option<&str>) -> Result<DtrConfig> {
    let max_steps = env
        .map(|e| envs::spec_of(e).map(|x| x.max_episode_steps))
        .transpose()
        .map_err(|e| Error::Invalid(e.to_string()))?
        .unwrap_or(1000);
    let preset = spec.preset.clone().unwrap_or_else(|| default_preset(env, spec.device).into());
    if !PRESETS.contains(&preset.as_str()) {
        return Err(Error::Invalid(format!("preset {preset:?}: unknown; one of {}", PRESETS.join(", "))));
    }
    let steps = spec.steps.unwrap_or_else(|| super::dtr::preset_steps(&preset));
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

fn td3bc_config(spec: &TrainSpec) -> Result<Td3BcConfig> {
    let mut c = Td3BcConfig { seed: spec.seed, ..Default::default() };
    c.steps = spec.steps.unwrap_or(c.steps);
    c.device = spec.device.unwrap_or(c.device);
    let c = overlay(c, &spec.config, &spec.sets)?;
    c.validate().map_err(|e| Error::Invalid(format!("config: {e}")))?;
    Ok(c)
}

fn iql_config(spec: &TrainSpec) -> Result<IqlConfig> {
    let mut c = IqlConfig { seed: spec.seed, ..Default::default() };
    c.steps = spec.steps.unwrap_or(c.steps);
    c.device = spec.device.unwrap_or(c.device);
    let c = overlay(c, &spec.config, &spec.sets)?;
    c.validate().map_err(|e| Error::Invalid(format!("config: {e}")))?;
    Ok(c)
}

/// The dataset with the chosen reward in `rewards`.
fn with_reward(mut ds: Dataset, source: RewardSource) -> Result<Dataset> {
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
            let task = super::iql::Task {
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

// ---------------------------------------------------------------------------------------------
// Evaluate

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

mod docs {
    include!(concat!(env!("OUT_DIR"), "/config_docs.rs"));
}

/// What each config field of `algo`'s learner is: the field's doc comment, extracted at build
/// time, so a form explains a field in the words of the struct that defines it.
pub fn config_docs(algo: Algo) -> &'static [(&'static str, &'static str)] {
    match algo {
        Algo::Dtr | Algo::Dt => docs::DTR_DOCS,
        Algo::Td3bc => docs::TD3BC_DOCS,
        Algo::Iql => docs::IQL_DOCS,
    }
}

/// What each field of [`RewardConfig`] is.
pub fn reward_config_docs() -> &'static [(&'static str, &'static str)] {
    docs::REWARD_DOCS
}

/// The largest number of episodes one evaluation may ask for.
pub const MAX_EVAL_EPISODES: usize = 1000;

/// Runs the evaluation of `spec`.
pub fn evaluate(spec: &EvalSpec, cancel: &dyn Fn() -> bool) -> Result<EvalReport> {
    if !(1..=MAX_EVAL_EPISODES).contains(&spec.episodes) {
        return Err(Error::Invalid(format!("episodes {}: must be 1 to {MAX_EVAL_EPISODES}", spec.episodes)));
    }
    let (mut policy, bundle) = super::bundle::load_policy(&spec.policy, spec.best, spec.device)?;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overlay_applies_fields_then_sets_and_names_unknown_fields() {
        let base = RewardConfig::default();
        let mut fields = Map::new();
        fields.insert("members".into(), 5.into());
        let c = overlay(base.clone(), &fields, &["hidden=32".into(), "members=2".into()]).unwrap();
        assert_eq!((c.members, c.hidden), (2, 32));
        let mut bad = Map::new();
        bad.insert("memberz".into(), 5.into());
        let e = overlay(base.clone(), &bad, &[]).unwrap_err().to_string();
        assert!(e.contains("\"memberz\"") && e.contains("members"), "{e}");
        let e = overlay(base.clone(), &Map::new(), &["hidden".into()]).unwrap_err().to_string();
        assert!(e.contains("NAME=VALUE"), "{e}");
        let e = overlay(base, &Map::new(), &["hidden=wide".into()]).unwrap_err().to_string();
        assert!(e.contains("config:"), "{e}");
    }

    #[test]
    fn every_config_field_has_its_doc() {
        for algo in Algo::ALL {
            let spec = TrainSpec::new(algo, PathBuf::new(), PathBuf::new());
            let config = resolve_config(&spec, None).unwrap();
            let docs = config_docs(algo);
            for field in config.as_object().unwrap().keys() {
                let doc = docs.iter().find(|(f, _)| f == field).map(|(_, d)| *d);
                assert!(doc.is_some_and(|d| !d.is_empty()), "{algo:?}: field {field} has no doc");
            }
        }
        assert!(reward_config_docs().iter().any(|(f, d)| *f == "members" && d.contains("Ensemble")));
    }

    #[test]
    fn algo_names_round_trip() {
        for a in Algo::ALL {
            assert_eq!(a.name().parse::<Algo>().unwrap(), a);
            assert_eq!(serde_json::to_value(a).unwrap(), a.name());
        }
        assert!("ppo".parse::<Algo>().unwrap_err().to_string().contains("dtr"));
    }
}
