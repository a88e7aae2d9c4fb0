//! From a reward version to a policy: relabel the project's dataset, launch policy runs (DTR,
//! Pb-DT, Pb-TD3BC, Pb-IQL) from a spec the form or the API fills, evaluate finished runs with
//! MCAP rollouts, and the lineage card every download carries. Each long step is a job; the
//! rows here say what the files under the data dir are.

use super::jobs::{EvaluatePayload, JobCtx, JobError, JobPayload, RelabelPayload, TrainPolicyPayload};
use super::{App, AppError, AppResult};
use crate::learn::pipeline::{self, Algo, EvalSpec, RelabelSpec, RewardSource, TrainSpec};
use crate::learn::relabel::Normalization;
use crate::learn::run::{Lineage, RunEvent};
use crate::store::ProjectRow;
pub use crate::store::{EvaluationRow, Job, RelabelRow, RewardVersionRow, RunRow};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value, json};
use std::path::{Path, PathBuf};

/// The most gradient steps a run launched from the app may ask for, unless the server sets
/// another (`AppConfig::max_run_steps`, `preflab serve --max-run-steps`): 1M cpu-preset DTR
/// steps are about 14 hours on 2 cores.
pub const DEFAULT_MAX_RUN_STEPS: usize = 1_000_000;

/// A relabel request.
#[derive(Debug, Clone, Deserialize)]
pub struct RelabelRequest {
    /// The reward version (of this project).
    pub reward_version_id: i64,
    /// Normalization; default `ensemble` (Eq. 10).
    #[serde(default = "default_norm")]
    pub normalization: Normalization,
}

fn default_norm() -> Normalization {
    Normalization::Ensemble
}

/// A run launch, as the form or the API sends it. Everything the learner takes beyond these
/// is in `config`, over the preset's defaults for the project's environment.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LaunchRun {
    /// Learner.
    #[serde(default)]
    pub algo: Algo,
    /// A name for the page (default: algo and dataset).
    #[serde(default)]
    pub name: String,
    /// The relabeled dataset to learn from; absent with `reward: ground-truth` for an oracle
    /// run on the project's dataset.
    #[serde(default)]
    pub relabel_id: Option<i64>,
    /// `dataset` (the learned reward) or `ground-truth`.
    #[serde(default)]
    pub reward: RewardSource,
    /// Gradient steps.
    #[serde(default)]
    pub steps: Option<usize>,
    /// Seed.
    #[serde(default)]
    pub seed: u64,
    /// DTR/DT preset.
    #[serde(default)]
    pub preset: Option<String>,
    /// Config fields over the preset.
    #[serde(default)]
    pub config: Map<String, Value>,
    /// Evaluate every this many steps (0: never; default: steps / 10).
    #[serde(default)]
    pub eval_every: Option<usize>,
    /// Episodes per evaluation.
    #[serde(default)]
    pub eval_episodes: Option<usize>,
    /// Checkpoint every this many steps (default: the evaluation interval).
    #[serde(default)]
    pub checkpoint_every: Option<usize>,
}

/// An evaluation request.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvaluateRequest {
    /// Episodes.
    #[serde(default = "default_episodes")]
    pub episodes: usize,
    /// Seed of episode 0.
    #[serde(default)]
    pub seed: u64,
    /// The best evaluation's policy instead of the last.
    #[serde(default)]
    pub best: bool,
}

fn default_episodes() -> usize {
    10
}

impl Default for EvaluateRequest {
    fn default() -> Self {
        EvaluateRequest { episodes: default_episodes(), seed: 0, best: false }
    }
}

/// A run as the page and the API show it: the row, its job and its numbers.
#[derive(Debug, Clone, Serialize)]
pub struct RunView {
    /// The run.
    #[serde(flatten)]
    pub run: RunRow,
    /// Its job (status, progress, error).
    pub job: Option<Job>,
    /// The summary once finished.
    pub summary: Option<Value>,
    /// Its evaluations.
    pub evaluations: Vec<EvaluationRow>,
}

