//! What a run's page shows, as an experiment tracker shows a run: its settings and where its
//! data came from (relabel, reward version, labels, dataset), every evaluation of it in one
//! list (those made during training and those asked for afterwards, each with its seed,
//! episodes and standard error), and the comparison of several runs by the settings that
//! differ between them.

use super::runs::RunView;
use super::{App, AppError, AppResult};
use crate::learn::pipeline::{self, TrainSpec};
use crate::learn::run::RunDir;
use crate::store::{DatasetRow, RelabelRow, RewardVersionRow};
use serde::Serialize;
use serde_json::Value;
use std::collections::BTreeMap;

/// The most runs one comparison holds (a query names them; the page stays one table).
pub const MAX_COMPARED: usize = 20;

/// `(field, value)` rows of a table.
type Fields = Vec<(String, String)>;

/// One evaluation of a run's policy, wherever it was made.
#[derive(Debug, Clone, Serialize)]
pub struct EvalLine {
    /// `in training` (the periodic evaluation at `step`) or `on demand` (Evaluate).
    pub when: &'static str,
    /// The training step of the policy evaluated (the run's last for an on-demand one).
    pub step: Option<u64>,
    /// Which policy: `current`, `last` or `best`.
    pub policy: &'static str,
    /// Episodes averaged.
    pub episodes: u64,
    /// Seed of episode 0.
    pub seed: u64,
    /// Normalized score (or return where the environment has no references) and its
    /// standard error over the episodes.
    pub score: Option<Score>,
    /// The on-demand evaluation's id (its replay and MCAP); `None` for one made in training.
    pub evaluation_id: Option<i64>,
    /// An on-demand evaluation still running.
    pub pending: bool,
}

/// Where a run's data came from.
#[derive(Debug, Clone, Serialize)]
pub struct RunLineage {
    /// The relabeled dataset (`None`: the true reward of the project's dataset).
    pub relabel: Option<RelabelRow>,
    /// The reward version that relabeled it.
    pub reward_version: Option<RewardVersionRow>,
    /// The project's dataset.
    pub dataset: Option<DatasetRow>,
}

/// The run page's data.
#[derive(Debug, Clone, Serialize)]
pub struct RunHome {
    /// The run, its job, summary and on-demand evaluations.
    pub view: RunView,
    /// What it was launched with (paths left out).
    pub settings: Vec<(String, String)>,
    /// The learner's resolved config, field by field.
    pub config: Vec<(String, String)>,
    /// Its data's lineage.
    pub lineage: RunLineage,
    /// Every evaluation, in training first (by step), then on demand (by id).
    pub evaluations: Vec<EvalLine>,
}

/// Several runs side by side: the settings and config fields whose values differ (a field
/// that one run lacks differs), and each run's scores.
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    /// The runs, in the order asked.
    pub runs: Vec<RunView>,
    /// Each differing field with its value per run (`—` where a run has no such field).
    pub differing: Vec<(String, Vec<String>)>,
    /// How many fields are the same in every run (not shown).
    pub same: usize,
}

/// A JSON value as a table cell: strings bare, everything else as JSON.
fn shown(v: &Value) -> String {
    v.as_str().map_or_else(|| v.to_string(), str::to_string)
}

/// The settings of a spec a researcher chose (paths and provenance left out: the lineage
/// card shows those).
fn settings_of(spec: &TrainSpec) -> Vec<(String, String)> {
    let opt = |v: Option<usize>, none: &str| v.map_or_else(|| none.to_string(), |v| v.to_string());
    vec![
        ("algo".into(), spec.algo.name().into()),
        ("reward".into(), shown(&serde_json::to_value(spec.reward).expect("serializes"))),
        ("env".into(), spec.env.clone().unwrap_or_else(|| "the dataset's task".into())),
        ("steps".into(), opt(spec.steps, "the learner's default")),
        ("seed".into(), spec.seed.to_string()),
        ("preset".into(), spec.preset.clone().unwrap_or_else(|| "default".into())),
        ("eval_every".into(), opt(spec.eval_every, "steps / 10")),
        ("eval_episodes".into(), spec.eval_episodes.to_string()),
        ("eval_seed".into(), spec.eval_seed.to_string()),
        ("checkpoint_every".into(), opt(spec.checkpoint_every, "at each evaluation")),
    ]
}

