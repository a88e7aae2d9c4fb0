//! Relabeling: a project's dataset with one of its reward versions' rewards (ensemble
//! normalization, Eq. 10, or the others), as a job; the rows say where each file is.

use super::jobs::{JobCtx, JobError, JobPayload, RelabelPayload};
use super::{App, AppError, AppResult};
use crate::learn::pipeline::{self, RelabelSpec};
use crate::learn::relabel::Normalization;
use crate::store::{Job, RelabelRow};
use serde::Deserialize;
use serde_json::{Value, json};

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

impl App {
    /// Queues relabeling the project's dataset with one of its reward versions.
    pub async fn request_relabel(&self, project_id: i64, req: &RelabelRequest) -> AppResult<Job> {
        let v = self.reward_version_of(project_id, req.reward_version_id).await?;
        // The same reward and normalization make the same file: point at the one there is.
        let norm = serde_json::to_value(req.normalization).expect("serializes");
        if let Some(r) = self
            .store
            .relabels(project_id)
            .await?
            .into_iter()
            .find(|r| r.reward_version_id == v.id && norm.as_str() == Some(r.normalization.as_str()))
        {
            return Err(AppError::Conflict(format!(
                "relabeled dataset {} already holds reward v{} with {} normalization",
                r.id, v.version, r.normalization
            )));
        }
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
}
