//! What the researcher's views read: an evaluation's episodes for the replay page (the MCAP
//! files themselves are served as they are, with range requests), the stitching inspector's
//! paths (dataset trajectories and evaluation episodes on the environment's plane), and the
//! reward-bias map of a reward version with its "label here" action.

use super::{App, AppError, AppResult};
use crate::data::Dataset;
use crate::envs::plane::Plane;
use crate::learn::bias_map::{self, BiasMap};
use crate::learn::reward::RewardEnsemble;
use crate::learn::samplers::{SamplerConfig, SamplerKind, Windows, sample_pairs_within};
use crate::rollouts::{self, IndexEntry};
use crate::store::{EvaluationRow, NewPair, RewardVersionRow};
use rand::SeedableRng;
use serde_json::{Value, json};
use std::path::PathBuf;
use std::sync::Arc;

/// The most evaluations one stitching picture compares.
pub const MAX_COMPARED: usize = 8;
/// Dataset trajectories drawn under the runs' paths.
pub const DATASET_PATHS: usize = 80;
/// Points per drawn path at most (longer paths are thinned evenly).
pub const PATH_POINTS: usize = 400;
/// Dataset rows per drawn piece of a long episode.
const PIECE_ROWS: usize = 1000;

fn internal(e: impl std::fmt::Display) -> AppError {
    AppError::Internal(e.to_string())
}

/// Every `k`-th point so that at most [`PATH_POINTS`] remain, the last always kept.
fn thin_path(points: Vec<[f64; 2]>) -> Vec<[f32; 2]> {
    let stride = points.len().div_ceil(PATH_POINTS).max(1);
    let last = points.len().saturating_sub(1);
    points
        .into_iter()
        .enumerate()
        .filter(|(i, _)| i % stride == 0 || *i == last)
        .map(|(_, p)| [p[0] as f32, p[1] as f32])
        .collect()
}

impl App {
    /// A finished evaluation's episodes as its `index.json` lists them.
    pub async fn evaluation_episodes(&self, e: &EvaluationRow) -> AppResult<Vec<IndexEntry>> {
        if e.report_json.is_none() {
            return Err(AppError::NotFound(format!("evaluation {} has not finished", e.id)));
        }
        let dir = self.data_path(&e.path)?;
        let index = tokio::task::spawn_blocking(move || rollouts::read_index(&dir))
            .await
            .map_err(internal)?
            .map_err(|e| AppError::NotFound(format!("its episodes cannot be read: {e}")))?;
        Ok(index.episodes)
    }

    /// What the replay page of evaluation `id` lists: this evaluation's episodes, and every
    /// finished evaluation of the project (to play one of theirs beside it).
    pub async fn replay_data(&self, id: i64) -> AppResult<Value> {
        let e = self.store.evaluation(id).await?;
        let project = self.store.project(e.project_id).await?;
        let mut evaluations = Vec::new();
        for run in self.store.runs(e.project_id).await? {
            for other in self.store.evaluations(run.id).await? {
                let Ok(episodes) = self.evaluation_episodes(&other).await else { continue };
                evaluations.push(json!({"id": other.id, "run_id": run.id, "run": run.name, "algo": run.algo,
                    "seed": other.seed, "best": other.best != 0, "episodes": episodes}));
            }
        }
        if !evaluations.iter().any(|v| v["id"] == id) {
            return Err(AppError::NotFound(format!("evaluation {id} has not finished")));
        }
        Ok(json!({"evaluation_id": id, "project_id": e.project_id, "env": project.settings.env,
            "evaluations": evaluations}))
    }

    /// The file of one episode of evaluation `id`: only a name its index lists (no request
    /// text becomes a path).
    pub async fn episode_file(&self, id: i64, file: &str) -> AppResult<PathBuf> {
        let e = self.store.evaluation(id).await?;
        let episodes = self.evaluation_episodes(&e).await?;
        let entry = episodes
            .iter()
            .find(|x| x.file == file)
            .ok_or_else(|| AppError::NotFound(format!("evaluation {id} has no episode file {file:?}")))?;
        Ok(self.data_path(&e.path)?.join(&entry.file))
    }

