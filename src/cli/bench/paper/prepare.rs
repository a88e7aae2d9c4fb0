//! A task's data made once per pipeline seed: the dataset, its labels, the reward ensemble and
//! the relabeled files, each step skipped when its output exists and was made the same way.
//!
//! A run's seed is the whole pipeline's ([`Pipeline`]): seed i generates its own dataset, asks
//! its own queries of the teacher and initializes its own reward ensemble, so the spread over
//! seeds holds the reward's bias as well as the policy's. `--fix` holds parts at the split's
//! first seed. A D4RL task's dataset and crowd labels are files: only its reward varies.

use super::tasks::{Budget, Task, TaskData};
use super::{preflab, s};
use anyhow::{Context, bail};
use serde_json::Value;
use std::path::{Path, PathBuf};

/// The seeds of one pipeline of a task and the folder its data are made in.
pub(super) struct Pipeline {
    /// Seed of the generated dataset (`dataset generate --seed`).
    pub(super) data: u64,
    /// Seed of the teacher's queries and answers (`labels teach --seed`).
    pub(super) labels: u64,
    /// Seed of the reward ensemble's initialization and batches.
    pub(super) reward: u64,
    /// Where its dataset, labels, reward and relabeled files are made.
    pub(super) dir: PathBuf,
}

impl Pipeline {
    /// The pipeline of run seed `seed`: every part drawn from it but those `--fix` holds.
    pub(super) fn of(t: &Task, b: &Budget, seed: u64) -> Pipeline {
        let base = b.split.first_seed();
        let generated = matches!(t.data, TaskData::Generate(_));
        let pick = |part: &str| {
            let files = !generated && part != "reward";
            if files || b.fix.iter().any(|f| f == part) { base } else { seed }
        };
        let (data, labels, reward) = (pick("data"), pick("labels"), pick("reward"));
        let dir = t.dir.join(format!("pipeline-d{data}-l{labels}-r{reward}"));
        Pipeline { data, labels, reward, dir }
    }

    /// The unlabeled dataset.
    pub(super) fn dataset(&self, t: &Task) -> PathBuf {
        match &t.data {
            TaskData::Generate(_) => self.dir.join("dataset.hdf5"),
            TaskData::D4rl { file, .. } => file.clone(),
        }
    }
}

/// What a task's pipeline was prepared from: for d4rl the SHA-256 of the dataset file and of
/// the task's label triple, for built-in datasets what was generated; the labels' and the
/// reward's sizes; and the pipeline's seeds.
pub(super) fn preparation(t: &Task, b: &Budget, pipe: &Pipeline) -> anyhow::Result<Value> {
    let mut record = serde_json::Map::new();
    record.insert(
        "pipeline".into(),
        serde_json::json!({"data_seed": pipe.data, "labels_seed": pipe.labels, "reward_seed": pipe.reward}),
    );
    match &t.data {
        TaskData::Generate(ds) => {
            record.insert("env".into(), s(ds.env).into());
            record.insert("policy".into(), s(ds.policy).into());
            // Revision 1 is left out, so that records made before revisions were counted keep
            // their hashes.
            let revision = ds.policy.parse::<crate::data::generate::PolicyKind>().map_or(1, |p| p.revision());
            if revision > 1 {
                record.insert("generator_revision".into(), revision.into());
            }
            record.insert("rows".into(), b.rows(ds).into());
            record.insert("queries".into(), b.queries.into());
            record.insert("segment".into(), b.segment.into());
        }
        TaskData::D4rl { file, labels } => {
            record.insert("dataset".into(), crate::data::sha256_file(file)?.into());
            let paper = t.paper.expect("d4rl tasks have a paper row");
            let mut pickles: Vec<PathBuf> = std::fs::read_dir(labels)?
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.file_name().is_some_and(|n| paper.names_this_task(&n.to_string_lossy())))
                .collect();
            pickles.sort();
            for p in &pickles {
                let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                record.insert(name, crate::data::sha256_file(p)?.into());
            }
        }
    }
    record.insert("reward_epochs".into(), b.reward_epochs.into());
    Ok(Value::Object(record))
}

