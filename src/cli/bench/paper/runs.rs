//! One method's run on one task and seed: its training command, the record that makes it
//! skippable, and the final evaluation of its last policy on fresh episodes.

use super::prepare::{Pipeline, prepare};
use super::tasks::{Budget, Method, Split, Task, grid};
use super::{preflab, s};
use crate::cli::bench::results::{self, CurvePoint, FinalEval, RunRecord, slug};
use crate::learn::run::RunDir;
use anyhow::{Context, bail};
use serde_json::Value;
use std::path::{Path, PathBuf};

/// The evaluations of a finished run, from its metrics log.
pub(super) fn curve(out: &Path) -> Vec<CurvePoint> {
    std::fs::read_to_string(RunDir::new(out).metrics())
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|v| v["kind"] == "eval")
        .filter_map(|v| {
            Some(CurvePoint {
                step: v["step"].as_u64()? as usize,
                score: v["normalized_score_mean"].as_f64()?,
                se: v["normalized_score_se"].as_f64(),
            })
        })
        .collect()
}

/// A command with the paths under the task's folder reduced to their file names and `--out`
/// left out, so that its hash does not depend on where the bench works.
pub(super) fn portable(args: &[String], dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    let mut it = args.iter();
    while let Some(x) = it.next() {
        if x == "--out" {
            it.next();
            continue;
        }
        let p = Path::new(x);
        out.push(match (p.starts_with(dir), p.file_name()) {
            (true, Some(name)) => name.to_string_lossy().into_owned(),
            _ => x.clone(),
        });
    }
    out
}

/// Where a bench writes and finds its run records.
pub(super) struct Recorder<'a> {
    pub(super) suite: &'a str,
    pub(super) results: Option<PathBuf>,
}

/// The setting a test run of `method` on task `t` takes from the validation split: the grid
/// value of its learner ([`grid`]) whose current validation records of this dataset and budget
/// have the best mean final score (the default on a tie), as `NAME=VALUE`, with the means
/// that chose it. `None` for a learner without a grid, an untuned column, the validation split
/// itself, the `d4rl` suite (the paper's per-task settings, Table D3 and Clean-Offline-RLHF's
/// configs, are its protocol) and a `--quick` smoke test that keeps no records. Refused when a
/// grid value has no current validation record.
pub(super) fn tuned_setting(
    t: &Task,
    method: &Method,
    b: &Budget,
    rec: &Recorder<'_>,
) -> anyhow::Result<Option<(String, Value)>> {
    let Some((base, param, values)) = grid(method.algo) else { return Ok(None) };
    if b.split == Split::Validation || method.untuned || rec.suite != "builtin" {
        return Ok(None);
    }
    let Some(root) = &rec.results else { return Ok(None) };
    let records = results::load_all(root)?;
    let mut means = serde_json::Map::new();
    let mut best: Option<(f64, &str)> = None;
    for value in values {
        let name = format!("{base}+{param}={value}");
        let scores: Vec<f64> = records
            .iter()
            .filter(|r| r.suite == rec.suite && r.dataset == t.name && r.method == name)
            .filter(|r| r.inputs["split"] == "validation" && r.inputs["table_steps"] == b.steps)
            .filter(|r| results::staleness(r).is_none())
            .map(|r| r.final_eval.score)
            .filter(|x| x.is_finite())
            .collect();
        if scores.is_empty() {
            bail!(
                "{} on {}: no current validation record of {name} at {} steps; run the sweep first: \
                 preflab bench paper --split validation --datasets {} --methods {base} --steps {}",
                method.name,
                t.name,
                b.steps,
                t.name,
                b.steps
            );
        }
        let mean = scores.iter().sum::<f64>() / scores.len() as f64;
        means.insert(value.to_string(), serde_json::json!({"mean": mean, "seeds": scores.len()}));
        // Strictly better: the default (the grid's first value) wins a tie.
        if best.is_none_or(|(m, _)| mean > m) {
            best = Some((mean, value));
        }
    }
    let (_, value) = best.expect("a grid has values");
    let chosen = format!("{param}={value}");
    Ok(Some((
        chosen.clone(),
        serde_json::json!({"setting": chosen, "default": format!("{param}={}", values[0]), "validation": means}),
    )))
}