    /// The stitching inspector's picture: the plane of the project's environment, a sample of
    /// the dataset's trajectories (faint, with their returns), and the paths of the episodes
    /// of `evaluation_ids` (finished evaluations of this project).
    pub async fn stitching(&self, project_id: i64, evaluation_ids: &[i64]) -> AppResult<Value> {
        let project = self.store.project(project_id).await?;
        let env = project.settings.env.clone().unwrap_or_default();
        let plane = Plane::of(&env)
            .ok_or_else(|| AppError::Invalid(format!("environment {env:?} has no plane to draw paths on")))?;
        if evaluation_ids.len() > MAX_COMPARED {
            return Err(AppError::Invalid(format!("at most {MAX_COMPARED} evaluations at once")));
        }
        let mut files = Vec::new();
        for &id in evaluation_ids {
            let e = self.store.evaluation(id).await?;
            if e.project_id != project_id {
                return Err(AppError::NotFound(format!("evaluation {id} not found")));
            }
            let run = self.store.run(e.run_id).await?;
            let dir = self.data_path(&e.path)?;
            let episodes = self.evaluation_episodes(&e).await?;
            files.push((e, run, dir, episodes));
        }
        let ds = match project.dataset_id {
            Some(d) => Some(self.dataset(d).await?),
            None => None,
        };
        tokio::task::spawn_blocking(move || -> AppResult<Value> {
            let dataset = ds.map(|ds| dataset_paths(&ds, &plane)).unwrap_or_default();
            let mut runs = Vec::new();
            for (e, run, dir, episodes) in files {
                let mut paths = Vec::new();
                for ep in episodes {
                    let steps = rollouts::read_steps(&dir.join(&ep.file)).map_err(internal)?;
                    let obs: Vec<Vec<f32>> =
                        steps.iter().map(|s| s.observation.iter().map(|v| *v as f32).collect()).collect();
                    let points = obs.iter().filter_map(|o| plane.point(o)).collect();
                    paths.push(json!({"episode": ep.episode, "seed": ep.seed, "return": ep.r#return,
                        "points": thin_path(points)}));
                }
                runs.push(json!({"evaluation_id": e.id, "run_id": run.id, "run": run.name, "algo": run.algo,
                    "seed": e.seed, "episodes": paths}));
            }
            Ok(json!({"plane": plane, "dataset": dataset, "runs": runs}))
        })
        .await
        .map_err(internal)?
    }

    /// What the bias-map page of reward version `id` starts from: the version, the project's
    /// sampler and environment, the grid.
    pub async fn map_page_data(&self, id: i64) -> AppResult<Value> {
        let v = self.store.reward_version(id).await?;
        let p = self.store.project(v.project_id).await?;
        Ok(json!({"version": v, "sampler": p.settings.sampler, "env": p.settings.env,
            "grid": bias_map::DEFAULT_GRID}))
    }

    /// What the stitching page of a project starts from: its finished evaluations and the
    /// ones `chosen`; with the project's name for the title.
    pub async fn stitching_page_data(&self, project_id: i64, chosen: &[i64]) -> AppResult<(String, Value)> {
        let p = self.store.project(project_id).await?;
        let evaluations = self.finished_evaluations(project_id).await?;
        let data = json!({"project_id": project_id, "env": p.settings.env, "evaluations": evaluations,
            "chosen": chosen});
        Ok((p.settings.name, data))
    }