/// The score an evaluation report or record shows: normalized where the environment has
/// references, else the mean return (said so when shown); with its standard error.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Score {
    /// Normalized score, or the mean return.
    pub value: f64,
    /// Its standard error over the episodes.
    pub se: Option<f64>,
    /// `value` is a return: the environment (a Gymnasium id without D4RL references, such as
    /// `gym:Pendulum-v1`) has no scores to normalize by.
    pub is_return: bool,
}

impl Score {
    /// The score of a report, a metrics record or a summary point; `None` when it has none.
    pub fn of(r: &Value) -> Option<Score> {
        match r["normalized_score_mean"].as_f64() {
            Some(value) => Some(Score { value, se: r["normalized_score_se"].as_f64(), is_return: false }),
            None => Some(Score {
                value: r["return_mean"].as_f64()?,
                se: r["return_se"].as_f64(),
                is_return: true,
            }),
        }
    }
}

impl std::fmt::Display for Score {
    /// `81.2 ± 3.1`, or `return -812.3 ± 40.1`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.is_return {
            f.write_str("return ")?;
        }
        write!(f, "{:.1}", self.value)?;
        match self.se {
            Some(se) => write!(f, " ± {se:.1}"),
            None => Ok(()),
        }
    }
}

impl App {
    /// The run's spec as its row stores it; a spec that does not read (a row written by
    /// hand, a preflab too old) is said in words where the settings would be.
    fn spec_of(view: &RunView) -> Result<TrainSpec, String> {
        serde_json::from_str(&view.run.spec_json)
            .map_err(|e| format!("run {}: its stored spec: {e}", view.run.id))
    }

    /// The resolved config the run trained with: its folder's `run.json` once it started
    /// (what the learner really got), else the spec resolved as the launch checked it.
    async fn run_config(&self, view: &RunView, spec: &TrainSpec) -> AppResult<Value> {
        let run_json = RunDir::new(self.data_path(&view.run.path)?).run_json();
        let recorded = tokio::task::spawn_blocking(move || {
            let text = std::fs::read_to_string(run_json).ok()?;
            serde_json::from_str::<Value>(&text).ok()?.get("config").cloned()
        })
        .await
        .map_err(|e| AppError::Internal(e.to_string()))?;
        match recorded {
            Some(c) => Ok(c),
            None => pipeline::resolve_config(spec, spec.env.as_deref())
                .or_else(|e| Ok(Value::String(format!("not resolved: {e}")))),
        }
    }

    /// Settings and config of a run as `(field, value)` rows.
    async fn run_fields(&self, view: &RunView) -> AppResult<(Option<TrainSpec>, Fields, Fields)> {
        let spec = match Self::spec_of(view) {
            Ok(s) => s,
            Err(e) => return Ok((None, vec![("spec".into(), e)], Vec::new())),
        };
        let config = match self.run_config(view, &spec).await? {
            Value::Object(m) => m.iter().map(|(k, v)| (k.clone(), shown(v))).collect(),
            other => vec![("config".into(), shown(&other))],
        };
        let settings = settings_of(&spec);
        Ok((Some(spec), settings, config))
    }

    /// The in-training evaluations of a run that ended without a summary (cancelled or
    /// failed), as a summary holds them: `{"last": point, "best": point}`, the best by score;
    /// `None` when it logged no evaluation. (The runs table showed "-" for such a run.)
    pub async fn scores_so_far(&self, view: &RunView) -> AppResult<Option<Value>> {
        let metrics = RunDir::new(self.data_path(&view.run.path)?).metrics();
        let evals = tokio::task::spawn_blocking(move || super::live::read_all_metrics(&metrics, true))
            .await
            .map_err(|e| AppError::Internal(e.to_string()))?;
        let value = |r: &Value| Score::of(r).map_or(f64::NEG_INFINITY, |s| s.value);
        let best = evals.iter().max_by(|a, b| value(a).total_cmp(&value(b)));
        Ok(match (evals.last(), best) {
            (Some(last), Some(best)) => Some(serde_json::json!({"last": last, "best": best})),
            _ => None,
        })
    }

