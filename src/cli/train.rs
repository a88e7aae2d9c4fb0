//! `preflab train` and `preflab eval`: policy runs on a relabeled dataset, and evaluation of a
//! run folder or a policy bundle with optional MCAP rollouts.

use super::reward::apply_sets;
use super::{print_json, progress_bar};
use crate::data::{self, Dataset, score};
use crate::envs;
use crate::learn::dtr::{DtrConfig, DtrTrainer, PRESETS};
use crate::learn::evaluate::{self, McapOptions};
use crate::learn::iql::{Iql, IqlConfig};
use crate::learn::run::{self, Learner, Lineage, RunEvent, RunOptions};
use crate::learn::td3bc::{Td3Bc, Td3BcConfig};
use crate::learn::trajectories::{ActionScale, Trajectories};
use crate::learn::transitions::Transitions;
use crate::nn::Backend;
use anyhow::{Context, bail};
use std::path::{Path, PathBuf};

/// Which learner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Algo {
    /// DTR: Decision Transformer + twin-Q n-step TD + dynamic coefficient, max-Q inference.
    Dtr,
    /// Pb-DT: the same Decision Transformer on behaviour cloning alone, one return target.
    Dt,
    /// Pb-TD3BC: TD3+BC (CORL settings).
    Td3bc,
    /// Pb-IQL: Implicit Q-Learning (CORL settings).
    Iql,
}

/// Which reward the policy learns from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RewardSource {
    /// The dataset's `rewards` (after `preflab relabel`: the learned reward).
    Dataset,
    /// The environment's reward (the oracle run): `infos/ground_truth_rewards` of a
    /// relabeled file, else `rewards`.
    GroundTruth,
}

/// `preflab train`
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// Learner.
    #[arg(long, value_enum, default_value = "dtr")]
    algo: Algo,
    /// The (relabeled) dataset.
    #[arg(long)]
    dataset: PathBuf,
    /// Environment for periodic evaluation and action bounds (default: the dataset's task, if
    /// it is a built-in environment).
    #[arg(long)]
    env: Option<String>,
    /// Gradient steps (default: the preset's, 50000).
    #[arg(long)]
    steps: Option<usize>,
    /// Seed of initialization, batches, dropout.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The run folder; an existing run with the same settings resumes.
    #[arg(long)]
    out: PathBuf,
    /// d4rl-paper (the authors' chunks and schedules) or episodes (real episodes, schedules
    /// scaled to --steps). Default: episodes for built-in environments, d4rl-paper otherwise.
    #[arg(long)]
    preset: Option<String>,
    /// A JSON file of config fields (see `DtrConfig`), applied over the preset.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override one config field, NAME=VALUE (repeatable), e.g. `--set context_len=10`.
    #[arg(long = "set", value_name = "NAME=VALUE")]
    sets: Vec<String>,
    /// Reward to learn from.
    #[arg(long, value_enum, default_value = "dataset")]
    reward: RewardSource,
    /// The label file behind the reward, recorded in the lineage.
    #[arg(long)]
    labels: Option<PathBuf>,
    /// The reward model behind the reward, recorded in the lineage.
    #[arg(long)]
    reward_model: Option<String>,
    /// Evaluate every this many steps (default: steps / 10; 0: never).
    #[arg(long)]
    eval_every: Option<usize>,
    /// Episodes per evaluation.
    #[arg(long, default_value_t = 10)]
    eval_episodes: usize,
    /// First environment seed of each evaluation.
    #[arg(long, default_value_t = 1_000_000)]
    eval_seed: u64,
    /// Checkpoint every this many steps (default: the evaluation interval).
    #[arg(long)]
    checkpoint_every: Option<usize>,
    /// Log the losses every this many steps.
    #[arg(long, default_value_t = 10)]
    log_every: usize,
    /// Device (flex, ndarray, wgpu, cuda).
    #[arg(long)]
    device: Option<Backend>,
    /// Print the run summary as JSON.
    #[arg(long)]
    json: bool,
}

