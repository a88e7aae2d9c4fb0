//! `preflab bench paper`: a reproduction of the paper's Table 1 on built-in datasets. For each
//! dataset: generate it, label pairs with the oracle teacher, train the reward ensemble,
//! relabel (with and without ensemble normalization); then train every method over several
//! seeds and print normalized scores (mean ± std and the 95% t-interval over seeds) at the last
//! and at the best evaluation, with an average row and the wall time.
//!
//! Every step is a `preflab` subcommand run as a child process into a folder under `--out`, and
//! a step whose output exists is skipped, so an interrupted bench resumes where it stopped (a
//! half-trained run resumes from its checkpoint).

use super::print_json;
use anyhow::{Context, bail};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

/// Arguments of `preflab bench paper`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Dataset suite (only `builtin` so far).
    #[arg(long, default_value = "builtin")]
    suite: String,
    /// Seeds per method.
    #[arg(long, default_value_t = 3)]
    seeds: u64,
    /// A run under 5 minutes: smaller datasets, networks and budgets (a smoke test of the
    /// whole pipeline, not a measurement).
    #[arg(long)]
    quick: bool,
    /// Only these datasets (names as in the table; default: all).
    #[arg(long, value_delimiter = ',')]
    datasets: Vec<String>,
    /// Only these methods (names as in the table, e.g. `DTR,Pb-DT`; default: all).
    #[arg(long, value_delimiter = ',')]
    methods: Vec<String>,
    /// Working folder (resumable).
    #[arg(long, default_value = "bench-paper")]
    out: PathBuf,
    /// Print one JSON object instead of tables.
    #[arg(long)]
    json: bool,
}

struct DatasetSpec {
    name: &'static str,
    env: &'static str,
    policy: &'static str,
    steps: usize,
}

const BUILTIN: [DatasetSpec; 5] = [
    DatasetSpec {
        name: "maze-medium-replay",
        env: "point-maze-medium-dense",
        policy: "medium-replay",
        steps: 100_000,
    },
    DatasetSpec {
        name: "maze-large-replay",
        env: "point-maze-large-dense",
        policy: "medium-replay",
        steps: 100_000,
    },
    DatasetSpec {
        name: "maze-medium-expert",
        env: "point-maze-medium-dense",
        policy: "medium-expert",
        steps: 100_000,
    },
    DatasetSpec { name: "pendulum-replay", env: "pendulum", policy: "medium-replay", steps: 50_000 },
    // D4RL maze2d's own generation: legs between random non-goal cells, so reaching the goal
    // needs stitching.
    DatasetSpec {
        name: "maze-medium-stitch",
        env: "point-maze-medium-dense",
        policy: "waypoints",
        steps: 100_000,
    },
];

/// The methods, in table order: (name, algo, reward file, extra settings).
const METHODS: [(&str, &str, &str, &[&str]); 8] = [
    ("Pb-IQL", "iql", "relabeled", &[]),
    ("Pb-TD3BC", "td3bc", "relabeled", &[]),
    ("Pb-DT", "dt", "relabeled", &[]),
    ("DTR", "dtr", "relabeled", &[]),
    ("DTR eta=0", "dtr", "relabeled", &["eta_max=0"]),
    ("DTR const eta", "dtr", "relabeled", &["eta_schedule=constant"]),
    ("DTR w/o EN", "dtr", "relabeled-raw", &[]),
    ("DTR oracle r", "dtr", "ground-truth", &[]),
];

struct Budget {
    dataset_scale: f64,
    queries: usize,
    segment: usize,
    reward_epochs: usize,
    dt_steps: usize,
    mlp_steps: usize,
    evals: usize,
    episodes: usize,
    dt_sets: Vec<&'static str>,
}

impl Budget {
    fn new(quick: bool) -> Budget {
        if quick {
            Budget {
                dataset_scale: 0.2,
                queries: 200,
                segment: 25,
                reward_epochs: 5,
                dt_steps: 60,
                mlp_steps: 400,
                evals: 1,
                episodes: 2,
                dt_sets: vec![
                    "embed_dim=64",
                    "n_layer=1",
                    "n_head=2",
                    "n_inner=256",
                    "context_len=5",
                    "batch_size=32",
                    "critic_hidden=64",
                    "selection=argmax",
                ],
            }
        } else {
            Budget {
                dataset_scale: 1.0,
                queries: 500,
                segment: 50,
                reward_epochs: 50,
                dt_steps: 600,
                mlp_steps: 6000,
                evals: 3,
                episodes: 5,
                dt_sets: vec![
                    "embed_dim=128",
                    "n_layer=2",
                    "n_head=4",
                    "n_inner=512",
                    "context_len=10",
                    "batch_size=64",
                    "critic_hidden=128",
                    "selection=argmax",
                ],
            }
        }
    }
}