/// Trains one method on one task and seed for `steps` into `dir/protocol/slug-seedN`, then
/// evaluates its last policy on `final_episodes` fresh episodes, and records both. A run
/// whose record exists (same inputs) is taken from it; a half-trained one resumes.
#[allow(clippy::too_many_arguments)]
pub(super) fn run_method(
    t: &Task,
    pipe: &Pipeline,
    prep: &Value,
    method: &Method,
    seed: u64,
    b: &Budget,
    protocol: &str,
    steps: usize,
    rec: &Recorder<'_>,
) -> anyhow::Result<RunRecord> {
    let (name, algo, reward, sets) = (method.name.as_str(), method.algo, method.reward, &method.sets);
    let out = t.dir.join(b.split.name()).join(protocol).join(format!("{}-seed{seed}", slug(name)));
    let file = if reward == "relabeled-raw" { "relabeled-raw.hdf5" } else { "relabeled.hdf5" };
    let tuned = tuned_setting(t, method, b, rec)?;
    let dt_like = algo == "dt" || algo == "dtr";
    let mut a = vec![
        s("train"),
        s("--algo"),
        s(algo),
        s("--dataset"),
        pipe.dir.join(file).display().to_string(),
        s("--env"),
        t.env.clone(),
    ];
    a.extend([s("--steps"), s(steps), s("--seed"), s(seed), s("--out"), out.display().to_string()]);
    a.extend([
        s("--eval-every"),
        s(b.eval_every(steps)),
        s("--eval-episodes"),
        s(b.episodes),
        s("--log-every"),
        s(50),
        s("--json"),
    ]);
    if b.split != Split::Test {
        a.extend([s("--eval-seed"), s(b.split.eval_seed())]);
    }
    if reward == "ground-truth" {
        a.extend([s("--reward"), s("ground-truth")]);
    }
    if dt_like && let Some(preset) = b.preset {
        a.extend([s("--preset"), s(preset)]);
    }
    // Later wins: the task's settings (Table D3), the budget's network (--quick's context
    // over the task's), then the method's own (an ablation's η_max = 0 over the task's).
    let mut all_sets: Vec<String> = Vec::new();
    if dt_like {
        all_sets.extend(t.dt_sets.iter().cloned());
        if algo == "dtr" {
            all_sets.extend(t.dtr_sets.iter().cloned());
        }
        all_sets.extend(b.dt_sets.iter().map(|x| x.to_string()));
    } else {
        if algo == "iql" {
            all_sets.extend(t.iql_sets.iter().cloned());
        }
        all_sets.extend(b.mlp_sets.iter().map(|x| x.to_string()));
    }
    // The validation split's choice, then the method's own (an ablation's η_max = 0 wins).
    all_sets.extend(tuned.iter().map(|(set, _)| set.clone()));
    all_sets.extend(sets.iter().cloned());
    for x in all_sets {
        a.extend([s("--set"), x]);
    }
    // What decides the outcome, hashed: the record of a run with the same inputs is the run.
    let mut print = a.clone();
    print.push(s("--print-config"));
    let config: Value = serde_json::from_str(preflab(&print)?.trim()).context("train --print-config")?;
    let mut inputs = serde_json::json!({
        "suite": rec.suite, "dataset": t.name, "preparation": prep, "method": name, "protocol": protocol,
        "command": portable(&a, &t.dir), "config": config, "table_steps": b.steps,
        "final_eval": {"episodes": b.final_episodes, "seed": b.split.final_seed()},
        "split": b.split.name(),
    });
    if let Some((setting, _)) = &tuned {
        inputs["tuned"] = Value::String(setting.clone());
    }
    inputs["revisions"] = results::revisions(&inputs).context("the revisions of a bench run")?;
    let hash = results::hash_inputs(&results::identity(&inputs));
    let record_path =
        rec.results.as_ref().map(|r| results::record_path(r, rec.suite, &t.name, name, seed, &hash));
    if let Some(root) = &rec.results
        && let Some(r) = results::find_record(root, rec.suite, &t.name, name, seed, &inputs)?
    {
        return Ok(r);
    }
    prepare(t, b, pipe, prep).with_context(|| format!("preparing {}", t.name))?;
    let finished = std::fs::read_to_string(RunDir::new(&out).run_json())
        .ok()
        .and_then(|text| serde_json::from_str::<Value>(&text).ok())
        .filter(|v| v["summary"].is_object())
        .map(|v| v["summary"].clone());
    // A finished run is reused only for the command that made it (on whichever device: the
    // device is added after the record is taken).
    let asked = serde_json::json!(a);
    let command_file = out.join("bench-command.json");
    let summary = match finished {
        Some(done) => {
            let before = std::fs::read_to_string(&command_file)
                .ok()
                .and_then(|t| serde_json::from_str::<Value>(&t).ok());
            if before.as_ref() != Some(&asked) {
                bail!(
                    "{} was trained by another command than this bench's (its bench-command.json: {}): \
                     give another --out, or remove that folder to train it again",
                    out.display(),
                    before.map_or("missing".into(), |v| v.to_string())
                );
            }
            done
        }
        None => {
            std::fs::create_dir_all(&out)?;
            std::fs::write(&command_file, asked.to_string())?;
            let mut a = a.clone();
            if let Some(d) = &b.device {
                a.extend([s("--device"), d.clone()]);
            }
            let text = preflab(&a)?;
            serde_json::from_str(text.trim()).with_context(|| format!("train printed no JSON: {text}"))?
        }
    };
    let final_eval = final_evaluation(t, &out, b)?;
    let r = RunRecord {
        suite: rec.suite.to_string(),
        dataset: t.name.clone(),
        method: name.to_string(),
        seed,
        steps,
        protocol: protocol.to_string(),
        config_hash: hash,
        inputs,
        commit: env!("PREFLAB_COMMIT").to_string(),
        preflab_version: env!("CARGO_PKG_VERSION").to_string(),
        curve: curve(&out),
        final_eval,
        train_seconds: summary["train_seconds"].as_f64().unwrap_or(f64::NAN),
        eval_seconds: summary["eval_seconds"].as_f64().unwrap_or(f64::NAN),
        machine: results::machine(),
        tuning: tuned.map(|(_, why)| why),
        finished_unix: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs()),
    };
    if let Some(path) = &record_path {
        results::write_record(path, &r)?;
    }
    Ok(r)
}

