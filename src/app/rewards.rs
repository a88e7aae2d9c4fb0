//! Reward versions: the project's reward ensemble retrained as labels arrive. Every N new
//! crowd labels (the project's `retrain_every`) and on request, a job aggregates the labels as
//! the project says, fine-tunes the newest version on the pairs that are new or changed with a
//! replay of the rest (or trains from scratch when asked, or when there is no version yet),
//! and records a new numbered version with its held-out accuracy, label count and label-set
//! hash. The label set is written into the version's folder (`labels.jsonl`), so the version
//! can always be retrained or audited from what it saw.

use super::jobs::{JobCtx, JobError, JobPayload, TrainRewardPayload};
use super::projects::parse_aggregation;
use super::{App, AppError, AppResult};
use crate::data::labels::{self, Label, Segment};
use crate::learn::reward::{self, RewardConfig, RewardEnsemble, TrainReport};
use crate::store::{Job, NewRewardVersion, PairKind, ProjectRow, RewardVersionRow, StoreError};

/// Settings of retraining that are the app's, not the reward model's.
#[derive(Debug, Clone, Copy)]
pub struct RetrainSettings {
    /// A fine-tune runs this many passes over the new pairs (at the new pairs' share of each
    /// batch). 25: `preflab bench labels` fine-tunes 250 new labels with 200 steps.
    pub fine_tune_epochs: f64,
    /// Stop a fine-tune early, as training from scratch does, once a pass over the new pairs
    /// has training accuracy above 0.968. Off: `preflab bench retrain` measured 1000 new
    /// labels (1000 replayed) in 5 s to held-out accuracy 0.80 with it, 137 s to 0.96 without.
    pub early_stop: bool,
    /// Fewest fine-tune steps per member.
    pub min_steps: usize,
    /// Most fine-tune steps per member.
    pub max_steps: usize,
    /// Share of each fine-tune batch replayed from the labels the version already saw.
    pub replay: f64,
}

impl Default for RetrainSettings {
    fn default() -> Self {
        RetrainSettings {
            fine_tune_epochs: 25.0,
            min_steps: 50,
            max_steps: 1000,
            replay: 0.5,
            early_stop: false,
        }
    }
}

impl RetrainSettings {
    /// Fine-tune steps for `new_pairs` new pairs at `batch_size` pairs a batch.
    pub fn steps(&self, new_pairs: usize, batch_size: usize) -> usize {
        let per_batch = (batch_size as f64 * (1.0 - self.replay)).max(1.0);
        let steps = (self.fine_tune_epochs * new_pairs as f64 / per_batch).ceil() as usize;
        steps.clamp(self.min_steps, self.max_steps)
    }
}

impl App {
    /// Queues a reward training job for a project that has crowd labels. A second one while
    /// one is queued is a conflict.
    pub async fn request_reward_version(
        &self,
        project_id: i64,
        from_scratch: bool,
        trigger: &str,
    ) -> AppResult<Job> {
        let project = self.store.project(project_id).await?;
        if project.status != "ready" {
            return Err(AppError::Conflict(format!("project {project_id} is {}, not ready", project.status)));
        }
        let labels = self.store.crowd_label_count(project_id).await?;
        if labels == 0 {
            return Err(AppError::Invalid(format!(
                "project {project_id} has no labels yet (skips and practice do not count): label some pairs first"
            )));
        }
        // A fine-tune learns from the labels its parent has not seen: with none, refuse the
        // click instead of queueing a job that can only fail.
        if !from_scratch
            && let Some(v) = self.store.latest_reward_version(project_id).await?
            && v.label_count >= labels
        {
            return Err(AppError::Conflict(format!(
                "no new labels since reward version v{} ({labels} labels): a fine-tune needs labels it has not seen; \
                 retrain from scratch to learn the same labels again",
                v.version
            )));
        }
        let payload =
            JobPayload::TrainReward(TrainRewardPayload { project_id, from_scratch, trigger: trigger.into() });
        match self.enqueue(&payload, Some(project_id)).await {
            Err(AppError::Conflict(_)) => Err(AppError::Conflict(format!(
                "a reward retraining of project {project_id} is already queued; it will include every label so far"
            ))),
            other => other,
        }
    }

    /// After a label: queues a retraining once `retrain_every` crowd labels have arrived since
    /// the newest version, unless one is queued or running (a queued one will see them; a
    /// retraining that ends looks again). Never fails the submit it follows.
    pub async fn after_label(&self, project_id: i64) {
        if let Err(e) = self.maybe_retrain_except(project_id, None).await {
            tracing::warn!(project = project_id, "automatic reward retraining: {e}");
        }
    }

