//! The committed results table: one small JSON record per finished benchmark run (written by
//! `bench paper`, never edited by hand), and `preflab bench report`, which builds the tables
//! and learning-curve plots from the records alone.
//!
//! A record is named `<results>/<suite>/<dataset>/<method>-seed<N>-<hash>.json`, where the
//! hash is the SHA-256 of everything that decides the run's outcome: how the task's data and
//! labels were made, the training command (paths reduced to file names), the resolved config
//! of the learner (less the settings it never reads, [`identity`]) and the final evaluation's
//! episodes and seed. A run whose record exists is not trained again; a change of defaults
//! changes the hash, so the old records stay as they were and the report shows the newest
//! configuration of each cell.

use crate::learn::dtr::DtrConfig;
use anyhow::{Context, bail};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

/// The largest record file read (a record holds a curve of tens of points).
const MAX_RECORD_BYTES: u64 = 1 << 20;
/// The most records one report reads.
const MAX_RECORDS: usize = 100_000;
/// Folder depth walked under the results folder (`suite/dataset/record`).
const MAX_DEPTH: usize = 4;

/// A number that may be NaN (a time a run did not report): JSON writes NaN as `null`, so
/// `null` reads back as NaN.
fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// One evaluation of a run's learning curve.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Steps trained.
    pub step: usize,
    /// Normalized score of the mean return.
    #[serde(deserialize_with = "nan_if_null")]
    pub score: f64,
    /// Its standard error over the episodes.
    pub se: Option<f64>,
}

/// The evaluation of the last policy on fresh seeds, after training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FinalEval {
    /// Episodes.
    pub episodes: usize,
    /// Seed of episode 0.
    pub seed: u64,
    /// Normalized score of the mean return.
    #[serde(deserialize_with = "nan_if_null")]
    pub score: f64,
    /// Its standard error over the episodes.
    pub se: Option<f64>,
    /// Mean return.
    #[serde(deserialize_with = "nan_if_null")]
    pub return_mean: f64,
    /// Seconds it took.
    #[serde(deserialize_with = "nan_if_null")]
    pub seconds: f64,
}

/// One finished run of a benchmark.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    /// `builtin` or `d4rl`.
    pub suite: String,
    /// The table's row.
    pub dataset: String,
    /// The table's column (`DTR`, `Pb-DT`, ...).
    pub method: String,
    /// Seed of the run.
    pub seed: u64,
    /// Gradient steps trained.
    pub steps: usize,
    /// `steps` (equal steps) or `wallclock` (DTR's training time).
    pub protocol: String,
    /// SHA-256 of `inputs`.
    pub config_hash: String,
    /// What decides the outcome: the task's preparation, the command, the resolved config.
    pub inputs: Value,
    /// The commit the binary was built from (`-dirty` when the code differed from it).
    pub commit: String,
    /// preflab's version.
    pub preflab_version: String,
    /// The evaluations during training.
    pub curve: Vec<CurvePoint>,
    /// The last policy on fresh seeds: the number the table reports.
    pub final_eval: FinalEval,
    /// Seconds of gradient steps, over every invocation (evaluations left out).
    #[serde(deserialize_with = "nan_if_null")]
    pub train_seconds: f64,
    /// Seconds of the evaluations during training.
    #[serde(deserialize_with = "nan_if_null")]
    pub eval_seconds: f64,
    /// The machine it ran on.
    pub machine: String,
    /// How the validation split chose its tuned setting (the setting itself is in `inputs`):
    /// each grid value's mean validation score.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tuning: Option<Value>,
    /// When it finished (Unix seconds).
    pub finished_unix: u64,
}