/// `preflab eval`
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// A run folder (its last policy) or a policy bundle.
    #[arg(long)]
    policy: PathBuf,
    /// With a run folder: the best evaluation's policy instead of the last.
    #[arg(long)]
    best: bool,
    /// Environment.
    #[arg(long)]
    env: String,
    /// Episodes.
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Seed of episode 0 (episode e uses seed + e).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Write one MCAP file per episode and an index.json into this folder.
    #[arg(long)]
    mcap: Option<PathBuf>,
    /// Device.
    #[arg(long, default_value = "flex")]
    device: Backend,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// SHA-256 of a file, hex.
pub fn sha256_file(path: &Path) -> anyhow::Result<String> {
    crate::data::sha256_file(path).with_context(|| format!("{}", path.display()))
}

/// The dataset with the chosen reward in `rewards`.
fn with_reward(mut ds: Dataset, source: RewardSource) -> anyhow::Result<Dataset> {
    if source == RewardSource::GroundTruth
        && let Some(gt) = ds.infos.remove("ground_truth_rewards")
    {
        ds.rewards = Some(gt.data);
    }
    if ds.rewards.is_none() {
        bail!(
            "the dataset has no rewards: relabel it with `preflab relabel` first (or pass --reward ground-truth)"
        );
    }
    Ok(ds)
}

/// The environment to evaluate in: `--env`, else the dataset's task when it is built in.
fn env_for(ds: &Dataset, env: Option<String>) -> anyhow::Result<Option<String>> {
    if let Some(e) = env {
        envs::make(&e).with_context(|| format!("--env {e}"))?;
        return Ok(Some(e));
    }
    Ok(ds.task.clone().filter(|t| envs::ENV_NAMES.contains(&t.as_str())))
}

/// `base` with the fields of a JSON file, then `--set` overrides.
fn overlay<T: serde::Serialize + serde::de::DeserializeOwned>(
    base: T,
    file: Option<&Path>,
    sets: &[String],
) -> anyhow::Result<T> {
    let mut c = base;
    if let Some(p) = file {
        let text = std::fs::read_to_string(p).with_context(|| format!("config {}", p.display()))?;
        let fields: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("config {}", p.display()))?;
        let mut v = serde_json::to_value(&c)?;
        for (k, x) in fields.as_object().context("a config file is a JSON object")? {
            if v.get(k).is_none() {
                bail!("config {}: no such field {k}", p.display());
            }
            v[k] = x.clone();
        }
        c = serde_json::from_value(v).with_context(|| format!("config {}", p.display()))?;
    }
    apply_sets(c, sets)
}

/// Builds the resolved config: preset, then --config, then --steps/--seed/--device, then --set.
fn resolve_config(args: &TrainArgs, env: Option<&str>) -> anyhow::Result<DtrConfig> {
    let max_steps =
        env.map(|e| envs::make(e).map(|x| x.spec().max_episode_steps)).transpose()?.unwrap_or(1000);
    let preset =
        args.preset.clone().unwrap_or_else(|| if env.is_some() { "episodes" } else { "d4rl-paper" }.into());
    if !PRESETS.contains(&preset.as_str()) {
        bail!("--preset {preset}: unknown; one of {}", PRESETS.join(", "));
    }
    let steps = args.steps.unwrap_or(50_000);
    let mut c = DtrConfig::preset(&preset, steps, max_steps).map_err(anyhow::Error::msg)?;
    if args.algo == Algo::Dt {
        c = c.as_plain_dt();
    }
    c.steps = steps;
    c.seed = args.seed;
    if let Some(d) = args.device {
        c.device = d;
    }
    let c = overlay(c, args.config.as_deref(), &args.sets)?;
    c.validate().map_err(|e| anyhow::anyhow!("config: {e}"))?;
    Ok(c)
}