impl App {
    /// Queues relabeling the project's dataset with one of its reward versions.
    pub async fn request_relabel(&self, project_id: i64, req: &RelabelRequest) -> AppResult<Job> {
        let v = self.reward_version_of(project_id, req.reward_version_id).await?;
        let payload = JobPayload::Relabel(RelabelPayload {
            project_id,
            reward_version_id: v.id,
            normalization: req.normalization,
        });
        self.enqueue(&payload, Some(project_id)).await
    }

    /// A project's relabeled datasets.
    pub async fn relabels(&self, project_id: i64) -> AppResult<Vec<RelabelRow>> {
        self.store.project(project_id).await?;
        Ok(self.store.relabels(project_id).await?)
    }

    /// The relabeled dataset `id` (its project's own).
    pub async fn relabel_row(&self, id: i64) -> AppResult<RelabelRow> {
        Ok(self.store.relabel(id).await?)
    }

    /// The `relabel` job.
    pub(super) async fn relabel_job(&self, ctx: &JobCtx, p: &RelabelPayload) -> Result<Value, JobError> {
        let project = self.store.project(p.project_id).await?;
        let v = self.reward_version_of(project.id, p.reward_version_id).await?;
        let dataset = self.project_dataset_path(&project).await?;
        let relative = format!("projects/{}/relabeled/job-{}.hdf5", project.id, ctx.job.id);
        let out = self.data_path(&relative)?;
        let norm =
            serde_json::to_value(p.normalization).expect("serializes").as_str().unwrap_or("").to_string();
        let card = self.lineage(&project, Some(v.id), Some(&norm)).await?;
        let spec = RelabelSpec {
            dataset,
            reward: self.data_path(&v.path)?,
            norm: p.normalization,
            out: out.clone(),
            device: None,
            metadata: [("preflab_lineage".to_string(), card.to_string())].into(),
        };
        ctx.report(json!({"stage": "relabeling"}));
        let ctx2 = ctx.clone();
        let report = self
            .compute(move || {
                std::fs::create_dir_all(out.parent().expect("a file in a folder"))
                    .map_err(|e| JobError::Failed(e.to_string()))?;
                pipeline::relabel(&spec, &|| ctx2.is_cancelled()).map_err(JobError::from)
            })
            .await??;
        let row = self
            .store
            .add_relabel(
                project.id,
                v.id,
                ctx.job.id,
                &norm,
                &relative,
                report.rows as i64,
                report.pearson_with_ground_truth,
            )
            .await?;
        Ok(json!({"relabel_id": row.id, "rows": row.rows_count, "pearson_with_ground_truth": row.pearson}))
    }

    async fn project_dataset_path(&self, project: &ProjectRow) -> AppResult<PathBuf> {
        let id = project
            .dataset_id
            .ok_or_else(|| AppError::Conflict(format!("project {} has no dataset yet", project.id)))?;
        self.data_path(&self.store.dataset(id).await?.path)
    }

