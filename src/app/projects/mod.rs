//! Projects: created from a built-in environment (its dataset generated) or an uploaded
//! D4RL/Minari file; prepared by a job (dataset written and hashed, segment pairs built: crowd
//! queries from the project's sampler, gold pairs answered by the oracle teacher where the
//! dataset has rewards, practice pairs, repeats for consistency).

pub mod request;

pub use request::{CreateProject, Source, UpdateSettings, parse_aggregation};

use request::{check_crowd, check_name, check_retrain, default_instructions};
use std::collections::HashMap;

use super::jobs::{JobPayload, PreparePayload};
use super::{App, AppError, AppResult};
use crate::data::generate::GenerateConfig;
use crate::data::labels::Segment;
use crate::data::{Dataset, d4rl};
use crate::learn::samplers::{SamplerConfig, SamplerKind, Windows, sample_pairs};
use crate::learn::teachers::{TeacherConfig, TeacherKind, segment_return};
use crate::store::{NewDataset, NewPair, NewProject, PairKind, ProjectRow};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

impl App {
    /// One project.
    pub async fn project(&self, id: i64) -> AppResult<ProjectRow> {
        Ok(self.store.project(id).await?)
    }

    /// The project's preparation job, if it had one.
    pub async fn project_job(&self, id: i64) -> AppResult<Option<crate::store::Job>> {
        Ok(self.store.project_job(id).await?)
    }

    /// The labels that count: every answer and skip on every pair but practice ones (practice
    /// trains nobody). The exports write these and `GET /api/v1/projects/{id}/labels` answers them.
    pub async fn project_labels(&self, id: i64) -> AppResult<Vec<crate::store::LabelRow>> {
        self.store.project(id).await?;
        let rows = self.store.labels(id).await?;
        Ok(rows.into_iter().filter(|l| l.kind != crate::store::PairKind::Practice).collect())
    }

    /// A project's pairs with segments and gold answers.
    pub async fn project_pairs(&self, id: i64) -> AppResult<Vec<crate::store::PairRow>> {
        self.store.project(id).await?;
        Ok(self.store.pairs(id).await?)
    }

    /// The dashboard numbers of a project.
    pub async fn stats(&self, id: i64) -> AppResult<super::stats::ProjectStats> {
        let p = self.store.project(id).await?;
        let now = crate::store::now_ms();
        let tallies = self.store.dashboard_tallies(id, now / 3_600_000 - 23).await?;
        let pairs = self.store.query_pair_count(id).await?;
        Ok(super::stats::project_stats(&tallies, p.settings.labels_per_pair as usize, pairs as usize, now))
    }

    /// Who labeled in a project (or belongs to it), by user id.
    pub async fn people(&self, id: i64) -> AppResult<HashMap<i64, super::Person>> {
        self.store.project(id).await?;
        Ok(self.store.people(id).await?.into_iter().map(|p| (p.id, p)).collect())
    }

    /// The researcher's own answer `y` for a gold or practice pair (replacing the oracle's).
    pub async fn set_gold(&self, pair_id: i64, y: f64) -> AppResult<()> {
        Ok(self.store.set_gold(pair_id, y, "researcher").await?)
    }
}

impl App {
    /// Creates the project row and queues the job that prepares it.
    pub async fn create_project(&self, req: CreateProject, by: Option<i64>) -> AppResult<(ProjectRow, i64)> {
        req.validate()?;
        let settings = NewProject {
            name: req.name.trim().to_string(),
            env: req.env.clone(),
            instructions: if req.instructions.trim().is_empty() {
                req.env.as_deref().map(default_instructions).unwrap_or_default()
            } else {
                req.instructions.clone()
            },
            segment_len: req.segment_len as i64,
            sampler: req.sampler.clone(),
            labels_per_pair: req.labels_per_pair,
            gold_share: req.gold_share,
            repeat_share: req.repeat_share,
            practice_pairs: req.practice_pairs,
            lease_ms: req.lease_seconds * 1000,
            completion_code: if req.completion_code.trim().is_empty() {
                super::random_token()[..10].to_uppercase()
            } else {
                req.completion_code.trim().to_string()
            },
            retrain_every: req.retrain_every,
            aggregation: req.aggregation.clone(),
        };
        let project = self.store.create_project(&settings, by).await?;
        let payload =
            JobPayload::PrepareProject(Box::new(PreparePayload { project_id: project.id, request: req }));
        let job = self.enqueue(&payload, Some(project.id)).await?;
        Ok((project, job.id))
    }

