//! Policy runs (DTR, Pb-DT, Pb-TD3BC, Pb-IQL) launched from a spec the form or the API fills,
//! checked and bounded, trained as a job. Relabeling is in `relabels`, evaluations in
//! `evaluations`, downloads and their lineage cards in `downloads`; their request and row
//! types are named here too, where the server and the CLI find them.
pub use super::downloads::{Download, DownloadBody, write_tar};
pub use super::evaluations::EvaluateRequest;
use super::jobs::{JobCtx, JobError, JobPayload, TrainPolicyPayload};
pub use super::relabels::RelabelRequest;
use super::{App, AppError, AppResult};
use crate::learn::pipeline::{self, Algo, RewardSource, TrainSpec};
use crate::learn::run::{Lineage, RunEvent};
pub use crate::store::{EvaluationRow, Job, RelabelRow, RewardVersionRow, RunRow};
use crate::store::{NewRun, ProjectRow};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value, json};
use std::path::PathBuf;

/// The most gradient steps a run launched from the app may ask for, unless the server sets
/// another (`AppConfig::max_run_steps`, `preflab serve --max-run-steps`): 1M cpu-preset DTR
/// steps are about 14 hours on 2 cores.
pub const DEFAULT_MAX_RUN_STEPS: usize = 1_000_000;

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
    pub(super) async fn project_dataset_path(&self, project: &ProjectRow) -> AppResult<PathBuf> {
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

    /// The resolved config a launch of `steps` (`None`: the learner's default here) would
    /// train with: the form's defaults. Some follow the steps (the `episodes` preset scales
    /// schedules to them and floors the target constants of short runs).
    pub async fn run_defaults(&self, project_id: i64, algo: Algo, steps: Option<usize>) -> AppResult<Value> {
        let project = self.store.project(project_id).await?;
        let spec = TrainSpec::new(algo, PathBuf::new(), PathBuf::new());
        let max = self.config.max_run_steps;
        if let Some(s) = steps
            && !(1..=max).contains(&s)
        {
            return Err(AppError::Invalid(format!(
                "steps {s}: must be 1 to {max} (this server's most steps per run)"
            )));
        }
        let steps = steps
            .unwrap_or_else(|| pipeline::default_steps(algo, None, project.settings.env.as_deref(), None));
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
                &NewRun {
                    project_id,
                    relabel_id: req.relabel_id,
                    algo: req.algo.name(),
                    name: &name,
                    created_by: by,
                },
                |id| {
                    let path = format!("projects/{project_id}/runs/run-{id}");
                    let spec = TrainSpec { out: PathBuf::from(&path), ..spec };
                    (serde_json::to_string(&spec).expect("specs serialize"), path)
                },
                |run_id| JobPayload::TrainPolicy(TrainPolicyPayload { project_id, run_id }).new_job(),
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

    /// The names each enum field of `algo`'s config takes here (the run form's selects).
    pub async fn run_field_choices(
        &self,
        project_id: i64,
        algo: Algo,
    ) -> AppResult<Vec<(String, Vec<String>)>> {
        let project = self.store.project(project_id).await?;
        let spec = TrainSpec::new(algo, PathBuf::new(), PathBuf::new());
        Ok(pipeline::config_choices(&spec, project.settings.env.as_deref()))
    }

    /// The newest finished run of `algo` on this server, any project's.
    pub async fn newest_finished_run(&self, algo: Algo) -> AppResult<Option<RunView>> {
        match self.store.newest_finished_run(algo.name()).await? {
            Some(r) => Ok(Some(self.run_view(r).await?)),
            None => Ok(None),
        }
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
        let total = spec
            .steps
            .unwrap_or_else(|| pipeline::default_steps(spec.algo, spec.preset.as_deref(), None, None));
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