    /// The spec of a launch, checked: the relabeled dataset is the project's, the config
    /// fields exist and validate, the sizes are bounded. Paths are relative to the data dir.
    async fn launch_spec(&self, project: &ProjectRow, req: &LaunchRun) -> AppResult<TrainSpec> {
        let (dataset, lineage) = match (req.relabel_id, req.reward) {
            (Some(id), _) => {
                let r = self.store.relabel(id).await?;
                if r.project_id != project.id {
                    return Err(AppError::NotFound(format!(
                        "relabeled dataset {id} not found in project {}",
                        project.id
                    )));
                }
                let v = self.store.reward_version(r.reward_version_id).await?;
                let lineage = Lineage {
                    labels_sha256: Some(v.labels_sha256.clone()),
                    reward_model: Some(format!("project {} reward v{}", project.id, v.version)),
                    labels_count: Some(v.label_count as usize),
                    reward_version: Some(v.version),
                    reward_heldout_accuracy: v.heldout_accuracy,
                    normalization: Some(r.normalization.clone()),
                    ..Default::default()
                };
                (r.path, lineage)
            }
            (None, RewardSource::GroundTruth) => {
                let id = project.dataset_id.ok_or_else(|| {
                    AppError::Conflict(format!("project {} has no dataset yet", project.id))
                })?;
                (self.store.dataset(id).await?.path, Lineage::default())
            }
            (None, RewardSource::Dataset) => {
                let labels = self.store.crowd_label_count(project.id).await?;
                return Err(AppError::Invalid(if labels == 0 {
                    format!(
                        "project {} has no labels: label pairs, train a reward version and relabel before a run \
                         (or choose the ground-truth reward)",
                        project.id
                    )
                } else {
                    "choose a relabeled dataset (relabel_id), or the ground-truth reward".into()
                }));
            }
        };
        let steps = req.steps.unwrap_or_else(|| {
            pipeline::default_steps(req.algo, req.preset.as_deref(), project.settings.env.as_deref(), None)
        });
        let max = self.config.max_run_steps;
        if !(1..=max).contains(&steps) {
            return Err(AppError::Invalid(format!(
                "steps {steps}: must be 1 to {max} (this server's most steps per run)"
            )));
        }
        let eval_episodes = req.eval_episodes.unwrap_or(10);
        if !(1..=pipeline::MAX_EVAL_EPISODES).contains(&eval_episodes) {
            return Err(AppError::Invalid(format!(
                "eval_episodes {eval_episodes}: must be 1 to {}",
                pipeline::MAX_EVAL_EPISODES
            )));
        }
        let mut spec = TrainSpec::new(req.algo, PathBuf::from(&dataset), PathBuf::new());
        spec.env = project.settings.env.clone();
        spec.steps = Some(steps);
        spec.seed = req.seed;
        spec.preset = req.preset.clone().filter(|p| !p.is_empty());
        spec.config = req.config.clone();
        spec.reward = req.reward;
        spec.eval_every = req.eval_every;
        spec.eval_episodes = eval_episodes;
        spec.checkpoint_every = req.checkpoint_every;
        spec.lineage = lineage;
        // Every field named, every value checked, before anything is written.
        let resolved = pipeline::resolve_config(&spec, spec.env.as_deref())
            .map_err(|e| AppError::Invalid(e.to_string()))?;
        check_sizes(&resolved)?;
        if spec.preset.is_some() && matches!(spec.algo, Algo::Td3bc | Algo::Iql) {
            return Err(AppError::Invalid(
                "a preset applies to dtr and dt; td3bc and iql take config fields".into(),
            ));
        }
        Ok(spec)
    }

    /// The resolved config a launch would train with (the form's defaults).
    pub async fn run_defaults(&self, project_id: i64, algo: Algo) -> AppResult<Value> {
        let project = self.store.project(project_id).await?;
        let spec = TrainSpec::new(algo, PathBuf::new(), PathBuf::new());
        let steps = pipeline::default_steps(algo, None, project.settings.env.as_deref(), None);
        pipeline::resolve_config(&TrainSpec { steps: Some(steps), ..spec }, project.settings.env.as_deref())
            .map_err(|e| AppError::Invalid(e.to_string()))
    }

    /// Creates a run and queues its job.
    pub async fn launch_run(&self, project_id: i64, req: &LaunchRun, by: Option<i64>) -> AppResult<RunRow> {
        let project = self.store.project(project_id).await?;
        if project.status != "ready" {
            return Err(AppError::Conflict(format!("project {project_id} is {}, not ready", project.status)));
        }
        if req.name.len() > 200 {
            return Err(AppError::Invalid("name must be at most 200 characters".into()));
        }
        let spec = self.launch_spec(&project, req).await?;
        let name = if req.name.trim().is_empty() {
            format!(
                "{} on {}",
                req.algo.name(),
                req.relabel_id.map_or("ground truth".into(), |r| format!("relabel {r}"))
            )
        } else {
            req.name.trim().to_string()
        };
        let run = self
            .store
            .create_run(
                project_id,
                req.relabel_id,
                req.algo.name(),
                &name,
                by,
                |id| {
                    let path = format!("projects/{project_id}/runs/run-{id}");
                    let spec = TrainSpec { out: PathBuf::from(&path), ..spec };
                    (serde_json::to_string(&spec).expect("specs serialize"), path)
                },
                |run_id| {
                    serde_json::to_value(JobPayload::TrainPolicy(TrainPolicyPayload { project_id, run_id }))
                        .expect("payloads serialize")
                },
                super::jobs::MAX_ATTEMPTS,
            )
            .await?;
        Ok(run)
    }