    /// Everything the run page shows.
    pub async fn run_home(&self, id: i64) -> AppResult<RunHome> {
        let view = self.run(id).await?;
        let (spec, settings, config) = self.run_fields(&view).await?;
        let (eval_episodes, eval_seed) =
            spec.as_ref().map_or((0, 0), |s| (s.eval_episodes as u64, s.eval_seed));
        let relabel = match view.run.relabel_id {
            Some(r) => Some(self.store.relabel(r).await?),
            None => None,
        };
        let reward_version = match &relabel {
            Some(r) => Some(self.store.reward_version(r.reward_version_id).await?),
            None => None,
        };
        let dataset = match self.store.project(view.run.project_id).await?.dataset_id {
            Some(d) => Some(self.store.dataset(d).await?),
            None => None,
        };
        let metrics = RunDir::new(self.data_path(&view.run.path)?).metrics();
        let records = tokio::task::spawn_blocking(move || super::live::read_all_metrics(&metrics, true))
            .await
            .map_err(|e| AppError::Internal(e.to_string()))?;
        let mut evaluations: Vec<EvalLine> = records
            .iter()
            .map(|r| {
                let score = Score::of(r);
                EvalLine {
                    when: "in training",
                    step: r["step"].as_u64(),
                    policy: "current",
                    episodes: r["episodes"].as_u64().unwrap_or(eval_episodes),
                    seed: eval_seed,
                    score,
                    evaluation_id: None,
                    pending: false,
                }
            })
            .collect();
        let last_step = view.summary.as_ref().and_then(|s| s["steps"].as_u64());
        for e in &view.evaluations {
            let report: Option<Value> = e.report_json.as_deref().and_then(|r| serde_json::from_str(r).ok());
            let score = report.as_ref().and_then(Score::of);
            let best_step = view.summary.as_ref().and_then(|s| s["best"]["step"].as_u64());
            evaluations.push(EvalLine {
                when: "on demand",
                step: if e.best == 1 { best_step } else { last_step },
                policy: if e.best == 1 { "best" } else { "last" },
                episodes: e.episodes as u64,
                seed: e.seed as u64,
                score,
                evaluation_id: Some(e.id),
                pending: report.is_none(),
            });
        }
        Ok(RunHome {
            settings,
            config,
            lineage: RunLineage { relabel, reward_version, dataset },
            evaluations,
            view,
        })
    }

    /// Runs of one project side by side by the fields that differ between them.
    pub async fn compare_runs(&self, project_id: i64, ids: &[i64]) -> AppResult<Comparison> {
        if ids.len() < 2 {
            return Err(AppError::Invalid("choose at least two runs to compare".into()));
        }
        if ids.len() > MAX_COMPARED {
            return Err(AppError::Invalid(format!("at most {MAX_COMPARED} runs compare at once")));
        }
        let mut runs = Vec::new();
        let mut fields: Vec<BTreeMap<String, String>> = Vec::new();
        for &id in ids {
            let view = self.run(id).await?;
            if view.run.project_id != project_id {
                return Err(AppError::NotFound(format!("run {id} not found in project {project_id}")));
            }
            let (_, settings, config) = self.run_fields(&view).await?;
            let mut f: BTreeMap<String, String> = settings.into_iter().collect();
            f.insert(
                "data".into(),
                view.run.relabel_id.map_or("the true reward".into(), |r| format!("relabel {r}")),
            );
            f.extend(config.into_iter().map(|(k, v)| (format!("config.{k}"), v)));
            fields.push(f);
            runs.push(view);
        }
        let mut keys: Vec<&String> = fields.iter().flat_map(|f| f.keys()).collect();
        keys.sort();
        keys.dedup();
        let (mut differing, mut same) = (Vec::new(), 0);
        for k in keys {
            let values: Vec<String> =
                fields.iter().map(|f| f.get(k).cloned().unwrap_or_else(|| "—".into())).collect();
            if values.iter().all(|v| *v == values[0]) {
                same += 1;
            } else {
                differing.push((k.clone(), values));
            }
        }
        Ok(Comparison { runs, differing, same })
    }
}

#[cfg(test)]
mod tests {
    use super::Score;
    use serde_json::json;

    #[test]
    fn a_score_is_normalized_where_it_can_be_and_a_return_says_so() {
        let normalized =
            json!({"normalized_score_mean": 81.23, "normalized_score_se": 3.06, "return_mean": 4000.0});
        assert_eq!(Score::of(&normalized).unwrap().to_string(), "81.2 ± 3.1");
        // gym:Pendulum-v1 has no reference scores: its report's normalized score is null.
        let pendulum = json!({"normalized_score_mean": null, "return_mean": -812.34, "return_se": 40.12});
        assert_eq!(Score::of(&pendulum).unwrap().to_string(), "return -812.3 ± 40.1");
        assert_eq!(Score::of(&json!({"return_mean": 5.0})).unwrap().to_string(), "return 5.0");
        assert_eq!(Score::of(&json!(null)), None);
    }
}