    /// The project's finished evaluations (for the stitching inspector's choices).
    pub async fn finished_evaluations(&self, project_id: i64) -> AppResult<Vec<Value>> {
        let mut out = Vec::new();
        for run in self.store.runs(project_id).await? {
            for e in self.store.evaluations(run.id).await? {
                if let Some(r) = e.report_json.as_deref().and_then(|s| serde_json::from_str::<Value>(s).ok())
                {
                    out.push(json!({"id": e.id, "run_id": run.id, "run": run.name, "algo": run.algo,
                        "seed": e.seed, "episodes": e.episodes, "return_mean": r["return_mean"],
                        "normalized_score_mean": r["normalized_score_mean"]}));
                }
            }
        }
        Ok(out)
    }

    /// The reward-bias map of reward version `id` over its project's dataset, computed once per
    /// grid size and kept in the version's folder (`bias-map-GRID.json`).
    pub async fn bias_map(&self, id: i64, grid: usize) -> AppResult<Arc<Vec<u8>>> {
        if !(2..=bias_map::MAX_GRID).contains(&grid) {
            return Err(AppError::Invalid(format!("grid must be 2 to {}", bias_map::MAX_GRID)));
        }
        let v = self.store.reward_version(id).await?;
        let cache = self.data_path(&v.path)?.join(format!("bias-map-{grid}.json"));
        if let Ok(bytes) = tokio::fs::read(&cache).await {
            return Ok(Arc::new(bytes));
        }
        let _one_at_a_time = self.bias_maps.lock().await;
        // Another request may have made it while this one waited.
        if let Ok(bytes) = tokio::fs::read(&cache).await {
            return Ok(Arc::new(bytes));
        }
        let (map, _, _) = self.compute_bias_map_locked(&v, grid).await?;
        let bytes = serde_json::to_vec(&map).expect("maps serialize");
        // Written whole or not at all: a reader never sees half a map. (One writer at a time
        // in this process; the process id keeps two servers on one folder apart.)
        let tmp = cache.with_extension(format!("json.{}.tmp", std::process::id()));
        tokio::fs::write(&tmp, &bytes).await.map_err(internal)?;
        tokio::fs::rename(&tmp, &cache).await.map_err(internal)?;
        Ok(Arc::new(bytes))
    }

    /// [`Self::compute_bias_map_locked`] after waiting for the one computation at a time.
    async fn compute_bias_map(
        &self,
        v: &RewardVersionRow,
        grid: usize,
    ) -> AppResult<(BiasMap, Arc<Dataset>, RewardEnsemble)> {
        let _one_at_a_time = self.bias_maps.lock().await;
        self.compute_bias_map_locked(v, grid).await
    }

    /// The map itself; the caller holds `bias_maps`.
    async fn compute_bias_map_locked(
        &self,
        v: &RewardVersionRow,
        grid: usize,
    ) -> AppResult<(BiasMap, Arc<Dataset>, RewardEnsemble)> {
        let project = self.store.project(v.project_id).await?;
        let env = project.settings.env.clone().unwrap_or_default();
        let plane = Plane::of(&env)
            .ok_or_else(|| AppError::Invalid(format!("environment {env:?} has no plane to draw a map on")))?;
        let dataset_id =
            project.dataset_id.ok_or_else(|| AppError::Invalid("the project has no dataset".into()))?;
        let ds = self.dataset(dataset_id).await?;
        let dir = self.data_path(&v.path)?;
        // A blocking thread, not the compute pool: a request must not wait behind a run.
        tokio::task::spawn_blocking(move || -> AppResult<(BiasMap, Arc<Dataset>, RewardEnsemble)> {
            let model = RewardEnsemble::load(&dir, None).map_err(|e| AppError::Invalid(e.to_string()))?;
            let members = model.rewards(&ds, 8192).map_err(|e| AppError::Invalid(e.to_string()))?;
            // The built-in environments' datasets carry their true reward, unless relabeled.
            let relabeled = ds.metadata.contains_key("reward_normalization");
            let truth = if relabeled { None } else { ds.rewards.as_deref() };
            let map = bias_map::bias_map(&ds, &members, truth, plane, grid).map_err(AppError::from)?;
            Ok((map, ds, model))
        })
        .await
        .map_err(internal)?
    }