    /// A run with its job, summary and evaluations.
    pub async fn run_view(&self, run: RunRow) -> AppResult<RunView> {
        let job = match run.job_id {
            Some(id) => Some(self.store.job(id).await?),
            None => None,
        };
        let summary = run.summary_json.as_deref().and_then(|s| serde_json::from_str(s).ok());
        let evaluations = self.store.evaluations(run.id).await?;
        Ok(RunView { run, job, summary, evaluations })
    }

    /// A project's runs, newest first.
    pub async fn runs(&self, project_id: i64) -> AppResult<Vec<RunView>> {
        self.store.project(project_id).await?;
        let mut out = Vec::new();
        for r in self.store.runs(project_id).await? {
            out.push(self.run_view(r).await?);
        }
        Ok(out)
    }

    /// One run.
    pub async fn run(&self, id: i64) -> AppResult<RunView> {
        let r = self.store.run(id).await?;
        self.run_view(r).await
    }

    /// The `train_policy` job: trains (or resumes) the run's spec.
    pub(super) async fn train_policy_job(
        &self,
        ctx: &JobCtx,
        p: &TrainPolicyPayload,
    ) -> Result<Value, JobError> {
        let run = self.store.run(p.run_id).await?;
        let mut spec: TrainSpec = serde_json::from_str(&run.spec_json)
            .map_err(|e| JobError::Failed(format!("run {}: spec: {e}", run.id)))?;
        spec.dataset = self.data_path(&spec.dataset.display().to_string())?;
        spec.out = self.data_path(&run.path)?;
        let total = spec.steps.unwrap_or(50_000);
        let ctx2 = ctx.clone();
        let summary = self
            .compute(move || {
                let mut last_eval: Option<Value> = None;
                let mut best: Option<f64> = None;
                // The ETA from this attempt's own pace (a resumed run starts mid-way).
                let mut pace: Option<(std::time::Instant, u64)> = None;
                let mut on_event = |e: &RunEvent| match e {
                    RunEvent::Started { .. } => {}
                    RunEvent::Resumed(step) => {
                        ctx2.report(json!({"stage": "resumed", "done": step, "total": total}))
                    }
                    RunEvent::Step(losses) => {
                        let done = losses["step"].as_u64().unwrap_or(0) + 1;
                        let (t0, first) = *pace.get_or_insert((std::time::Instant::now(), done));
                        let eta_s = (done > first).then(|| {
                            t0.elapsed().as_secs_f64() / (done - first) as f64 * (total as u64 - done) as f64
                        });
                        ctx2.report(
                            json!({"stage": "training", "done": done, "total": total, "losses": losses,
                            "last_eval": last_eval, "best_normalized": best, "eta_s": eta_s}),
                        );
                    }
                    RunEvent::Eval { step, report } => {
                        if let Some(s) = report.normalized_score_mean {
                            best = Some(best.map_or(s, |b| b.max(s)));
                        }
                        last_eval = Some(json!({"step": step, "return_mean": report.return_mean,
                            "normalized_score_mean": report.normalized_score_mean}));
                    }
                };
                pipeline::train_policy(&spec, &mut on_event, &|| ctx2.is_cancelled()).map_err(JobError::from)
            })
            .await??;
        // The run's folder as the data folder names it, not the server's path.
        let summary = crate::learn::run::RunSummary { out: run.path.clone(), ..summary };
        let v = serde_json::to_value(&summary).expect("summaries serialize");
        self.store.set_run_summary(run.id, &v).await?;
        Ok(v)
    }