fn preflab(args: &[String]) -> anyhow::Result<String> {
    let mut exe = std::env::current_exe().context("locating the preflab binary")?;
    // Rebuilt while the bench runs: Linux reports the old inode as "PATH (deleted)"; the new
    // binary at PATH takes over (the CLI it drives is the same).
    if !exe.exists()
        && let Some(live) = exe.to_str().and_then(|p| p.strip_suffix(" (deleted)"))
    {
        exe = PathBuf::from(live);
    }
    let out = Command::new(&exe)
        .args(args)
        .output()
        .with_context(|| format!("running preflab {}", args.join(" ")))?;
    if !out.status.success() {
        bail!("preflab {} failed: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim());
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

fn s(x: impl ToString) -> String {
    x.to_string()
}

/// Student-t 97.5% quantiles for 1..=10 degrees of freedom (then the normal 1.96 as a floor).
fn t975(df: usize) -> f64 {
    const T: [f64; 10] = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228];
    if df == 0 { f64::NAN } else { T.get(df - 1).copied().unwrap_or(1.96) }
}

/// Mean, sample std and 95% half-width.
fn stats(x: &[f64]) -> (f64, f64, f64) {
    let n = x.len();
    let mean = x.iter().sum::<f64>() / n.max(1) as f64;
    if n < 2 {
        return (mean, f64::NAN, f64::NAN);
    }
    let sd = (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt();
    (mean, sd, t975(n - 1) * sd / (n as f64).sqrt())
}

fn prepare(ds: &DatasetSpec, b: &Budget, dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir)?;
    let p = |f: &str| dir.join(f).display().to_string();
    if !dir.join("dataset.hdf5").exists() {
        let steps = ((ds.steps as f64 * b.dataset_scale) as usize).max(5000);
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
            s(0),
            s("--out"),
            p("dataset.hdf5"),
        ])?;
    }
    if !dir.join("labels.jsonl").exists() {
        preflab(&[
            s("labels"),
            s("teach"),
            s("--dataset"),
            p("dataset.hdf5"),
            s("--teacher"),
            s("oracle"),
            s("--queries"),
            s(b.queries),
            s("--len"),
            s(b.segment),
            s("--out"),
            p("labels.jsonl"),
        ])?;
    }
    if !dir.join("reward/config.json").exists() {
        preflab(&[
            s("reward"),
            s("train"),
            s("--dataset"),
            p("dataset.hdf5"),
            s("--labels"),
            p("labels.jsonl"),
            s("--out"),
            p("reward"),
            s("--set"),
            format!("max_epochs={}", b.reward_epochs),
        ])?;
    }
    for (file, norm) in [("relabeled.hdf5", "ensemble"), ("relabeled-raw.hdf5", "none")] {
        if !dir.join(file).exists() {
            preflab(&[
                s("relabel"),
                s("--dataset"),
                p("dataset.hdf5"),
                s("--reward"),
                p("reward"),
                s("--norm"),
                s(norm),
                s("--out"),
                p(file),
            ])?;
        }
    }
    Ok(())
}

fn run_method(
    ds: &DatasetSpec,
    method: &(&str, &str, &str, &[&str]),
    seed: u64,
    b: &Budget,
    dir: &Path,
) -> anyhow::Result<Value> {
    let (name, algo, reward, sets) = *method;
    let slug: String =
        name.chars().map(|c| if c.is_ascii_alphanumeric() { c.to_ascii_lowercase() } else { '-' }).collect();
    let out = dir.join(format!("{slug}-seed{seed}"));
    if let Ok(text) = std::fs::read_to_string(out.join("run.json"))
        && let Ok(v) = serde_json::from_str::<Value>(&text)
        && v["summary"].is_object()
    {
        return Ok(v["summary"].clone());
    }
    let file = if reward == "relabeled-raw" { "relabeled-raw.hdf5" } else { "relabeled.hdf5" };
    let dt_like = algo == "dt" || algo == "dtr";
    let steps = if dt_like { b.dt_steps } else { b.mlp_steps };
    let mut a = vec![
        s("train"),
        s("--algo"),
        s(algo),
        s("--dataset"),
        dir.join(file).display().to_string(),
        s("--env"),
        s(ds.env),
    ];
    a.extend([s("--steps"), s(steps), s("--seed"), s(seed), s("--out"), out.display().to_string()]);
    a.extend([
        s("--eval-every"),
        s((steps / b.evals).max(1)),
        s("--eval-episodes"),
        s(b.episodes),
        s("--log-every"),
        s(50),
        s("--json"),
    ]);
    if reward == "ground-truth" {
        a.extend([s("--reward"), s("ground-truth")]);
    }
    let mut all_sets: Vec<&str> = sets.to_vec();
    if dt_like {
        all_sets.extend(b.dt_sets.iter().copied());
    } else if b.dataset_scale < 1.0 {
        all_sets.push("hidden=64");
    }
    for x in all_sets {
        a.extend([s("--set"), s(x)]);
    }
    let text = preflab(&a)?;
    serde_json::from_str(text.trim()).with_context(|| format!("train printed no JSON: {text}"))
}