    /// Queues a retraining when `retrain_every` crowd labels arrived since the newest version
    /// and no retraining but `ending` (the job that calls this as it ends) is queued or running.
    async fn maybe_retrain_except(&self, project_id: i64, ending: Option<i64>) -> AppResult<()> {
        let project = self.store.project(project_id).await?;
        let every = project.settings.retrain_every;
        if every <= 0 {
            return Ok(());
        }
        let seen = self.store.latest_reward_version(project_id).await?.map_or(0, |v| v.label_count);
        if self.store.crowd_label_count(project_id).await? - seen < every {
            return Ok(());
        }
        if self.store.has_pending_job_except(project_id, JobPayload::TRAIN_REWARD, ending).await? {
            return Ok(());
        }
        // From scratch: `preflab bench finetune` (umaze, pendulum, mountain car, Hopper; 100
        // new labels a retraining, 200-400 labels) measured a fine-tune at 2.2x the seconds of
        // a version from scratch, held-out accuracy +0.005 (within the noise of 1000 pairs).
        match self.request_reward_version(project_id, true, &format!("every {every} labels")).await {
            Ok(_) | Err(AppError::Conflict(_)) => Ok(()),
            Err(e) => Err(e),
        }
    }

    /// A project's reward versions, oldest first.
    pub async fn reward_versions(&self, project_id: i64) -> AppResult<Vec<RewardVersionRow>> {
        self.store.project(project_id).await?;
        Ok(self.store.reward_versions(project_id).await?)
    }

    /// The reward version `id` of project `project_id` (another project's is not found).
    pub async fn reward_version_of(&self, project_id: i64, id: i64) -> AppResult<RewardVersionRow> {
        let v = self.store.reward_version(id).await?;
        if v.project_id != project_id {
            return Err(AppError::NotFound(format!("reward version {id} not found in project {project_id}")));
        }
        Ok(v)
    }

    /// The crowd labels of a project aggregated per pair as the project says (skips and
    /// practice left out), and how many labels went in.
    async fn aggregated_labels(&self, project: &ProjectRow) -> AppResult<(Vec<Label>, usize)> {
        let method = parse_aggregation(&project.settings.aggregation)?;
        let crowd: Vec<Label> = self.export_labels(project.id).await?.into_iter().map(|(_, l)| l).collect();
        let gold: Vec<Label> = self
            .store
            .pairs(project.id)
            .await?
            .into_iter()
            .filter(|p| p.kind == PairKind::Gold)
            .filter_map(|p| {
                let seg = |(start, len): (i64, i64)| Segment { start: start as usize, len: len as usize };
                p.gold_y.map(|y| Label::by_teacher(seg(p.a), seg(p.b), Some(y), "gold"))
            })
            .collect();
        let scores = labels::gold_scores(&crowd, &gold);
        let count = crowd.iter().filter(|l| l.y.is_some()).count();
        let pairs = labels::aggregate(&crowd, method, &scores, None)
            .into_iter()
            .map(|p| {
                Label::by_teacher(
                    p.a,
                    p.b,
                    Some(p.y),
                    &format!("{} of {}", project.settings.aggregation, p.n),
                )
            })
            .collect();
        Ok((pairs, count))
    }