    /// Queues an evaluation of a run that has written a policy.
    pub async fn request_evaluation(&self, run_id: i64, req: &EvaluateRequest) -> AppResult<EvaluationRow> {
        let run = self.store.run(run_id).await?;
        let project = self.store.project(run.project_id).await?;
        if project.settings.env.is_none() {
            return Err(AppError::Invalid(format!(
                "project {} has no built-in environment to evaluate in",
                project.id
            )));
        }
        if !(1..=pipeline::MAX_EVAL_EPISODES).contains(&req.episodes) {
            return Err(AppError::Invalid(format!(
                "episodes {}: must be 1 to {}",
                req.episodes,
                pipeline::MAX_EVAL_EPISODES
            )));
        }
        let folder = if req.best { "best-policy" } else { "policy" };
        if !self.data_path(&run.path)?.join(folder).join("policy.json").exists() {
            return Err(AppError::Conflict(format!("run {run_id} has not written a {folder} yet")));
        }
        let (project_id, base) = (run.project_id, run.path.clone());
        Ok(self
            .store
            .create_evaluation(
                &run,
                req.episodes as i64,
                req.seed as i64,
                req.best,
                |id| format!("{base}/eval-{id}"),
                |evaluation_id| {
                    serde_json::to_value(JobPayload::Evaluate(EvaluatePayload { project_id, evaluation_id }))
                        .expect("payloads serialize")
                },
                super::jobs::MAX_ATTEMPTS,
            )
            .await?)
    }

    /// One evaluation.
    pub async fn evaluation(&self, id: i64) -> AppResult<EvaluationRow> {
        Ok(self.store.evaluation(id).await?)
    }

    /// The `evaluate` job.
    pub(super) async fn evaluate_job(&self, ctx: &JobCtx, p: &EvaluatePayload) -> Result<Value, JobError> {
        let e = self.store.evaluation(p.evaluation_id).await?;
        let run = self.store.run(e.run_id).await?;
        let project = self.store.project(run.project_id).await?;
        let spec = EvalSpec {
            policy: self.data_path(&run.path)?,
            best: e.best != 0,
            env: project.settings.env.clone().ok_or_else(|| JobError::Failed("no environment".into()))?,
            episodes: e.episodes as usize,
            seed: e.seed as u64,
            mcap: Some(self.data_path(&e.path)?),
            policy_name: Some(format!("run {} ({})", run.id, run.path)),
            device: Default::default(),
        };
        ctx.report(json!({"stage": "evaluating", "total": e.episodes}));
        let ctx2 = ctx.clone();
        let report = self
            .compute(move || pipeline::evaluate(&spec, &|| ctx2.is_cancelled()).map_err(JobError::from))
            .await??;
        let v = serde_json::to_value(&report).expect("reports serialize");
        self.store.set_evaluation_report(e.id, &v).await?;
        Ok(json!({"evaluation_id": e.id, "return_mean": report.return_mean,
            "normalized_score_mean": report.normalized_score_mean}))
    }

    /// The lineage card of an artifact of `project`: dataset, label set, reward version,
    /// normalization (and, from the callers below, run and evaluation).
    async fn lineage(
        &self,
        project: &ProjectRow,
        reward_version_id: Option<i64>,
        norm: Option<&str>,
    ) -> AppResult<Value> {
        let dataset = match project.dataset_id {
            Some(id) => {
                let d = self.store.dataset(id).await?;
                json!({"id": d.id, "name": d.name, "sha256": d.sha256, "rows": d.rows, "episodes": d.episodes})
            }
            None => Value::Null,
        };
        let reward = match reward_version_id {
            Some(id) => {
                let v = self.store.reward_version(id).await?;
                json!({"id": v.id, "version": v.version, "mode": v.mode, "heldout_accuracy": v.heldout_accuracy,
                    "heldout_pairs": v.heldout_pairs, "labels": {"count": v.label_count, "pairs": v.pair_count,
                    "sha256": v.labels_sha256, "aggregation": v.aggregation}})
            }
            None => Value::Null,
        };
        Ok(json!({
            "preflab_version": env!("CARGO_PKG_VERSION"),
            "project": {"id": project.id, "name": project.settings.name, "env": project.settings.env},
            "dataset": dataset,
            "reward_version": reward,
            "normalization": norm,
        }))
    }