/// The last policy of the run in `out` on `final_episodes` episodes from the split's final seed
/// (kept in `out/final-eval.json`, reused when it was made with the same episodes).
pub(super) fn final_evaluation(t: &Task, out: &Path, b: &Budget) -> anyhow::Result<FinalEval> {
    let kept = out.join("final-eval.json");
    let report: Value =
        match std::fs::read_to_string(&kept).ok().and_then(|x| serde_json::from_str::<Value>(&x).ok()) {
            Some(v) if v["episodes"] == b.final_episodes && v["seed"] == b.split.final_seed() => v,
            _ => {
                let mut a = vec![
                    s("eval"),
                    s("--policy"),
                    out.display().to_string(),
                    s("--env"),
                    t.env.clone(),
                    s("--episodes"),
                    s(b.final_episodes),
                    s("--seed"),
                    s(b.split.final_seed()),
                    s("--json"),
                ];
                if let Some(d) = &b.device {
                    a.extend([s("--device"), d.clone()]);
                }
                let text = preflab(&a)?;
                let v: Value = serde_json::from_str(text.trim())
                    .with_context(|| format!("eval printed no JSON: {text}"))?;
                std::fs::write(&kept, v.to_string())?;
                v
            }
        };
    Ok(FinalEval {
        episodes: b.final_episodes,
        seed: b.split.final_seed(),
        score: report["normalized_score_mean"].as_f64().unwrap_or(f64::NAN),
        se: report["normalized_score_se"].as_f64(),
        return_mean: report["return_mean"].as_f64().unwrap_or(f64::NAN),
        seconds: report["seconds"].as_f64().unwrap_or(f64::NAN),
    })
}