    /// Changes a project's settings after checking them as at creation.
    pub async fn update_settings(&self, project_id: i64, u: &UpdateSettings) -> AppResult<ProjectRow> {
        let project = self.store.project(project_id).await?;
        check_name(&u.name)?;
        check_crowd(u.labels_per_pair, u.gold_share, u.repeat_share, u.lease_seconds)?;
        if u.completion_code.trim().is_empty() || u.completion_code.len() > 100 {
            return Err(AppError::Invalid("completion code must be 1 to 100 characters".into()));
        }
        let mut s = project.settings.clone();
        s.name = u.name.trim().to_string();
        s.instructions = u.instructions.clone();
        s.labels_per_pair = u.labels_per_pair;
        s.gold_share = u.gold_share;
        s.repeat_share = u.repeat_share;
        s.lease_ms = u.lease_seconds * 1000;
        s.completion_code = u.completion_code.trim().to_string();
        if let Some(sampler) = u.sampler.as_deref().filter(|x| !x.is_empty()) {
            sampler.parse::<SamplerKind>().map_err(AppError::from)?;
            s.sampler = sampler.to_string();
        }
        if let Some(n) = u.retrain_every {
            check_retrain(n)?;
            s.retrain_every = n;
        }
        if let Some(a) = u.aggregation.as_deref().filter(|x| !x.is_empty()) {
            parse_aggregation(a)?;
            s.aggregation = a.to_string();
        }
        if !self.store.update_project_settings(project_id, &s, u.version).await? {
            let now = self.store.project(project_id).await?;
            return Err(AppError::Conflict(settings_conflict(&now, u)));
        }
        Ok(self.store.project(project_id).await?)
    }

    /// The `prepare_project` job: dataset, then pairs. Safe to run again after a crash: a
    /// dataset already recorded is reused, pairs already built are kept.
    pub async fn prepare_project(
        &self,
        p: &PreparePayload,
        progress: &(dyn Fn(&str, f64) + Sync),
    ) -> AppResult<serde_json::Value> {
        self.prepare_project_until(p, progress, &|| false).await
    }

    /// [`prepare_project`](Self::prepare_project), stopping with "cancelled" at the first
    /// stage boundary after `cancelled()` turns true: a file's reading is not cut (it is
    /// bounded in size), but a cancel asked for during it takes effect when it returns.
    pub async fn prepare_project_until(
        &self,
        p: &PreparePayload,
        progress: &(dyn Fn(&str, f64) + Sync),
        cancelled: &(dyn Fn() -> bool + Sync),
    ) -> AppResult<serde_json::Value> {
        let project = self.store.project(p.project_id).await?;
        let req = &p.request;
        let stop = || -> AppResult<()> {
            if cancelled() {
                return Err(AppError::Conflict(format!("project {}: preparation cancelled", project.id)));
            }
            Ok(())
        };
        stop()?;
        let dataset_id = match project.dataset_id {
            Some(id) => id,
            None => {
                progress("dataset", 0.0);
                let id = self.record_dataset(&project, req, cancelled).await?;
                self.store.set_project_status(project.id, "preparing", Some(id)).await?;
                id
            }
        };
        stop()?;
        let ds = self.dataset(dataset_id).await?;
        // A project whose segments cannot be drawn would answer its annotators only with
        // errors: refused now, with the reason (no infos/qpos, a state of another robot).
        if let Some(env) = project.settings.env.clone() {
            let (pool, rows) = (self.draw.clone(), ds.clone());
            let len = ds.len().clamp(1, 2);
            tokio::task::spawn_blocking(move || {
                super::frames::segment_view(&pool, &env, &rows, 0, len).map(|_| ())
            })
            .await
            .map_err(|e| AppError::Internal(e.to_string()))?
            .map_err(|e| {
                AppError::Invalid(format!(
                    "this dataset's rows cannot be drawn as {}: {e}; choose the environment the data \
                         came from, or none",
                    project.settings.env.as_deref().unwrap_or_default()
                ))
            })?;
        }
        progress("pairs", 0.5);
        // Each step checks what a crashed earlier attempt already stored.
        let mut existing = self.store.pairs(project.id).await?;
        if existing.is_empty() {
            let pairs = build_pairs(&ds, req, project.id as u64)?;
            self.store.insert_pairs(project.id, &pairs).await?;
            existing = self.store.pairs(project.id).await?;
        }
        // Repeats point at the first queries, segments swapped.
        let n_rep = ((req.initial_pairs as f64) * req.repeat_share.min(0.5)).ceil() as usize;
        if n_rep > 0 && !existing.iter().any(|p| p.kind == PairKind::Repeat) {
            let repeats: Vec<NewPair> = existing
                .iter()
                .filter(|q| q.kind == PairKind::Query)
                .take(n_rep)
                .map(|q| NewPair {
                    kind: PairKind::Repeat,
                    a: q.b,
                    b: q.a,
                    gold_y: None,
                    gold_source: None,
                    repeat_of: Some(q.id),
                    sampler: None,
                    priority: 0,
                })
                .collect();
            self.store.insert_pairs(project.id, &repeats).await?;
        }
        self.store.set_project_status(project.id, "ready", Some(dataset_id)).await?;
        progress("ready", 1.0);
        Ok(serde_json::json!({"project_id": project.id, "dataset_id": dataset_id, "rows": ds.len()}))
    }