    /// The lineage card of a reward version.
    pub async fn reward_version_card(&self, id: i64) -> AppResult<Value> {
        let v = self.store.reward_version(id).await?;
        let project = self.store.project(v.project_id).await?;
        self.lineage(&project, Some(v.id), None).await
    }

    /// The lineage card of a relabeled dataset.
    pub async fn relabel_card(&self, id: i64) -> AppResult<Value> {
        let r = self.store.relabel(id).await?;
        let project = self.store.project(r.project_id).await?;
        let mut card = self.lineage(&project, Some(r.reward_version_id), Some(&r.normalization)).await?;
        card["relabel"] = json!({"id": r.id, "rows": r.rows_count, "pearson_with_ground_truth": r.pearson});
        Ok(card)
    }

    /// The lineage card of a run: its relabel's card, the resolved config and the scores.
    pub async fn run_card(&self, id: i64) -> AppResult<Value> {
        let run = self.store.run(id).await?;
        let project = self.store.project(run.project_id).await?;
        let mut card = match run.relabel_id {
            Some(r) => self.relabel_card(r).await?,
            None => {
                let mut c = self.lineage(&project, None, None).await?;
                c["reward"] = "ground-truth".into();
                c
            }
        };
        let run_json: Value = tokio::fs::read_to_string(self.data_path(&run.path)?.join("run.json"))
            .await
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or(Value::Null);
        let summary: Value =
            run.summary_json.as_deref().and_then(|s| serde_json::from_str(s).ok()).unwrap_or(Value::Null);
        card["run"] = json!({"id": run.id, "name": run.name, "algo": run.algo, "config": run_json["config"],
            "steps": summary["steps"]});
        card["scores"] = json!({"last": summary["last"], "best": summary["best"]});
        Ok(card)
    }

    /// The lineage card of an evaluation.
    pub async fn evaluation_card(&self, id: i64) -> AppResult<Value> {
        let e = self.store.evaluation(id).await?;
        let mut card = self.run_card(e.run_id).await?;
        let report: Value =
            e.report_json.as_deref().and_then(|s| serde_json::from_str(s).ok()).unwrap_or(Value::Null);
        card["evaluation"] = json!({"id": e.id, "episodes": e.episodes, "seed": e.seed, "best_policy": e.best != 0,
            "return_mean": report["return_mean"], "normalized_score_mean": report["normalized_score_mean"]});
        Ok(card)
    }
}

/// The largest value each size field of a learner's config may take from a request: a run
/// trains inside the server's process, so a size is an allocation the request asks for.
/// (The paper's network is embed 256, 4 layers, MLP 1024, H 20, batch 256.)
const SIZE_LIMITS: [(&str, u64); 14] = [
    ("embed_dim", 4096),
    ("n_layer", 48),
    ("n_head", 64),
    ("n_inner", 16_384),
    ("context_len", 1000),
    ("batch_size", 65_536),
    ("critic_hidden", 8192),
    ("critic_depth", 32),
    ("hidden", 8192),
    ("depth", 32),
    ("chunk_len", 100_000),
    ("max_ep_len", 1_000_000),
    ("copies_per_target", 1000),
    ("rtg_decrement_steps", 10_000_000),
];

fn check_sizes(config: &Value) -> AppResult<()> {
    for (field, max) in SIZE_LIMITS {
        if let Some(v) = config.get(field).and_then(Value::as_u64)
            && v > max
        {
            return Err(AppError::Invalid(format!("{field} = {v}: at most {max} for a run in the app")));
        }
    }
    if config.get("rtg_multipliers").and_then(Value::as_array).is_some_and(|m| m.len() > 100) {
        return Err(AppError::Invalid("rtg_multipliers: at most 100 targets".into()));
    }
    Ok(())
}

