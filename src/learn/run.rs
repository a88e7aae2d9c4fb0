//! A training run on disk: the resolved configuration, a metrics log, periodic evaluation,
//! checkpoints that resume exactly, and policy bundles ([`super::bundle`]; the last and the best
//! apart).
//!
//! Run folder:
//! - `run.json`: algorithm, resolved config, lineage, and the summary once finished;
//! - `metrics.jsonl`: one line per logged step (`"kind": "train"`, the losses) and per
//!   evaluation (`"kind": "eval"`);
//! - `checkpoint/`: weights, optimizer moments and step of the last checkpoint
//!   ([`DtrTrainer::save_checkpoint`]); a crash leaves the previous one whole;
//! - `policy/`: the bundle of the last checkpoint (the paper reports the last);
//! - `best-policy/`: the bundle of the best evaluation (the authors' code prints the best).
//!
//! A run resumes when started again on the same folder with the same configuration: weights,
//! moments and step come from the checkpoint, and every random draw depends only on
//! (seed, step), so the loss curve continues as if never interrupted.

use super::bundle::{BundleWeights, CriticShape, PolicySpec, mlp_weights, write_bundle};
use super::checkpoint::{CheckpointReader, save_module};
use super::dtr::{DtrPolicy, DtrTrainer, InferenceSettings};
use super::evaluate::{self, EvalReport, Policy};
use super::iql::Iql;
use super::td3bc::Td3Bc;
use crate::data::score::ScoreRef;
use crate::learn::{Error, Result};
use burn::module::Module;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};

/// A run folder's files, named once for everyone who reads them: the run loop, the app's run
/// pages, live metrics and downloads, and the benches.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunDir(PathBuf);

impl RunDir {
    /// The run folder at `path`.
    pub fn new(path: impl Into<PathBuf>) -> RunDir {
        RunDir(path.into())
    }

    /// The folder.
    pub fn path(&self) -> &Path {
        &self.0
    }

    /// `run.json`: algorithm, resolved config, lineage, and the summary once finished.
    pub fn run_json(&self) -> PathBuf {
        self.0.join("run.json")
    }

    /// `metrics.jsonl`: the train and eval lines.
    pub fn metrics(&self) -> PathBuf {
        self.0.join("metrics.jsonl")
    }

    /// `checkpoint/`: the last checkpoint.
    pub fn checkpoint(&self) -> PathBuf {
        self.0.join("checkpoint")
    }

    /// `policy/` (the last checkpoint's bundle) or, with `best`, `best-policy/`.
    pub fn policy(&self, best: bool) -> PathBuf {
        self.0.join(if best { "best-policy" } else { "policy" })
    }
}

/// Where the data, labels and reward of a run came from.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Lineage {
    /// The dataset file.
    pub dataset: String,
    /// SHA-256 of the dataset file.
    pub dataset_sha256: String,
    /// SHA-256 of the label file the reward was learned from, if known.
    pub labels_sha256: Option<String>,
    /// The reward model folder (or `ground-truth` for oracle runs), if known.
    pub reward_model: Option<String>,
    /// Labels in the label set (skips included), if known.
    #[serde(default)]
    pub labels_count: Option<usize>,
    /// The app's reward version number, if the reward came from one.
    #[serde(default)]
    pub reward_version: Option<i64>,
    /// Held-out accuracy of that reward model.
    #[serde(default)]
    pub reward_heldout_accuracy: Option<f64>,
    /// How the ensemble's rewards were combined (`ensemble`, `none`, ...).
    #[serde(default)]
    pub normalization: Option<String>,
    /// The preflab that trained it.
    #[serde(default)]
    pub preflab_version: String,
}

/// How the loop around the trainer behaves.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The run folder.
    pub out: PathBuf,
    /// Environment for periodic evaluation (`None`: no evaluation).
    pub env: Option<String>,
    /// Score reference of the environment.
    pub score: Option<ScoreRef>,
    /// Evaluate every this many steps (and at the end).
    pub eval_every: usize,
    /// Episodes per evaluation.
    pub eval_episodes: usize,
    /// First seed of each evaluation.
    pub eval_seed: u64,
    /// Checkpoint every this many steps (and at the end).
    pub checkpoint_every: usize,
    /// Log the losses every this many steps.
    pub log_every: usize,
    /// Provenance for the bundles.
    pub lineage: Lineage,
    /// Algorithm name recorded in the run and bundles (`dtr`, `dt`, …).
    pub algo: String,
}

