//! The kinds of job: the typed payload of every long piece of work, as the jobs table's
//! `payload_json` holds it (tagged by `kind`, which is also the table's `kind` column). Plain
//! data: the app's modules make them, the worker reads them.

use crate::app::projects::request::CreateProject;
use crate::store::Job;
use serde::{Deserialize, Serialize};

/// What a job does, with its input: the jobs table's `payload_json` (tagged by `kind`, which
/// is also the table's `kind` column).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum JobPayload {
    /// Write and hash the dataset, build the first pairs.
    PrepareProject(Box<PreparePayload>),
    /// Train a new reward version from the project's labels.
    TrainReward(TrainRewardPayload),
    /// Relabel the project's dataset with a reward version.
    Relabel(RelabelPayload),
    /// Train (or resume) a policy run.
    TrainPolicy(TrainPolicyPayload),
    /// Evaluate a run's policy, writing MCAP rollouts.
    Evaluate(EvaluatePayload),
    /// Import a researcher's label file in batches.
    ImportLabels(ImportLabelsPayload),
}

/// Input of a reward training job.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainRewardPayload {
    /// The project.
    pub project_id: i64,
    /// Fresh weights instead of fine-tuning the newest version.
    #[serde(default)]
    pub from_scratch: bool,
    /// What started it: `button`, `api`, or `every N labels`.
    #[serde(default)]
    pub trigger: String,
}

/// Input of a relabel job.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RelabelPayload {
    /// The project.
    pub project_id: i64,
    /// The reward version.
    pub reward_version_id: i64,
    /// `ensemble` (Eq. 10), `none`, `mean-then-normalize` or `min-max`.
    pub normalization: crate::learn::relabel::Normalization,
}

/// Input of a policy run job.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainPolicyPayload {
    /// The project.
    pub project_id: i64,
    /// The run (its row holds the spec).
    pub run_id: i64,
}

/// Input of an evaluation job.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvaluatePayload {
    /// The project.
    pub project_id: i64,
    /// The evaluation (its row holds the run, episodes and seed).
    pub evaluation_id: i64,
}

impl JobPayload {
    /// The kind of [`JobPayload::TrainReward`] (a project has at most one queued).
    pub const TRAIN_REWARD: &'static str = "train_reward";

    /// The `kind` column.
    pub fn kind(&self) -> &'static str {
        match self {
            JobPayload::PrepareProject(_) => "prepare_project",
            JobPayload::TrainReward(_) => Self::TRAIN_REWARD,
            JobPayload::Relabel(_) => "relabel",
            JobPayload::TrainPolicy(_) => crate::store::TRAINING_KIND,
            JobPayload::Evaluate(_) => "evaluate",
            JobPayload::ImportLabels(_) => "import_labels",
        }
    }

    /// The job to queue (its kind, its payload, the app's attempts).
    pub fn new_job(&self) -> crate::store::NewJob {
        crate::store::NewJob {
            kind: self.kind(),
            payload: serde_json::to_value(self).expect("payloads serialize"),
            max_attempts: super::MAX_ATTEMPTS,
        }
    }

    /// The payload of a stored job. Rows written before payloads were tagged carry the kind
    /// only in their `kind` column.
    pub fn of(job: &Job) -> Result<JobPayload, String> {
        let mut v = job.payload.clone();
        if let Some(obj) = v.as_object_mut() {
            obj.entry("kind").or_insert_with(|| job.kind.clone().into());
        }
        serde_json::from_value(v).map_err(|e| format!("job {} ({}): bad payload: {e}", job.id, job.kind))
    }
}

/// The payload of a `prepare_project` job.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PreparePayload {
    /// The project.
    pub project_id: i64,
    /// The request it was made from.
    pub request: CreateProject,
}

/// Input of a label import job.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ImportLabelsPayload {
    /// The project.
    pub project_id: i64,
    /// The import (its row holds the file).
    pub import_id: i64,
}