/// Runs the benchmark.
pub fn run(a: Args) -> anyhow::Result<()> {
    if a.suite != "builtin" {
        bail!("--suite {}: only `builtin` exists (D4RL suites need the Gymnasium worker bridge)", a.suite);
    }
    if a.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    let t0 = Instant::now();
    let b = Budget::new(a.quick);
    for d in &a.datasets {
        if !BUILTIN.iter().any(|x| x.name == d) {
            bail!("--datasets {d}: one of {}", BUILTIN.iter().map(|x| x.name).collect::<Vec<_>>().join(", "));
        }
    }
    for m in &a.methods {
        if !METHODS.iter().any(|x| x.0 == m) {
            bail!("--methods {m}: one of {}", METHODS.iter().map(|x| x.0).collect::<Vec<_>>().join(", "));
        }
    }
    let datasets: Vec<&DatasetSpec> =
        BUILTIN.iter().filter(|d| a.datasets.is_empty() || a.datasets.iter().any(|x| x == d.name)).collect();
    let methods: Vec<&(&str, &str, &str, &[&str])> =
        METHODS.iter().filter(|m| a.methods.is_empty() || a.methods.iter().any(|x| x == m.0)).collect();
    let mut cells = Vec::new();
    for ds in datasets.iter().copied() {
        let dir = a.out.join(ds.name);
        prepare(ds, &b, &dir).with_context(|| format!("preparing {}", ds.name))?;
        for m in methods.iter().copied() {
            let mut last = Vec::new();
            let mut best = Vec::new();
            for seed in 0..a.seeds {
                let summary = run_method(ds, m, seed, &b, &dir)
                    .with_context(|| format!("{} on {} seed {seed}", m.0, ds.name))?;
                last.push(summary["last"]["normalized_score_mean"].as_f64().unwrap_or(f64::NAN));
                best.push(summary["best"]["normalized_score_mean"].as_f64().unwrap_or(f64::NAN));
                eprintln!(
                    "{:<20} {:<14} seed {seed}: last {:.1} best {:.1} ({:.0}s elapsed)",
                    ds.name,
                    m.0,
                    last[last.len() - 1],
                    best[best.len() - 1],
                    t0.elapsed().as_secs_f64()
                );
            }
            cells.push(serde_json::json!({"dataset": ds.name, "method": m.0, "last": last, "best": best}));
        }
    }
    let seconds = t0.elapsed().as_secs_f64();
    if a.json {
        return print_json(
            &serde_json::json!({"quick": a.quick, "seeds": a.seeds, "cells": cells, "seconds": seconds}),
        );
    }
    for which in ["last", "best"] {
        println!(
            "\nnormalized score at the {which} evaluation: mean ± std [95% interval] over {} seeds",
            a.seeds
        );
        print!("{:<20}", "dataset");
        for m in &methods {
            print!(" | {:^24}", m.0);
        }
        println!();
        let mut sums = vec![Vec::new(); methods.len()];
        for ds in &datasets {
            print!("{:<20}", ds.name);
            for (j, m) in methods.iter().enumerate() {
                let cell = cells
                    .iter()
                    .find(|c| c["dataset"] == ds.name && c["method"] == m.0)
                    .expect("every cell ran");
                let xs: Vec<f64> = cell[which].as_array().unwrap().iter().filter_map(Value::as_f64).collect();
                let (mean, sd, hw) = stats(&xs);
                sums[j].push(mean);
                print!(" | {:>6.1} ± {:<4.1} [{:>5.1},{:>5.1}]", mean, sd, mean - hw, mean + hw);
            }
            println!();
        }
        print!("{:<20}", "average");
        for col in &sums {
            print!(" | {:>6.1}{:17}", col.iter().sum::<f64>() / col.len() as f64, "");
        }
        println!();
    }
    println!(
        "\nwall time: {seconds:.0} s{}",
        if a.quick { " (--quick: a smoke test, not a measurement)" } else { "" }
    );
    Ok(())
}