/// What the run loop needs of a learner (DTR/Pb-DT, Pb-TD3BC, Pb-IQL).
pub trait Learner {
    /// The resolved configuration, as recorded in `run.json`.
    fn config_json(&self) -> serde_json::Value;
    /// Steps to train.
    fn total_steps(&self) -> usize;
    /// Steps done.
    fn steps_done(&self) -> usize;
    /// One gradient step; its losses, with `step` (0-based).
    fn step(&mut self) -> serde_json::Value;
    /// The current evaluation policy.
    fn policy(&self) -> Box<dyn Policy>;
    /// Writes a resumable checkpoint carrying `extra`.
    fn save_checkpoint(&self, dir: &Path, extra: serde_json::Value) -> Result<()>;
    /// Restores a checkpoint; returns its `extra`.
    fn load_checkpoint(&mut self, dir: &Path) -> Result<serde_json::Value>;
    /// Writes the bundle's weight files into `dir`; returns the policy spec and file names.
    fn write_weights(&self, dir: &Path) -> Result<(PolicySpec, BundleWeights)>;
}

/// Progress of a run.
#[derive(Debug, Clone)]
pub enum RunEvent {
    /// About to train: the steps in all and the resolved config.
    Started {
        /// Steps the run trains to.
        total: usize,
        /// The learner's config, as `run.json` records it.
        config: serde_json::Value,
    },
    /// Resumed from a checkpoint at this step.
    Resumed(usize),
    /// A step finished: its losses.
    Step(serde_json::Value),
    /// An evaluation finished after `step` steps.
    Eval {
        /// Steps done.
        step: usize,
        /// The result.
        report: EvalReport,
    },
}

/// One evaluation as the summary keeps it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalPoint {
    /// Steps done.
    pub step: usize,
    /// Mean return.
    pub return_mean: f64,
    /// Normalized score of the mean return.
    pub normalized_score_mean: Option<f64>,
    /// Its standard error over the episodes (sample std / √episodes).
    #[serde(default)]
    pub normalized_score_se: Option<f64>,
    /// Episodes it averaged.
    #[serde(default)]
    pub episodes: usize,
}

/// What a finished run reports.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    /// Algorithm.
    pub algo: String,
    /// Steps trained.
    pub steps: usize,
    /// The step a resume started from, if any.
    pub resumed_from: Option<usize>,
    /// Wall seconds of this invocation.
    pub seconds: f64,
    /// Seconds spent in gradient steps over every invocation of the run (evaluations,
    /// checkpoints and steps redone after a crash left out): the training budget it used.
    #[serde(default)]
    pub train_seconds: f64,
    /// Seconds spent in periodic evaluations over every invocation.
    #[serde(default)]
    pub eval_seconds: f64,
    /// Training steps per second in this invocation.
    pub steps_per_second: f64,
    /// The last evaluation (the paper's number).
    pub last: Option<EvalPoint>,
    /// The best evaluation (the code's number).
    pub best: Option<EvalPoint>,
    /// The last losses.
    pub final_losses: Option<serde_json::Value>,
    /// The run folder.
    pub out: String,
}

#[derive(Serialize, Deserialize)]
struct RunFile {
    algo: String,
    config: serde_json::Value,
    lineage: Lineage,
    env: Option<String>,
    #[serde(default)]
    summary: Option<RunSummary>,
}