    async fn record_dataset(
        &self,
        project: &ProjectRow,
        req: &CreateProject,
        cancelled: &(dyn Fn() -> bool + Sync),
    ) -> AppResult<i64> {
        let dir = self.config.data_dir.join("datasets");
        std::fs::create_dir_all(&dir).map_err(|e| AppError::Internal(format!("{}: {e}", dir.display())))?;
        let (relative, name, format) = match &req.source {
            Source::Generate { policy, steps, seed } => {
                let env = req.env.clone().expect("validated: generate has an env");
                let cfg = GenerateConfig {
                    env: env.clone(),
                    policy: policy.parse().map_err(AppError::Invalid)?,
                    steps: *steps,
                    seed: *seed,
                };
                let relative = format!("datasets/project-{}-{env}-{policy}-{steps}-{seed}.hdf5", project.id);
                let path = self.config.data_dir.join(&relative);
                tokio::task::spawn_blocking(move || -> AppResult<()> {
                    let ds = crate::data::generate::generate(&cfg, &mut |_| {})?;
                    let tmp = path.with_extension("hdf5.tmp");
                    d4rl::write(&ds, &tmp, d4rl::Precision::F32)?;
                    std::fs::rename(&tmp, &path).map_err(|e| AppError::Internal(e.to_string()))?;
                    Ok(())
                })
                .await
                .map_err(|e| AppError::Internal(e.to_string()))??;
                (relative, format!("{env} {policy} ({steps} steps, seed {seed})"), "d4rl".to_string())
            }
            Source::Upload { path, name } => {
                let full = self.data_path(path)?;
                let server_path = full.display().to_string();
                let layout = tokio::task::spawn_blocking(move || crate::data::detect_layout(&full))
                    .await
                    .map_err(|e| AppError::Internal(e.to_string()))?
                    .map_err(|e| AppError::Invalid(e.to_string().replace(&server_path, name)))?;
                let format = match layout {
                    crate::data::Layout::D4rl => "d4rl",
                    crate::data::Layout::Minari => "minari",
                };
                (path.clone(), name.clone(), format.to_string())
            }
        };
        let full = self.data_path(&relative)?;
        // The reader's messages name the file by its path on the server; the researcher sees
        // the name they gave it instead.
        let (server_path, shown) = (full.display().to_string(), name.clone());
        let public = move |e: AppError| match e {
            AppError::Invalid(m) => AppError::Invalid(m.replace(&server_path, &shown)),
            other => other,
        };
        let max = self.config.max_dataset_bytes;
        // The read checks a flag at every array (and every 64 Minari episodes); this side sets
        // it within 100 ms of a cancel or a shutdown (issue 37: a 50 s read ignored both).
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let flag = stop.clone();
        let mut read = tokio::task::spawn_blocking(move || -> AppResult<(Dataset, String)> {
            let ds = crate::data::load_until(&full, max, flag)?;
            ds.validate(&full)?;
            Ok((ds, crate::data::sha256_file(&full).map_err(|e| AppError::Internal(e.to_string()))?))
        });
        let (ds, sha) = loop {
            tokio::select! {
                done = &mut read => break done.map_err(|e| AppError::Internal(e.to_string()))?.map_err(public)?,
                _ = tokio::time::sleep(std::time::Duration::from_millis(100)) => {
                    if cancelled() {
                        stop.store(true, std::sync::atomic::Ordering::Relaxed);
                    }
                }
            }
        };
        let row = self
            .store
            .create_dataset(&NewDataset {
                name,
                path: relative,
                sha256: sha,
                format,
                env: req.env.clone(),
                rows: ds.len() as i64,
                episodes: ds.episodes().len() as i64,
            })
            .await?;
        Ok(row.id)
    }