/// `preflab train`
pub fn train(args: TrainArgs) -> anyhow::Result<()> {
    if args.preset.is_some() && matches!(args.algo, Algo::Td3bc | Algo::Iql) {
        bail!("--preset applies to dtr and dt; td3bc and iql take --config/--set");
    }
    let ds = data::load(&args.dataset).with_context(|| format!("loading {}", args.dataset.display()))?;
    let env = env_for(&ds, args.env.clone())?;
    let scale = match &env {
        Some(e) => {
            let spec = envs::make(e)?.spec().clone();
            if spec.action_space.dim() != ds.act_dim() || spec.observation_space.dim() != ds.obs_dim() {
                bail!(
                    "--env {e} has {} observation and {} action dimensions, the dataset {} and {}",
                    spec.observation_space.dim(),
                    spec.action_space.dim(),
                    ds.obs_dim(),
                    ds.act_dim()
                );
            }
            ActionScale::from_bounds(&spec.action_space.low, &spec.action_space.high)
        }
        None => None,
    };
    let reward_model = args.reward_model.clone().or_else(|| match args.reward {
        RewardSource::GroundTruth => Some("ground-truth".into()),
        RewardSource::Dataset => None,
    });
    let ds = with_reward(ds, args.reward)?;
    let bad_data = |e: String| anyhow::anyhow!("{}: {e}", args.dataset.display());
    let mut learner: Box<dyn Learner> = match args.algo {
        Algo::Dtr | Algo::Dt => {
            let config = resolve_config(&args, env.as_deref())?;
            let data = Trajectories::build(
                &ds,
                config.segmentation,
                config.chunk_len,
                config.action_clip as f32,
                scale,
            )
            .map_err(bad_data)?;
            Box::new(DtrTrainer::new(config, data).map_err(anyhow::Error::msg)?)
        }
        Algo::Td3bc => {
            let mut c = Td3BcConfig { seed: args.seed, ..Default::default() };
            c.steps = args.steps.unwrap_or(c.steps);
            c.device = args.device.unwrap_or(c.device);
            let c = overlay(c, args.config.as_deref(), &args.sets)?;
            let data = Transitions::build(&ds, scale, 1e-3, c.action_clip as f32).map_err(bad_data)?;
            Box::new(
                Td3Bc::new(c, data, &ds.episode_returns().unwrap_or_default()).map_err(anyhow::Error::msg)?,
            )
        }
        Algo::Iql => {
            let mut c = IqlConfig { seed: args.seed, ..Default::default() };
            c.steps = args.steps.unwrap_or(c.steps);
            c.device = args.device.unwrap_or(c.device);
            let c = overlay(c, args.config.as_deref(), &args.sets)?;
            let data = Transitions::build(&ds, scale, 1e-3, c.action_clip as f32).map_err(bad_data)?;
            Box::new(
                Iql::new(c, data, &ds.episode_returns().unwrap_or_default()).map_err(anyhow::Error::msg)?,
            )
        }
    };
    let total = learner.total_steps();
    let lineage = Lineage {
        dataset: args.dataset.display().to_string(),
        dataset_sha256: sha256_file(&args.dataset)?,
        labels_sha256: args.labels.as_deref().map(sha256_file).transpose()?,
        reward_model,
    };
    let eval_every = args.eval_every.filter(|e| *e > 0).unwrap_or((total / 10).max(1));
    let opts = RunOptions {
        out: args.out.clone(),
        score: env.as_deref().and_then(score::reference),
        env: if args.eval_every == Some(0) { None } else { env },
        eval_every,
        eval_episodes: args.eval_episodes,
        eval_seed: args.eval_seed,
        checkpoint_every: args.checkpoint_every.unwrap_or(eval_every),
        log_every: args.log_every,
        lineage,
        algo: format!("{:?}", args.algo).to_lowercase(),
    };
    let bar = progress_bar(total as u64, &format!("train {}", opts.algo));
    let mut on_event = |e: &RunEvent| match e {
        RunEvent::Resumed(s) => {
            bar.set_position(*s as u64);
            bar.println(format!("resuming {} from step {s}", args.out.display()));
        }
        RunEvent::Step(l) => {
            let step = l["step"].as_u64().unwrap_or(0);
            bar.set_position(step + 1);
            if step % 50 == 0 {
                let f = |k: &str| l[k].as_f64().map_or(String::new(), |v| format!(" {k} {v:.4}"));
                bar.set_message(format!(
                    "train {}{}{}{}{}",
                    opts.algo,
                    f("bc"),
                    f("q"),
                    f("critic"),
                    f("actor")
                ));
            }
        }
        RunEvent::Eval { step, report } => bar.println(format!(
            "step {step}: return {:.2} ± {:.2}, normalized {}",
            report.return_mean,
            report.return_std,
            report.normalized_score_mean.map_or("n/a".into(), |s| format!("{s:.1}"))
        )),
    };
    let summary = run::run(learner.as_mut(), &opts, &mut on_event, &|| false).map_err(anyhow::Error::msg)?;
    bar.finish_and_clear();
    if args.json {
        return print_json(&summary);
    }
    eprintln!(
        "trained {} steps in {:.1}s ({:.2} steps/s); last {}, best {}; policy in {}",
        summary.steps,
        summary.seconds,
        summary.steps_per_second,
        summary
            .last
            .as_ref()
            .and_then(|p| p.normalized_score_mean)
            .map_or("n/a".into(), |s| format!("{s:.1}")),
        summary
            .best
            .as_ref()
            .and_then(|p| p.normalized_score_mean)
            .map_or("n/a".into(), |s| format!("{s:.1}")),
        args.out.join("policy").display()
    );
    Ok(())
}

