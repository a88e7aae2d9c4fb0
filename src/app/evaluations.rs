//! Evaluations of finished runs: episodes in the project's environment with MCAP rollouts,
//! as a job.

use super::jobs::{EvaluatePayload, JobCtx, JobError, JobPayload};
use super::{App, AppError, AppResult};
use crate::learn::bundle::POLICY_FILE;
use crate::learn::pipeline::{self, EvalSpec};
use crate::learn::run::RunDir;
use crate::store::EvaluationRow;
use serde::Deserialize;
use serde_json::{Value, json};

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

impl App {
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
        if !RunDir::new(self.data_path(&run.path)?).policy(req.best).join(POLICY_FILE).exists() {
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
                |evaluation_id| JobPayload::Evaluate(EvaluatePayload { project_id, evaluation_id }).new_job(),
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
}