/// Trains (or resumes) a run to `config.steps`.
pub fn run(
    learner: &mut dyn Learner,
    opts: &RunOptions,
    progress: &mut dyn FnMut(&RunEvent),
    cancel: &dyn Fn() -> bool,
) -> Result<RunSummary, Error> {
    let io = |p: &Path, e: std::io::Error| Error::file(p, e);
    std::fs::create_dir_all(&opts.out).map_err(|e| io(&opts.out, e))?;
    let dir = RunDir::new(&opts.out);
    let run_json = dir.run_json();
    let config = learner.config_json();
    let total = learner.total_steps();
    if run_json.exists() {
        let text = std::fs::read_to_string(&run_json).map_err(|e| io(&run_json, e))?;
        let old: RunFile = serde_json::from_str(&text).map_err(|e| Error::file(&run_json, e))?;
        if old.config != config || old.algo != opts.algo {
            return Err(Error::Invalid(format!(
                "{} holds a {} run with another configuration; resume it with the same settings or choose a new --out",
                opts.out.display(),
                old.algo
            )));
        }
    }
    let file = RunFile {
        algo: opts.algo.clone(),
        config: config.clone(),
        lineage: opts.lineage.clone(),
        env: opts.env.clone(),
        summary: None,
    };
    write_atomic(&run_json, &serde_json::to_vec_pretty(&file).expect("serializes"))?;
    progress(&RunEvent::Started { total, config: config.clone() });

    let ckpt = dir.checkpoint();
    let metrics_path = dir.metrics();
    let mut best: Option<EvalPoint> = None;
    let mut last: Option<EvalPoint> = None;
    let mut resumed_from = None;
    // Summed over invocations through the checkpoint, so a resumed run reports the time its
    // steps took in all.
    let (mut train_seconds, mut eval_seconds) = (0.0, 0.0);
    if CheckpointReader::exists(&ckpt) {
        let extra = learner.load_checkpoint(&ckpt)?;
        let step = learner.steps_done();
        best = serde_json::from_value(extra["best"].clone()).unwrap_or(None);
        last = serde_json::from_value(extra["last"].clone()).unwrap_or(None);
        train_seconds = extra["train_seconds"].as_f64().unwrap_or(0.0);
        eval_seconds = extra["eval_seconds"].as_f64().unwrap_or(0.0);
        resumed_from = Some(step);
        truncate_metrics(&metrics_path, step)?;
        progress(&RunEvent::Resumed(step));
    } else if metrics_path.exists() {
        std::fs::remove_file(&metrics_path).map_err(|e| io(&metrics_path, e))?;
    }
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)
        .map_err(|e| io(&metrics_path, e))?;
    let t0 = std::time::Instant::now();
    let first = learner.steps_done();
    let mut final_losses = None;
    while learner.steps_done() < total {
        if cancel() {
            // A checkpoint now, so the stop loses no step (steps since the last one included).
            if learner.steps_done() > first {
                metrics.flush().map_err(|e| io(&metrics_path, e))?;
                metrics.sync_data().map_err(|e| io(&metrics_path, e))?;
                let extra = serde_json::json!({ "best": best, "last": last,
                    "train_seconds": train_seconds, "eval_seconds": eval_seconds });
                learner.save_checkpoint(&ckpt, extra)?;
            }
            return Err(Error::Cancelled);
        }
        let ts = std::time::Instant::now();
        let mut line = learner.step();
        train_seconds += ts.elapsed().as_secs_f64();
        let done = learner.steps_done();
        if let Some(name) = not_finite(&line) {
            // Nothing after this step can be trusted; the checkpoint on disk is the last good
            // state (a run resumed from it diverges again unless its settings change).
            return Err(Error::Diverged { step: done, loss: name });
        }
        if done.is_multiple_of(opts.log_every.max(1)) || done == total {
            line["kind"] = "train".into();
            writeln!(metrics, "{line}").map_err(|e| io(&metrics_path, e))?;
        }
        progress(&RunEvent::Step(line.clone()));
        final_losses = Some(line);
        let eval_now = opts.env.is_some() && (done.is_multiple_of(opts.eval_every.max(1)) || done == total);
        if eval_now {
            let env = opts.env.as_deref().expect("checked");
            let te = std::time::Instant::now();
            let mut policy = learner.policy();
            let report = evaluate::evaluate(
                env,
                policy.as_mut(),
                opts.eval_episodes,
                opts.eval_seed,
                opts.score,
                None,
            )?;
            eval_seconds += te.elapsed().as_secs_f64();
            let point = EvalPoint {
                step: done,
                return_mean: report.return_mean,
                normalized_score_mean: report.normalized_score_mean,
                normalized_score_se: report.normalized_score_se,
                episodes: report.episodes,
            };
            let mut line = serde_json::to_value(&point).expect("serializes");
            line["kind"] = "eval".into();
            line["return_std"] = report.return_std.into();
            line["return_se"] = report.return_se.into();
            line["seconds"] = report.seconds.into();
            writeln!(metrics, "{line}").map_err(|e| io(&metrics_path, e))?;
            if best.as_ref().is_none_or(|b| point.return_mean > b.return_mean) {
                write_bundle(learner, opts, &dir.policy(true), done)?;
                best = Some(point.clone());
            }
            last = Some(point);
            progress(&RunEvent::Eval { step: done, report });
        }
        if done.is_multiple_of(opts.checkpoint_every.max(1)) || done == total {
            metrics.flush().map_err(|e| io(&metrics_path, e))?;
            metrics.sync_data().map_err(|e| io(&metrics_path, e))?;
            let extra = serde_json::json!({ "best": best, "last": last,
                "train_seconds": train_seconds, "eval_seconds": eval_seconds });
            learner.save_checkpoint(&ckpt, extra)?;
            write_bundle(learner, opts, &dir.policy(false), done)?;
        }
    }
    let seconds = t0.elapsed().as_secs_f64();
    let summary = RunSummary {
        algo: opts.algo.clone(),
        steps: learner.steps_done(),
        resumed_from,
        seconds,
        train_seconds,
        eval_seconds,
        steps_per_second: (learner.steps_done() - first) as f64 / seconds.max(1e-9),
        last,
        best,
        final_losses,
        out: opts.out.display().to_string(),
    };
    let file = RunFile { summary: Some(summary.clone()), ..file };
    write_atomic(&run_json, &serde_json::to_vec_pretty(&file).expect("serializes"))?;
    Ok(summary)
}