/// A run's inputs as they decide its outcome: the resolved config without the settings its
/// learner never reads ([`DtrConfig::unread_settings`]: a Pb-DT run does not change when the
/// critics' or targets' defaults do, so its record stays its cell's).
pub fn identity(inputs: &Value) -> Value {
    let mut inputs = inputs.clone();
    let unread = inputs
        .get("config")
        .and_then(|c| serde_json::from_value::<DtrConfig>(c.clone()).ok())
        .map_or(&[][..], |c| c.unread_settings());
    if let Some(config) = inputs.get_mut("config").and_then(Value::as_object_mut) {
        for key in unread {
            config.remove(*key);
        }
    }
    inputs
}

/// The revisions of everything that decides the outcome of the run these inputs describe:
/// the environment's dynamics, the dataset generator and the teacher (generated datasets),
/// the reward learner, the policy learner and the evaluator, each the `REVISION` its module
/// declares. `None` for inputs that do not name a learner and an environment (`peer` records).
pub fn revisions(inputs: &Value) -> Option<Value> {
    use crate::learn::{dtr, evaluate, iql, reward, td3bc, teachers};
    let command = inputs["command"].as_array()?;
    let flag = |name: &str| command.windows(2).find(|w| w[0] == name).and_then(|w| w[1].as_str());
    let (algo, env) = (flag("--algo")?, flag("--env")?);
    let learner = match algo {
        "dt" | "dtr" => dtr::REVISION,
        "iql" => iql::REVISION,
        "td3bc" => td3bc::REVISION,
        _ => return None,
    };
    let mut out = serde_json::Map::new();
    out.insert("env".into(), crate::envs::dynamics_revision(env)?.into());
    out.insert("learner".into(), format!("{algo}@{learner}").into());
    out.insert("reward".into(), reward::REVISION.into());
    out.insert("evaluation".into(), evaluate::REVISION.into());
    if let Some(policy) = inputs["preparation"]["policy"].as_str() {
        let kind: crate::data::generate::PolicyKind = policy.parse().ok()?;
        let generator = format!("{}/{policy}@{}", crate::data::generate::REVISION, kind.revision());
        out.insert("generator".into(), generator.into());
        out.insert("teacher".into(), teachers::REVISION.into());
    }
    Some(Value::Object(out))
}

/// Why a record counts toward no cell, or `None` when it is current: made by a committed tree
/// under the whole-pipeline protocol, with the revisions today's code declares. A stale record
/// is kept (never edited or deleted) and listed by `bench report` and `bench stale`.
pub fn staleness(r: &RunRecord) -> Option<String> {
    if r.commit.ends_with("-dirty") || r.commit == "unknown" {
        return Some("made from an uncommitted tree (its `commit` ends in -dirty)".into());
    }
    let Some(recorded) = r.inputs.get("revisions") else {
        return Some(
            "made before records carried revisions (one dataset, label set and reward for every seed)".into(),
        );
    };
    let Some(now) = revisions(&r.inputs) else {
        return Some("names no learner and environment of today's code".into());
    };
    if recorded == &now {
        return None;
    }
    let changed: Vec<String> = now
        .as_object()
        .into_iter()
        .flatten()
        .filter(|(k, v)| recorded.get(k.as_str()) != Some(*v))
        .map(|(k, v)| {
            format!("{k} {} → {v}", recorded.get(k.as_str()).map_or("none".into(), |x| x.to_string()))
        })
        .collect();
    Some(format!("revisions changed since: {}", changed.join(", ")))
}

/// The record of a run with these inputs' [`identity`] under `root`: at its own path, or an
/// earlier record of the same method and seed whose inputs have the same identity (one made
/// before an unread setting's default changed).
pub fn find_record(
    root: &Path,
    suite: &str,
    dataset: &str,
    method: &str,
    seed: u64,
    inputs: &Value,
) -> anyhow::Result<Option<RunRecord>> {
    let hash = hash_inputs(&identity(inputs));
    if let Some(r) = read_record(&record_path(root, suite, dataset, method, seed, &hash))? {
        return Ok(Some(r));
    }
    let dir = root.join(suite).join(slug(dataset));
    let prefix = format!("{}-seed{seed}-", slug(method));
    let Ok(entries) = std::fs::read_dir(&dir) else { return Ok(None) };
    for e in entries.take(MAX_RECORDS) {
        let name = e?.file_name().to_string_lossy().into_owned();
        if let Some(rest) = name.strip_prefix(&prefix)
            && rest.len() == 12 + ".json".len()
            && rest.ends_with(".json")
            && let Some(r) = read_record(&dir.join(&name))?
            && r.method == method
            && hash_inputs(&identity(&r.inputs)) == hash
        {
            return Ok(Some(r));
        }
    }
    Ok(None)
}