    /// "Label here": `pairs` query pairs whose segments pass through the `cells` cells where
    /// reward version `id`'s members disagree most, chosen among those windows by the
    /// project's sampler (with this version as its model); the next annotators get them.
    /// Returns the pairs added and the cells used.
    pub async fn label_here(&self, id: i64, cells: usize, pairs: usize) -> AppResult<(usize, Vec<usize>)> {
        if !(1..=500).contains(&pairs) || !(1..=1000).contains(&cells) {
            return Err(AppError::Invalid("pairs must be 1 to 500 and cells 1 to 1000".into()));
        }
        let v = self.store.reward_version(id).await?;
        let project = self.store.project(v.project_id).await?;
        // The project's pair cap holds here too (it bounds the queue and every page over it).
        let have = self.store.query_pair_count(project.id).await? as usize;
        let room = self.config.max_query_pairs.saturating_sub(have);
        if room == 0 {
            return Err(AppError::Conflict(format!(
                "the project already holds {have} query pairs, the most it may ({})",
                self.config.max_query_pairs
            )));
        }
        let pairs = pairs.min(room);
        let len = project.settings.segment_len as usize;
        let kind = project.settings.sampler.parse::<SamplerKind>().map_err(AppError::from)?;
        let (map, ds, model) = self.compute_bias_map(&v, bias_map::DEFAULT_GRID).await?;
        let chosen = map.most_uncertain(cells);
        let name = format!("{}@v{}:label-here", project.settings.sampler, v.version);
        let seed = crate::store::now_ms() as u64;
        let cells_used = chosen.clone();
        let drawn = tokio::task::spawn_blocking(move || -> AppResult<Vec<(_, _)>> {
            let rows = map.rows_in(&ds, &chosen);
            let w = Windows::covering(&ds, len, &rows).ok_or_else(|| {
                AppError::Invalid(format!("no {len}-row segment passes through the most uncertain cells"))
            })?;
            let cfg = SamplerConfig { kind, ..SamplerConfig::uniform(len) };
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let model: Option<&dyn crate::learn::samplers::PreferenceModel> = match kind {
                SamplerKind::Disagreement | SamplerKind::Entropy => Some(&model),
                _ => None,
            };
            sample_pairs_within(&ds, &w, pairs, &cfg, model, &mut rng).map_err(AppError::from)
        })
        .await
        .map_err(internal)??;
        // Asked for on purpose: served before the rest of the queue.
        let new: Vec<NewPair> = drawn
            .into_iter()
            .map(|(a, b)| NewPair { priority: 1, ..super::projects::query(a, b, &name) })
            .collect();
        Ok((self.store.insert_pairs(project.id, &new).await?.len(), cells_used))
    }
}

/// A sample of the dataset's trajectories on `plane`: up to [`DATASET_PATHS`] pieces of at
/// most 1000 rows, evenly spread over the data, each with its return.
fn dataset_paths(ds: &Dataset, plane: &Plane) -> Vec<Value> {
    let mut pieces = Vec::new();
    for e in ds.episodes() {
        let mut s = e.start;
        while s < e.end() {
            let end = (s + PIECE_ROWS).min(e.end());
            pieces.push((s, end));
            s = end;
        }
    }
    let stride = pieces.len().div_ceil(DATASET_PATHS).max(1);
    pieces
        .into_iter()
        .step_by(stride)
        .map(|(s, end)| {
            let points = (s..end).filter_map(|i| plane.point(ds.observations.row(i))).collect();
            let ret: f64 = ds.rewards.as_ref().map_or(0.0, |r| r[s..end].iter().map(|v| f64::from(*v)).sum());
            json!({"start": s, "rows": end - s, "return": ret, "points": thin_path(points)})
        })
        .collect()
}
