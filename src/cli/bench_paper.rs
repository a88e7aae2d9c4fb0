//! `preflab bench paper`: a reproduction of the paper's Table 1 on built-in datasets. For each
//! dataset: generate it, label pairs with the oracle teacher, train the reward ensemble,
//! relabel (with and without ensemble normalization); then train every method over several
//! seeds and print normalized scores (mean ± std and the 95% t-interval over seeds) at the last
//! and at the best evaluation, with an average row, each method's learning curve (the mean
//! score at every evaluation, one each 10% of training) and the wall time.
//!
//! Two protocols, side by side (`--protocol`): `steps` gives every method the same gradient
//! steps (`--steps`, 10k by default; the DT-based ones on the small network); `wallclock` gives
//! every method the wall time the DTR run took under `steps` on the same dataset and seed, as
//! steps at the method's own measured pace there (so it runs after `steps`).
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
    /// `steps` (equal gradient steps), `wallclock` (equal time, after `steps`), or both.
    #[arg(long, value_delimiter = ',', default_value = "steps,wallclock")]
    protocol: Vec<String>,
    /// Gradient steps of every method under the `steps` protocol (default 10000; --quick 60).
    #[arg(long)]
    steps: Option<usize>,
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

const BUILTIN: [DatasetSpec; 6] = [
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
    DatasetSpec { name: "mountain-car-replay", env: "mountain-car", policy: "medium-replay", steps: 50_000 },
    // D4RL maze2d's own generation: legs between random non-goal cells, so reaching the goal
    // needs stitching.
    DatasetSpec {
        name: "maze-medium-stitch",
        env: "point-maze-medium-dense",
        policy: "waypoints",
        steps: 100_000,
    },
];

/// The methods, in table order: (name, algo, reward file, extra settings). `DTR` selects by
/// argmax (the paper), `DTR softmax` samples softmax(Q) over noisy candidates (the code).
const METHODS: [(&str, &str, &str, &[&str]); 9] = [
    ("Pb-IQL", "iql", "relabeled", &[]),
    ("Pb-TD3BC", "td3bc", "relabeled", &[]),
    ("Pb-DT", "dt", "relabeled", &[]),
    ("DTR", "dtr", "relabeled", &["selection=argmax"]),
    ("DTR softmax", "dtr", "relabeled", &["selection=softmax"]),
    ("DTR eta=0", "dtr", "relabeled", &["eta_max=0", "selection=argmax"]),
    ("DTR const eta", "dtr", "relabeled", &["eta_schedule=constant", "selection=argmax"]),
    ("DTR w/o EN", "dtr", "relabeled-raw", &["selection=argmax"]),
    ("DTR oracle r", "dtr", "ground-truth", &["selection=argmax"]),
];