/// A download: files of a folder (or one file) under the data dir plus the lineage card.
#[derive(Debug, Clone)]
pub struct Download {
    /// The file name the browser saves.
    pub filename: String,
    /// What to send.
    pub body: DownloadBody,
}

/// What a download sends.
#[derive(Debug, Clone)]
pub enum DownloadBody {
    /// A folder as a `.tar`, `lineage.json` added at its top.
    Tar {
        /// The folder.
        dir: PathBuf,
        /// The name of the folder inside the archive.
        prefix: String,
        /// The lineage card.
        lineage: Value,
    },
    /// One file as it is.
    File(PathBuf),
}

impl App {
    /// A run's policy bundle (`best`: the best evaluation's) as a tar.
    pub async fn bundle_download(&self, run_id: i64, best: bool) -> AppResult<Download> {
        let run = self.store.run(run_id).await?;
        let folder = if best { "best-policy" } else { "policy" };
        let dir = self.data_path(&run.path)?.join(folder);
        if !dir.join("policy.json").exists() {
            return Err(AppError::NotFound(format!("run {run_id} has no {folder} yet")));
        }
        let lineage = self.run_card(run_id).await?;
        Ok(Download {
            filename: format!("run-{run_id}-{folder}.tar"),
            body: DownloadBody::Tar { dir, prefix: format!("run-{run_id}-{folder}"), lineage },
        })
    }

    /// A reward version's model folder (and its label set) as a tar.
    pub async fn reward_download(&self, id: i64) -> AppResult<Download> {
        let v = self.store.reward_version(id).await?;
        let model = self.data_path(&v.path)?;
        let dir = model.parent().map(Path::to_path_buf).unwrap_or(model);
        let lineage = self.reward_version_card(id).await?;
        Ok(Download {
            filename: format!("project-{}-reward-v{}.tar", v.project_id, v.version),
            body: DownloadBody::Tar { dir, prefix: format!("reward-v{}", v.version), lineage },
        })
    }

    /// A relabeled dataset (D4RL HDF5; its lineage card is in `metadata/preflab_lineage`).
    pub async fn relabel_download(&self, id: i64) -> AppResult<Download> {
        let r = self.store.relabel(id).await?;
        Ok(Download {
            filename: format!("project-{}-relabeled-{}.hdf5", r.project_id, r.id),
            body: DownloadBody::File(self.data_path(&r.path)?),
        })
    }

    /// An evaluation's MCAP files as a tar.
    pub async fn evaluation_download(&self, id: i64) -> AppResult<Download> {
        let e = self.store.evaluation(id).await?;
        if e.report_json.is_none() {
            return Err(AppError::NotFound(format!("evaluation {id} has not finished")));
        }
        let lineage = self.evaluation_card(id).await?;
        Ok(Download {
            filename: format!("evaluation-{id}-mcap.tar"),
            body: DownloadBody::Tar {
                dir: self.data_path(&e.path)?,
                prefix: format!("evaluation-{id}"),
                lineage,
            },
        })
    }
}

/// Writes `dir` (files, recursively) as a tar with `lineage.json` first into `out`.
pub fn write_tar(dir: &Path, prefix: &str, lineage: &Value, out: impl std::io::Write) -> std::io::Result<()> {
    let mut tar = tar::Builder::new(out);
    tar.mode(tar::HeaderMode::Deterministic);
    let card = serde_json::to_vec_pretty(lineage).expect("cards serialize");
    let mut header = tar::Header::new_gnu();
    header.set_size(card.len() as u64);
    header.set_mode(0o644);
    header.set_cksum();
    tar.append_data(&mut header, format!("{prefix}/lineage.json"), card.as_slice())?;
    tar.append_dir_all(prefix, dir)?;
    tar.into_inner()?.flush()
}