    /// Adds `n` query pairs from the project's sampler: `uniform` and `kcenter` from the data
    /// alone, `disagreement` and `entropy` from the newest reward version (uniform until one
    /// exists). Each pair records which sampler chose it (`disagreement@v2`).
    pub async fn add_query_pairs(&self, project: &ProjectRow, n: usize, seed: u64) -> AppResult<usize> {
        let Some(dataset_id) = project.dataset_id else { return Ok(0) };
        let ds = self.dataset(dataset_id).await?;
        let len = project.settings.segment_len as usize;
        let mut kind = project.settings.sampler.parse::<SamplerKind>().map_err(AppError::from)?;
        let needs_model = matches!(kind, SamplerKind::Disagreement | SamplerKind::Entropy);
        let version = if needs_model { self.store.latest_reward_version(project.id).await? } else { None };
        if needs_model && version.is_none() {
            kind = SamplerKind::Uniform;
        }
        let model_dir = version.as_ref().map(|v| self.data_path(&v.path)).transpose()?;
        let model_name = version.as_ref().map(|v| format!("{}@v{}", project.settings.sampler, v.version));
        // On a plain blocking thread, not the compute pool: a refill answers an annotator's
        // request and must not wait behind a training run.
        let (pairs, name) =
            tokio::task::spawn_blocking(move || -> AppResult<(Vec<(Segment, Segment)>, String)> {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let sample = |kind: SamplerKind,
                              model: Option<&dyn crate::learn::samplers::PreferenceModel>,
                              rng: &mut ChaCha8Rng| {
                    let cfg = SamplerConfig { kind, ..SamplerConfig::uniform(len) };
                    sample_pairs(&ds, n, &cfg, model, rng).map_err(AppError::from)
                };
                let kind_name = |k: SamplerKind| {
                    serde_json::to_value(k)
                        .ok()
                        .and_then(|v| v.as_str().map(String::from))
                        .unwrap_or_default()
                };
                match model_dir.map(|d| crate::learn::reward::RewardEnsemble::load(&d, None)) {
                    Some(Ok(model)) => {
                        Ok((sample(kind, Some(&model), &mut rng)?, model_name.unwrap_or_default()))
                    }
                    // A version whose files are unreadable must not stop the crowd: refill
                    // uniformly, and say so in the log and on the pairs.
                    Some(Err(e)) => {
                        tracing::warn!("refill: reward model unreadable ({e}); sampling uniformly");
                        Ok((sample(SamplerKind::Uniform, None, &mut rng)?, "uniform".into()))
                    }
                    None => Ok((sample(kind, None, &mut rng)?, kind_name(kind))),
                }
            })
            .await
            .map_err(|e| AppError::Internal(e.to_string()))??;
        let new: Vec<NewPair> = pairs.into_iter().map(|(a, b)| query(a, b, &name)).collect();
        Ok(self.store.insert_pairs(project.id, &new).await?.len())
    }
}