/// The SHA-256 (hex) of a JSON value's text, objects' keys sorted (serde_json's maps are).
pub fn hash_inputs(inputs: &Value) -> String {
    hex::encode(Sha256::digest(inputs.to_string().as_bytes()))
}

/// A file name piece for a method (`DTR w/o EN` → `dtr-w-o-en`).
pub fn slug(name: &str) -> String {
    name.chars().map(|c| if c.is_ascii_alphanumeric() { c.to_ascii_lowercase() } else { '-' }).collect()
}

/// Where the record of (suite, dataset, method, seed, hash) lives under `root`.
pub fn record_path(root: &Path, suite: &str, dataset: &str, method: &str, seed: u64, hash: &str) -> PathBuf {
    root.join(suite).join(slug(dataset)).join(format!("{}-seed{seed}-{}.json", slug(method), &hash[..12]))
}

/// The record at `path`, if one was written there.
pub fn read_record(path: &Path) -> anyhow::Result<Option<RunRecord>> {
    match std::fs::metadata(path) {
        Err(_) => Ok(None),
        Ok(m) if m.len() > MAX_RECORD_BYTES => {
            bail!("{}: {} bytes, more than a record's {MAX_RECORD_BYTES}", path.display(), m.len())
        }
        Ok(_) => {
            let text = std::fs::read_to_string(path).with_context(|| path.display().to_string())?;
            Ok(Some(
                serde_json::from_str(&text)
                    .with_context(|| format!("{}: not a run record", path.display()))?,
            ))
        }
    }
}

/// Writes a record (through a temporary file, so a reader never sees half of one).
pub fn write_record(path: &Path, r: &RunRecord) -> anyhow::Result<()> {
    let dir = path.parent().context("a record path has a folder")?;
    std::fs::create_dir_all(dir).with_context(|| dir.display().to_string())?;
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_string_pretty(r)? + "\n")?;
    std::fs::rename(&tmp, path).with_context(|| path.display().to_string())?;
    Ok(())
}

/// This machine in a few words (CPU model and cores), for the records.
pub fn machine() -> String {
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    format!("{model}, {cores} cores")
}