/// Keeps the metric lines of steps ≤ `step` (what the checkpoint had seen).
fn truncate_metrics(path: &Path, step: usize) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else { return Ok(()) };
    let kept: String = text
        .lines()
        .filter(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap_or_default();
            match (v["kind"].as_str(), v["step"].as_u64()) {
                // A train line's `step` is the 0-based step it came from.
                (Some("train"), Some(s)) => (s as usize) < step,
                (Some("eval"), Some(s)) => (s as usize) <= step,
                _ => false,
            }
        })
        .map(|l| format!("{l}\n"))
        .collect();
    write_atomic(path, kept.as_bytes())
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).and_then(|_| std::fs::rename(&tmp, path)).map_err(|e| Error::file(path, e))
}

/// The evaluation policy of a DTR trainer: the online actor, dropout off, and the target
/// critics (§11).
pub fn trainer_policy(t: &DtrTrainer) -> DtrPolicy {
    let device = t.device().clone().inner();
    DtrPolicy::new(
        t.actor.valid(),
        t.critic_target.clone(),
        InferenceSettings::of(&t.config, &t.data),
        t.data.obs_dim,
        t.data.act_dim,
        device,
    )
}

/// The first loss of a step's line that is not a finite number (serde writes NaN and ±inf as
/// `null`).
fn not_finite(line: &serde_json::Value) -> Option<String> {
    let map = line.as_object()?;
    map.iter()
        .find(|(_, v)| v.is_null() || v.as_f64().is_some_and(|x| !x.is_finite()))
        .map(|(k, _)| k.clone())
}

fn to_json<T: Serialize>(v: &T) -> serde_json::Value {
    serde_json::to_value(v).expect("serializes")
}

impl Learner for DtrTrainer {
    fn config_json(&self) -> serde_json::Value {
        to_json(&self.config)
    }
    fn total_steps(&self) -> usize {
        self.config.steps
    }
    fn steps_done(&self) -> usize {
        self.step
    }
    fn step(&mut self) -> serde_json::Value {
        to_json(&self.train_step())
    }
    fn policy(&self) -> Box<dyn Policy> {
        Box::new(trainer_policy(self))
    }
    fn save_checkpoint(&self, dir: &Path, extra: serde_json::Value) -> Result<()> {
        DtrTrainer::save_checkpoint(self, dir, extra)
    }
    fn load_checkpoint(&mut self, dir: &Path) -> Result<serde_json::Value> {
        DtrTrainer::load_checkpoint(self, dir).map(|s| s.extra)
    }
    fn write_weights(&self, dir: &Path) -> Result<(PolicySpec, BundleWeights)> {
        save_module(&self.actor, &dir.join("actor.safetensors"))?;
        if let Some(c) = &self.critic_target {
            save_module(c, &dir.join("critic.safetensors"))?;
        }
        let c = &self.config;
        let spec = PolicySpec::DecisionTransformer {
            architecture: c.dt_config(self.data.obs_dim, self.data.act_dim),
            critic: c.critic.then_some(CriticShape {
                hidden: c.critic_hidden,
                depth: c.critic_depth,
                activation: c.critic_activation,
            }),
            inference: InferenceSettings::of(c, &self.data),
        };
        Ok((spec, BundleWeights::new(c.critic)))
    }
}

/// The [`Learner`] of an MLP method (TD3+BC, IQL): the same calls on each; only the actor its
/// bundle runs and the critic it reports Q with differ.
macro_rules! mlp_learner {
    ($t:ty, |$s:ident| ($actor:expr, $critic:expr)) => {
        impl Learner for $t {
            fn config_json(&self) -> serde_json::Value {
                to_json(&self.config)
            }
            fn total_steps(&self) -> usize {
                self.config.steps
            }
            fn steps_done(&self) -> usize {
                self.step
            }
            fn step(&mut self) -> serde_json::Value {
                to_json(&self.train_step())
            }
            fn policy(&self) -> Box<dyn Policy> {
                Box::new(<$t>::policy(self))
            }
            fn save_checkpoint(&self, dir: &Path, extra: serde_json::Value) -> Result<()> {
                <$t>::save_checkpoint(self, dir, extra)
            }
            fn load_checkpoint(&mut self, dir: &Path) -> Result<serde_json::Value> {
                <$t>::load_checkpoint(self, dir)
            }
            fn write_weights(&self, dir: &Path) -> Result<(PolicySpec, BundleWeights)> {
                let $s = self;
                mlp_weights(dir, $actor, $critic, &$s.data, $s.config.hidden, $s.config.depth)
            }
        }
    };
}

mlp_learner!(Td3Bc, |s| (&s.actor, &s.critic));
mlp_learner!(Iql, |s| (&s.actor.mean, &s.critic_target));