/// `preflab eval`
pub fn eval(args: EvalArgs) -> anyhow::Result<()> {
    let (mut policy, bundle) =
        run::load_policy(&args.policy, args.best, args.device).map_err(anyhow::Error::msg)?;
    let spec = envs::make(&args.env).with_context(|| format!("--env {}", args.env))?.spec().clone();
    if spec.observation_space.dim() != bundle.obs_dim || spec.action_space.dim() != bundle.act_dim {
        bail!(
            "--env {} has {} observation and {} action dimensions, the policy {} and {}",
            args.env,
            spec.observation_space.dim(),
            spec.action_space.dim(),
            bundle.obs_dim,
            bundle.act_dim
        );
    }
    let mcap = args.mcap.as_deref().map(|dir| McapOptions {
        dir,
        policy: format!("{} ({}, {} steps)", args.policy.display(), bundle.algo, bundle.steps),
    });
    let report = evaluate::evaluate(
        &args.env,
        policy.as_mut(),
        args.episodes,
        args.seed,
        score::reference(&args.env),
        mcap,
    )
    .map_err(anyhow::Error::msg)?;
    if args.json {
        let returns: Vec<f64> = report.results.iter().map(|r| r.r#return).collect();
        let seeds: Vec<u64> = report.results.iter().map(|r| r.seed).collect();
        return print_json(&serde_json::json!({
            "env": report.env,
            "episodes": report.episodes,
            "return_mean": report.return_mean,
            "return_std": report.return_std,
            "normalized_score_mean": report.normalized_score_mean,
            "normalized_score_std": report.normalized_score_std,
            "returns": returns,
            "seeds": seeds,
            "results": report.results,
            "steps_per_second": report.steps_per_second,
            "seconds_per_action": report.seconds_per_action,
            "mcap": args.mcap,
        }));
    }
    eprintln!(
        "{} episodes: return {:.2} ± {:.2}, normalized {}",
        report.episodes,
        report.return_mean,
        report.return_std,
        report.normalized_score_mean.map_or("n/a".into(), |s| format!("{s:.1}"))
    );
    Ok(())
}