/// A task's folder holds what was made from one source with one budget: the record is written
/// on first use, and a folder made otherwise is refused (resuming would mix the two).
pub(super) fn check_prepared(dir: &Path, now: &Value) -> anyhow::Result<()> {
    let record = dir.join("source.json");
    match std::fs::read_to_string(&record) {
        Ok(text) => {
            let before: Value =
                serde_json::from_str(&text).with_context(|| format!("{}", record.display()))?;
            if &before != now {
                bail!(
                    "{} was prepared from another dataset, label set or budget (its source.json: {before}; now: {now}): \
                     give another --out, or remove that folder to start over",
                    dir.display()
                );
            }
        }
        Err(_) => std::fs::write(&record, serde_json::to_string_pretty(now)?)?,
    }
    Ok(())
}

/// Dataset, labels, reward and relabeled datasets of one pipeline (each skipped when it exists).
pub(super) fn prepare(t: &Task, b: &Budget, pipe: &Pipeline, prep: &Value) -> anyhow::Result<()> {
    let dir = &pipe.dir;
    std::fs::create_dir_all(dir)?;
    check_prepared(dir, prep)?;
    let p = |f: &str| dir.join(f).display().to_string();
    let dataset = pipe.dataset(t).display().to_string();
    match &t.data {
        TaskData::Generate(ds) => {
            if !dir.join("dataset.hdf5").exists() {
                let steps = b.rows(ds);
                preflab(&[
                    s("dataset"),
                    s("generate"),
                    s("--env"),
                    s(ds.env),
                    s("--policy"),
                    s(ds.policy),
                    s("--steps"),
                    s(steps),
                    s("--seed"),
                    s(pipe.data),
                    s("--out"),
                    p("dataset.hdf5"),
                ])?;
            }
            if !dir.join("labels.jsonl").exists() {
                preflab(&[
                    s("labels"),
                    s("teach"),
                    s("--dataset"),
                    dataset.clone(),
                    s("--teacher"),
                    s("oracle"),
                    s("--queries"),
                    s(b.queries),
                    s("--len"),
                    s(b.segment),
                    s("--seed"),
                    s(pipe.labels),
                    s("--out"),
                    p("labels.jsonl"),
                ])?;
            }
        }
        TaskData::D4rl { labels, .. } => {
            if !dir.join("labels.jsonl").exists() {
                preflab(&[
                    s("labels"),
                    s("import"),
                    s("--format"),
                    s("uni-rlhf"),
                    s("--dir"),
                    labels.display().to_string(),
                    s("--dataset"),
                    dataset.clone(),
                    s("--env"),
                    t.name.clone(),
                    s("--out"),
                    p("labels.jsonl"),
                ])?;
            }
        }
    }
    if !dir.join("reward/config.json").exists() {
        let mut a = vec![
            s("reward"),
            s("train"),
            s("--dataset"),
            dataset.clone(),
            s("--labels"),
            p("labels.jsonl"),
            s("--out"),
            p("reward"),
            s("--set"),
            format!("seed={}", pipe.reward),
        ];
        if let Some(epochs) = b.reward_epochs {
            a.extend([s("--set"), format!("max_epochs={epochs}")]);
        }
        if let Some(d) = &b.device {
            a.extend([s("--set"), format!("device={d}")]);
        }
        preflab(&a)?;
    }
    for (file, norm) in [("relabeled.hdf5", "ensemble"), ("relabeled-raw.hdf5", "none")] {
        if !dir.join(file).exists() {
            let mut a = vec![
                s("relabel"),
                s("--dataset"),
                dataset.clone(),
                s("--reward"),
                p("reward"),
                s("--norm"),
                s(norm),
                s("--out"),
                p(file),
            ];
            if let Some(d) = &b.device {
                a.extend([s("--device"), d.clone()]);
            }
            preflab(&a)?;
        }
    }
    Ok(())
}