struct Budget {
    dataset_scale: f64,
    queries: usize,
    segment: usize,
    reward_epochs: usize,
    steps: usize,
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
                steps: 60,
                evals: 2,
                episodes: 2,
                dt_sets: vec![
                    "embed_dim=64",
                    "n_layer=1",
                    "n_head=2",
                    "n_inner=256",
                    "context_len=5",
                    "batch_size=32",
                    "critic_hidden=64",
                ],
            }
        } else {
            Budget {
                dataset_scale: 1.0,
                queries: 500,
                segment: 50,
                reward_epochs: 50,
                steps: 10_000,
                evals: 10,
                episodes: 5,
                dt_sets: vec![
                    "embed_dim=128",
                    "n_layer=2",
                    "n_head=4",
                    "n_inner=512",
                    "context_len=10",
                    "batch_size=64",
                    "critic_hidden=128",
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

/// A run's folder name.
fn slug(name: &str) -> String {
    name.chars().map(|c| if c.is_ascii_alphanumeric() { c.to_ascii_lowercase() } else { '-' }).collect()
}

/// The evaluations of a finished run, `[(step, normalized score)]`, from its metrics log.
fn curve(out: &Path) -> Vec<(u64, f64)> {
    std::fs::read_to_string(out.join("metrics.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|v| v["kind"] == "eval")
        .filter_map(|v| Some((v["step"].as_u64()?, v["normalized_score_mean"].as_f64()?)))
        .collect()
}

/// Trains one method on one dataset and seed for `steps` into `dir/protocol/slug-seedN`
/// (skipped when it finished before); returns its summary with its curve.
#[allow(clippy::too_many_arguments)]
fn run_method(
    ds: &DatasetSpec,
    method: &(&str, &str, &str, &[&str]),
    seed: u64,
    b: &Budget,
    dir: &Path,
    protocol: &str,
    steps: usize,
) -> anyhow::Result<Value> {
    let (name, algo, reward, sets) = *method;
    let out = dir.join(protocol).join(format!("{}-seed{seed}", slug(name)));
    let with_curve = |mut v: Value| {
        v["curve"] = serde_json::json!(curve(&out));
        v
    };
    if let Ok(text) = std::fs::read_to_string(out.join("run.json"))
        && let Ok(v) = serde_json::from_str::<Value>(&text)
        && v["summary"].is_object()
    {
        return Ok(with_curve(v["summary"].clone()));
    }
    let file = if reward == "relabeled-raw" { "relabeled-raw.hdf5" } else { "relabeled.hdf5" };
    let dt_like = algo == "dt" || algo == "dtr";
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
    let v: Value =
        serde_json::from_str(text.trim()).with_context(|| format!("train printed no JSON: {text}"))?;
    Ok(with_curve(v))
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
    for p in &a.protocol {
        if p != "steps" && p != "wallclock" {
            bail!("--protocol {p}: steps or wallclock");
        }
    }
    let datasets: Vec<&DatasetSpec> =
        BUILTIN.iter().filter(|d| a.datasets.is_empty() || a.datasets.iter().any(|x| x == d.name)).collect();
    let methods: Vec<&(&str, &str, &str, &[&str])> =
        METHODS.iter().filter(|m| a.methods.is_empty() || a.methods.iter().any(|x| x == m.0)).collect();
    let steps = a.steps.unwrap_or(b.steps);
    let dtr = METHODS.iter().find(|m| m.0 == "DTR").expect("DTR is a method");
    let mut cells = Vec::new();
    // `steps` first: the wall-clock budgets come from its runs.
    let protocols: Vec<&str> =
        ["steps", "wallclock"].into_iter().filter(|p| a.protocol.iter().any(|x| x == p)).collect();
    for protocol in protocols.iter().copied() {
        for ds in datasets.iter().copied() {
            let dir = a.out.join(ds.name);
            prepare(ds, &b, &dir).with_context(|| format!("preparing {}", ds.name))?;
            for m in methods.iter().copied() {
                let (mut last, mut best, mut curves) = (Vec::new(), Vec::new(), Vec::new());
                for seed in 0..a.seeds {
                    let budget = if protocol == "steps" {
                        steps
                    } else {
                        // DTR's time under `steps`, at this method's own pace under `steps`.
                        let reference = run_method(ds, dtr, seed, &b, &dir, "steps", steps)?;
                        let own = run_method(ds, m, seed, &b, &dir, "steps", steps)?;
                        let seconds = reference["seconds"].as_f64().unwrap_or(0.0);
                        let pace = own["steps_per_second"].as_f64().unwrap_or(0.0);
                        ((seconds * pace).round() as usize).clamp(10, 1_000_000)
                    };
                    // DTR under `wallclock` is its own `steps` run.
                    let as_run = if m.0 == dtr.0 { "steps" } else { protocol };
                    let summary = run_method(ds, m, seed, &b, &dir, as_run, budget)
                        .with_context(|| format!("{} on {} seed {seed} ({protocol})", m.0, ds.name))?;
                    last.push(summary["last"]["normalized_score_mean"].as_f64().unwrap_or(f64::NAN));
                    best.push(summary["best"]["normalized_score_mean"].as_f64().unwrap_or(f64::NAN));
                    curves.push(summary["curve"].clone());
                    eprintln!(
                        "{protocol:<9} {:<20} {:<14} seed {seed}: {budget} steps in {:.0}s, last {:.1} best {:.1} ({:.0}s elapsed)",
                        ds.name,
                        m.0,
                        summary["seconds"].as_f64().unwrap_or(f64::NAN),
                        last[last.len() - 1],
                        best[best.len() - 1],
                        t0.elapsed().as_secs_f64()
                    );
                }
                cells.push(serde_json::json!({"protocol": protocol, "dataset": ds.name, "method": m.0,
                    "last": last, "best": best, "curves": curves}));
            }
        }
    }
    let seconds = t0.elapsed().as_secs_f64();
    if a.json {
        return print_json(&serde_json::json!({"quick": a.quick, "seeds": a.seeds, "steps": steps,
            "cells": cells, "seconds": seconds}));
    }
    for protocol in protocols.iter().copied() {
        let what = if protocol == "steps" {
            format!("{steps} gradient steps for every method")
        } else {
            "the wall time of DTR's run for every method".into()
        };
        for which in ["last", "best"] {
            println!(
                "\n[{protocol}: {what}] normalized score at the {which} evaluation: mean ± std [95% interval] over {} seeds",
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
                        .find(|c| c["protocol"] == protocol && c["dataset"] == ds.name && c["method"] == m.0)
                        .expect("every cell ran");
                    let xs: Vec<f64> =
                        cell[which].as_array().unwrap().iter().filter_map(Value::as_f64).collect();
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
        println!("\n[{protocol}] learning curves: mean normalized score at each evaluation (step: score)");
        for cell in cells.iter().filter(|c| c["protocol"] == protocol) {
            let curves: Vec<&Vec<Value>> =
                cell["curves"].as_array().unwrap().iter().filter_map(Value::as_array).collect();
            let points = curves.iter().map(|c| c.len()).min().unwrap_or(0);
            let text: Vec<String> = (0..points)
                .map(|i| {
                    let step = curves[0][i][0].as_u64().unwrap_or(0);
                    let mean = curves.iter().filter_map(|c| c[i][1].as_f64()).sum::<f64>()
                        / curves.len().max(1) as f64;
                    format!("{step}: {mean:.1}")
                })
                .collect();
            println!(
                "{:<20} {:<14} {}",
                cell["dataset"].as_str().unwrap_or(""),
                cell["method"].as_str().unwrap_or(""),
                text.join(", ")
            );
        }
    }
    println!(
        "\nwall time: {seconds:.0} s{}",
        if a.quick { " (--quick: a smoke test, not a measurement)" } else { "" }
    );
    Ok(())
}