/// Every record under `root` (at most [`MAX_RECORDS`], folders at most [`MAX_DEPTH`] deep).
pub fn load_all(root: &Path) -> anyhow::Result<Vec<RunRecord>> {
    fn walk(dir: &Path, depth: usize, out: &mut Vec<RunRecord>) -> anyhow::Result<()> {
        if depth > MAX_DEPTH {
            return Ok(());
        }
        let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| dir.display().to_string())?
            .flatten()
            .map(|e| e.path())
            .collect();
        entries.sort();
        for p in entries {
            if p.is_dir() {
                walk(&p, depth + 1, out)?;
            } else if p.extension().is_some_and(|e| e == "json") {
                if out.len() >= MAX_RECORDS {
                    bail!("{}: more than {MAX_RECORDS} records", dir.display());
                }
                if let Some(r) = read_record(&p)? {
                    out.push(r);
                }
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    if root.exists() {
        walk(root, 0, &mut out)?;
    }
    Ok(out)
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;
    use crate::cli::bench::report::cells;

    /// A record of `dataset`/`method`/`seed` scoring `score`, its config named by `hash`.
    pub(in crate::cli::bench) fn record(
        dataset: &str,
        method: &str,
        seed: u64,
        score: f64,
        hash: &str,
        finished: u64,
    ) -> RunRecord {
        RunRecord {
            suite: "builtin".into(),
            dataset: dataset.into(),
            method: method.into(),
            seed,
            steps: 100,
            protocol: "steps".into(),
            config_hash: hash.into(),
            inputs: serde_json::json!({"table_steps": 100, "command": ["train", "--seed", seed.to_string()],
                "config": {"seed": seed, "tau": hash}}),
            commit: "abc".into(),
            preflab_version: "0".into(),
            curve: vec![
                CurvePoint { step: 50, score: score / 2.0, se: None },
                CurvePoint { step: 100, score, se: None },
            ],
            final_eval: FinalEval {
                episodes: 50,
                seed: 7,
                score,
                se: Some(2.0),
                return_mean: score,
                seconds: 1.0,
            },
            train_seconds: 10.0,
            eval_seconds: 1.0,
            machine: "m".into(),
            tuning: None,
            finished_unix: finished,
        }
    }

    #[test]
    fn a_pb_dt_record_outlives_a_change_of_the_settings_it_does_not_read() {
        let dir = std::env::temp_dir().join(format!("preflab-identity-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let inputs = |config: DtrConfig| {
            serde_json::json!({"table_steps": 100, "command": ["train", "--algo", "dt"],
                "config": serde_json::to_value(config).unwrap()})
        };
        let dt = DtrConfig::preset("cpu", 5000, 300).unwrap().as_plain_dt();
        let (old, new) = (
            inputs(DtrConfig { tau: 0.049, ema_every: 1, ..dt.clone() }),
            inputs(DtrConfig { tau: 0.005, ema_every: 5, ..dt.clone() }),
        );
        assert_ne!(hash_inputs(&old), hash_inputs(&new));
        assert_eq!(hash_inputs(&identity(&old)), hash_inputs(&identity(&new)));
        // DTR reads its targets: there the change is a new configuration.
        let dtr = DtrConfig::preset("cpu", 5000, 300).unwrap();
        let dtr_old = inputs(DtrConfig { tau: 0.049, ..dtr.clone() });
        assert_ne!(hash_inputs(&identity(&dtr_old)), hash_inputs(&identity(&inputs(dtr))));
        // A setting Pb-DT reads still makes a new one.
        let lr = inputs(DtrConfig { lr: 1e-3, ..dt.clone() });
        assert_ne!(hash_inputs(&identity(&lr)), hash_inputs(&identity(&new)));

        // The record written under the old full hash is found for the new inputs, and only
        // for its own method and seed.
        let root = dir.join("results");
        let mut r = record("maze", "Pb-DT", 0, 5.0, &hash_inputs(&old), 1);
        r.inputs = old.clone();
        write_record(&record_path(&root, "builtin", "maze", "Pb-DT", 0, &r.config_hash), &r).unwrap();
        assert_eq!(find_record(&root, "builtin", "maze", "Pb-DT", 0, &new).unwrap(), Some(r.clone()));
        assert_eq!(find_record(&root, "builtin", "maze", "Pb-DT", 1, &new).unwrap(), None);
        assert_eq!(find_record(&root, "builtin", "maze", "DTR", 0, &new).unwrap(), None);
        assert_eq!(find_record(&root, "builtin", "maze", "Pb-DT", 0, &lr).unwrap(), None);
        // The report puts old and new records of one identity in one configuration.
        let mut r2 = record("maze", "Pb-DT", 1, 7.0, "x", 2);
        r2.inputs = new.clone();
        r2.inputs["command"] = serde_json::json!(["train", "--algo", "dt"]);
        let cs = cells(&[r.clone(), r2]);
        assert_eq!((cs.len(), cs[0].seeds.clone(), cs[0].superseded), (1, vec![0, 1], 0));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