    /// The `train_reward` job.
    pub(super) async fn train_reward_job(
        &self,
        ctx: &JobCtx,
        p: &TrainRewardPayload,
    ) -> Result<serde_json::Value, JobError> {
        let project = self.store.project(p.project_id).await?;
        let dataset_id = project
            .dataset_id
            .ok_or_else(|| JobError::Failed(format!("project {} has no dataset", project.id)))?;
        // The rows the app already holds: retraining reads no dataset file.
        let ds = self.dataset(dataset_id).await?;
        let (set, label_count) = self.aggregated_labels(&project).await?;
        // The pairs this version learns from, for it to score once (the label browser's model
        // filters read the stored scores instead of running the model per request).
        let to_score = self.store.labeled_pair_segments(project.id).await?;
        ctx.report(serde_json::json!({"stage": "labels read", "labels": label_count}));
        #[cfg(feature = "test-support")]
        drop(self.reward_job_gate.read().await);
        if set.is_empty() {
            return Err(JobError::Failed("no labels to train on (skips and practice do not count)".into()));
        }
        let parent = if p.from_scratch { None } else { self.store.latest_reward_version(project.id).await? };
        let relative = format!("projects/{}/rewards/job-{}", project.id, ctx.job.id);
        let dir = self.data_path(&relative)?;
        // The parent's model folder, and its label set beside it.
        let parent_dir = parent.as_ref().map(|v| self.data_path(&v.path)).transpose()?;
        let settings = RetrainSettings::default();
        let ctx2 = ctx.clone();
        let outcome = self
            .compute(move || -> Result<Trained, JobError> {
                let failed = |e: &dyn std::fmt::Display| JobError::Failed(e.to_string());
                std::fs::create_dir_all(&dir).map_err(|e| failed(&format!("{}: {e}", dir.display())))?;
                // The label set, for the audit trail and the next version's diff.
                let all = dir.join("labels.jsonl");
                labels::write_jsonl(&all, &set).map_err(|e| failed(&e))?;
                let sha = crate::data::sha256_file(&all).map_err(|e| failed(&e))?;
                let cfg = RewardConfig::default();
                let mut progress = |r: reward::Progress| {
                    ctx2.report(serde_json::json!({"stage": "training", "done": r.done, "total": r.total,
                        "loss": r.loss, "accuracy": r.accuracy}))
                };
                let cancel = || ctx2.is_cancelled();
                let (ensemble, report, steps) = match &parent_dir {
                    None => {
                        let (e, r) = reward::train(&cfg, &ds, &set, &mut progress, &cancel)?;
                        (e, r, None)
                    }
                    Some(pdir) => {
                        let seen = labels::read_jsonl(&pdir.with_file_name("labels.jsonl"))
                            .map_err(|e| failed(&e))?;
                        let (new, old) = reward::split_seen(&set, &seen);
                        if new.is_empty() {
                            return Err(JobError::Failed(
                                "no new labels since the newest reward version".into(),
                            ));
                        }
                        let prev = RewardEnsemble::load(pdir, None)?;
                        let run = reward::Retrain {
                            steps: settings.steps(new.len(), cfg.batch_size),
                            replay: settings.replay,
                            early_stop: settings.early_stop,
                        };
                        let (e, r) = reward::fine_tune(
                            &prev,
                            cfg.seed,
                            cfg.validation_fraction,
                            &ds,
                            &new,
                            &old,
                            run,
                            &mut progress,
                            &cancel,
                        )?;
                        (e, r, Some(run.steps))
                    }
                };
                if cancel() {
                    return Err(JobError::Cancelled);
                }
                ensemble.save(&dir.join("model"), Some(&report))?;
                // Every labeled pair's model answer, once per version, for the label browser's
                // model filters (issue 37: scored per request, they cost a view seconds).
                let mut scores = Vec::with_capacity(to_score.len());
                let seg = |(s, l): (i64, i64)| Segment { start: s.max(0) as usize, len: l.max(0) as usize };
                for chunk in to_score.chunks(4096) {
                    ctx2.report(serde_json::json!({"stage": "scoring", "done": scores.len(), "total": to_score.len()}));
                    if cancel() {
                        return Err(JobError::Cancelled);
                    }
                    let segs: Vec<(Segment, Segment)> = chunk.iter().map(|&(_, a, b)| (seg(a), seg(b))).collect();
                    let probs = ensemble.member_probabilities(&ds, &segs).map_err(|e| failed(&e))?;
                    for (&(id, _, _), members) in chunk.iter().zip(probs) {
                        let (mean, sd) = super::label_browser::mean_sd(&members);
                        scores.push((id, mean, sd));
                    }
                }
                Ok(Trained { report, sha, pair_count: set.len(), fine_tune_steps: steps, scores })
            })
            .await??;
        let Trained { report, sha, pair_count, fine_tune_steps, scores } = outcome;
        let v = self
            .store
            .add_reward_version(&NewRewardVersion {
                project_id: project.id,
                job_id: ctx.job.id,
                parent_id: parent.as_ref().map(|v| v.id),
                mode: if parent.is_some() { "fine-tune" } else { "scratch" }.into(),
                path: format!("{relative}/model"),
                label_count: label_count as i64,
                pair_count: pair_count as i64,
                labels_sha256: sha,
                aggregation: project.settings.aggregation.clone(),
                heldout_accuracy: report.validation_accuracy,
                heldout_pairs: report.validation_pairs as i64,
                train_accuracy: report.train_accuracy,
                seconds: report.seconds,
            })
            .await
            .map_err(|e| match e {
                StoreError::Conflict(m) => JobError::Failed(m),
                other => other.into(),
            })?;
        self.store.add_pair_scores(v.id, &scores).await?;
        // Labels that arrived while this version trained found it running and queued nothing:
        // if they crossed the threshold, the next version is queued now (issue 37), so an
        // annotator's last labels reach a version even when nobody labels after them.
        if let Err(e) = self.maybe_retrain_except(project.id, Some(ctx.job.id)).await {
            tracing::warn!(
                project = project.id,
                "automatic reward retraining after version {}: {e}",
                v.version
            );
        }
        Ok(
            serde_json::json!({"reward_version_id": v.id, "version": v.version, "heldout_accuracy": v.heldout_accuracy,
            "label_count": v.label_count, "mode": v.mode, "fine_tune_steps": fine_tune_steps}),
        )
    }
}

/// What a reward-version job's training thread hands back.
struct Trained {
    report: TrainReport,
    /// SHA-256 of the label set's file.
    sha: String,
    pair_count: usize,
    fine_tune_steps: Option<usize>,
    /// Each labeled pair's (id, mean, sd) of the members' P(B better).
    scores: Vec<(i64, f64, f64)>,
}