/// A query pair chosen by `sampler`, in the queue's random order.
pub(super) fn query(a: Segment, b: Segment, sampler: &str) -> NewPair {
    NewPair {
        kind: PairKind::Query,
        a: (a.start as i64, a.len as i64),
        b: (b.start as i64, b.len as i64),
        gold_y: None,
        gold_source: None,
        repeat_of: None,
        sampler: Some(sampler.to_string()),
        priority: 0,
    }
}

/// The first pairs of a project: queries, gold (oracle answers on pairs with a clear return
/// gap, where the dataset has rewards) and practice pairs (the clearest gold).
fn build_pairs(ds: &Dataset, req: &CreateProject, seed: u64) -> AppResult<Vec<NewPair>> {
    let len = req.segment_len;
    if Windows::new(ds, len).is_none() {
        return Err(AppError::Invalid(format!(
            "no episode of this dataset is longer than the {len}-row segments"
        )));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let cfg = SamplerConfig::uniform(len);
    let mut out: Vec<NewPair> = sample_pairs(ds, req.initial_pairs, &cfg, None, &mut rng)
        .map_err(AppError::from)?
        .into_iter()
        .map(|(a, b)| query(a, b, "uniform"))
        .collect();
    let want_known = req.gold_pairs + req.practice_pairs as usize;
    if let (Some(rewards), true) = (&ds.rewards, want_known > 0) {
        // Candidates ranked by return gap: a gold pair should have one right answer.
        let pool = sample_pairs(ds, want_known * 20, &cfg, None, &mut rng).map_err(AppError::from)?;
        let mut scored: Vec<(f64, Segment, Segment)> = pool
            .into_iter()
            .map(|(a, b)| ((segment_return(rewards, a, 1.0) - segment_return(rewards, b, 1.0)).abs(), a, b))
            .collect();
        scored.sort_by(|x, y| y.0.total_cmp(&x.0));
        let teacher = TeacherConfig::new(TeacherKind::Oracle, 0.0);
        for (i, (_, a, b)) in scored.into_iter().take(want_known).enumerate() {
            let y = crate::learn::teachers::label(&teacher, rewards, a, b, &mut rng);
            let kind = if i < req.practice_pairs as usize { PairKind::Practice } else { PairKind::Gold };
            out.push(NewPair {
                kind,
                gold_y: y,
                gold_source: Some("oracle".into()),
                sampler: None,
                priority: 0,
                ..query(a, b, "")
            });
        }
    }
    Ok(out)
}

/// Why a settings save was refused: the version it was made from, today's, and each setting
/// whose stored value is not the one the form sent (another tab's change, or this form's own).
fn settings_conflict(now: &ProjectRow, u: &UpdateSettings) -> String {
    let s = &now.settings;
    let mut differ = Vec::new();
    if s.instructions != u.instructions {
        differ.push("the instructions differ".to_string());
    }
    let mut check = |what: &str, stored: String, sent: String| {
        if stored != sent {
            differ.push(format!("{what} is {stored} (this form: {sent})"));
        }
    };
    check("the name", format!("{:?}", s.name), format!("{:?}", u.name.trim()));
    check("k", s.labels_per_pair.to_string(), u.labels_per_pair.to_string());
    check("the gold share", s.gold_share.to_string(), u.gold_share.to_string());
    check("the repeat share", s.repeat_share.to_string(), u.repeat_share.to_string());
    check("the lease", format!("{} s", s.lease_ms / 1000), format!("{} s", u.lease_seconds));
    check(
        "the completion code",
        format!("{:?}", s.completion_code),
        format!("{:?}", u.completion_code.trim()),
    );
    for (what, stored, sent) in
        [("the sampler", &s.sampler, &u.sampler), ("the aggregation", &s.aggregation, &u.aggregation)]
    {
        if let Some(sent) = sent.as_deref().filter(|x| !x.is_empty()) {
            check(what, stored.clone(), sent.to_string());
        }
    }
    if let Some(n) = u.retrain_every {
        check("retrain every", s.retrain_every.to_string(), n.to_string());
    }
    format!(
        "not saved: the settings were changed since this form was loaded (its version {}, now {}){}; reload them \
         and make your change again",
        u.version.unwrap_or(0),
        now.settings_version,
        if differ.is_empty() { String::new() } else { format!(": now {}", differ.join(", ")) }
    )
}
