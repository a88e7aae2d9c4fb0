//! `preflab bench paper`: the paper's Table 1, reproduced. For each dataset: get its labels,
//! train the reward ensemble, relabel (with and without ensemble normalization); then train
//! every method over several seeds and print normalized scores (mean ± std and the 95%
//! t-interval over seeds) at the last and at the best evaluation, with an average row, each
//! method's learning curve (the mean score at every evaluation) and the wall time.
//!
//! Two suites (`--suite`): `builtin` generates datasets for the built-in environments and labels
//! them with the oracle teacher; `d4rl` ([`d4rl`]) takes the paper's own D4RL
//! files and Uni-RLHF crowd labels from `--data-dir`, runs the paper's protocol (50k steps, an
//! evaluation of 10 episodes every 1000, 5 seeds, the last checkpoint's score, Table D3's H and
//! η_max per task, the paper's network) and prints the paper's numbers beside preflab's.
//!
//! Two protocols, side by side (`--protocol`): `steps` gives every method the same gradient
//! steps (`--steps`, 10k by default; the DT-based ones on the small network); `wallclock` gives
//! every method the wall time the DTR run took under `steps` on the same dataset and seed, as
//! steps at the method's own measured pace there (so it runs after `steps`).
//!
//! Two splits (`--split`): `test` makes the table's runs (pipeline seeds 0.., final episodes
//! from 2 000 000), `validation` the tuning sweep's (pipeline seeds 100.., final episodes from
//! 3 000 000, in-training ones from 4 000 000): each learner over its named grid
//! ([`tasks::GRIDS`]), and a test run takes the value its dataset's validation records chose
//! ([`runs::tuned_setting`]). A seed is the whole pipeline ([`prepare::Pipeline`]).
//!
//! Every step is a `preflab` subcommand run as a child process into a folder under `--out`, and
//! a step whose output exists is skipped, so an interrupted bench resumes where it stopped (a
//! half-trained run resumes from its checkpoint).

mod d4rl;
mod prepare;
mod runs;
mod tasks;

use crate::cli::print_json;
use anyhow::{Context, bail};
use d4rl::PAPER_METHODS;
use prepare::{Pipeline, preparation};
use runs::{Recorder, run_method, tuned_setting};
use serde_json::Value;
use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;
use tasks::{Budget, GRIDS, METHODS, Method, Split, Task};

/// Arguments of `preflab bench paper`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Dataset suite: `builtin` (generated datasets, oracle labels) or `d4rl` (the paper's D4RL
    /// files and Uni-RLHF labels, from --data-dir).
    #[arg(long, default_value = "builtin")]
    suite: String,
    /// d4rl: the folder of the D4RL files (`hopper_medium_replay-v2.hdf5`, ...).
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// d4rl: the folder of the Uni-RLHF label triples, one `<task>_human_labels/` folder each
    /// (default: --data-dir).
    #[arg(long)]
    labels_dir: Option<PathBuf>,
    /// d4rl: write stand-ins for the selected datasets missing from --data-dir (generated
    /// through Gymnasium in D4RL's layout, oracle labels as Uni-RLHF triples): the pipeline
    /// end to end without the downloads, not a measurement. Default datasets: hopper-medium-replay-v2.
    #[arg(long)]
    generate: bool,
    /// Seeds per method (default: 5; the validation split 1 per grid value; --quick: 3, 1 on
    /// d4rl). Seed i is the whole pipeline's: dataset, labels, reward and policy.
    #[arg(long)]
    seeds: Option<u64>,
    /// `test` (the table's runs: pipeline seeds from 0, final episodes from seed 2 000 000) or
    /// `validation` (the tuning sweep: each method over its grid, pipeline seeds from 100,
    /// final episodes from 3 000 000). Test runs take the setting validation chose.
    #[arg(long, default_value = "test")]
    split: String,
    /// Parts of the pipeline held at the split's first seed instead of drawn from the run's
    /// seed: any of data, labels, reward (e.g. `--fix data,labels`: only the reward and the
    /// policy vary). Records say what varied.
    #[arg(long, value_delimiter = ',')]
    fix: Vec<String>,
    /// A run of minutes: smaller datasets, networks and budgets (a smoke test of the whole
    /// pipeline, not a measurement).
    #[arg(long)]
    quick: bool,
    /// Only these datasets (names as in the table; default: all).
    #[arg(long, value_delimiter = ',')]
    datasets: Vec<String>,
    /// Only these methods (names as in the table, e.g. `DTR,Pb-DT`; `DTR default` is DTR
    /// without its tuned setting; default: all, or the four tuned ones under validation).
    #[arg(long, value_delimiter = ',')]
    methods: Vec<String>,
    /// `steps` (equal gradient steps), `wallclock` (equal time, after `steps`), or both
    /// (default: both; d4rl: `steps`, the paper's).
    #[arg(long, value_delimiter = ',')]
    protocol: Vec<String>,
    /// Gradient steps of every method under the `steps` protocol (default 10000; d4rl: the
    /// paper's 50000; --quick 60).
    #[arg(long)]
    steps: Option<usize>,
    /// Gradient steps of Pb-IQL and Pb-TD3BC under `steps` (default: --steps; d4rl without
    /// --steps: Uni-RLHF's 1M, the budget behind the paper's numbers for them). They are
    /// evaluated as many times as DTR, whatever their steps.
    #[arg(long)]
    baseline_steps: Option<usize>,
    /// Evaluate every this many steps of a --steps run (default: a tenth of the run; d4rl:
    /// the paper's 1000); a run of other length is evaluated as many times.
    #[arg(long)]
    eval_every: Option<usize>,
    /// Episodes per evaluation during training (default: the paper's 10; --quick 2).
    #[arg(long)]
    episodes: Option<usize>,
    /// Episodes of the final evaluation of each run's last policy, on seeds none of the
    /// evaluations during training used: the number the table reports (default 50, so its
    /// standard error is a seventh of the episodes' spread; --quick 4).
    #[arg(long)]
    final_episodes: Option<usize>,
    /// The results folder: each finished run writes its record there, and a run whose
    /// record exists is not trained again (default `results`; --quick: none).
    #[arg(long)]
    results: Option<PathBuf>,
    /// Device of every run: flex or ndarray (CPU), wgpu or cuda (GPU, in a build with that
    /// cargo feature). Default: each command's own (flex).
    #[arg(long)]
    device: Option<crate::nn::Backend>,
    /// Working folder (resumable; default `bench-paper-<suite>`, `-quick` added under --quick).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print one JSON object instead of tables.
    #[arg(long)]
    json: bool,
}

pub(super) fn preflab(args: &[String]) -> anyhow::Result<String> {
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

pub(super) fn s(x: impl ToString) -> String {
    x.to_string()
}

/// Student-t 97.5% quantiles for 1..=10 degrees of freedom (then the normal 1.96 as a floor).
pub(super) fn t975(df: usize) -> f64 {
    const T: [f64; 10] = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228];
    if df == 0 { f64::NAN } else { T.get(df - 1).copied().unwrap_or(1.96) }
}

/// Mean, sample std and 95% half-width.
pub(super) fn stats(x: &[f64]) -> (f64, f64, f64) {
    let n = x.len();
    let mean = x.iter().sum::<f64>() / n.max(1) as f64;
    if n < 2 {
        return (mean, f64::NAN, f64::NAN);
    }
    let sd = (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt();
    (mean, sd, t975(n - 1) * sd / (n as f64).sqrt())
}

/// Runs the benchmark.
pub fn run(a: Args) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let b = Budget::new(&a)?;
    if b.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    let asked_methods = a.methods.iter().map(|m| Method::parse(m)).collect::<anyhow::Result<Vec<_>>>()?;
    for p in &a.protocol {
        if p != "steps" && p != "wallclock" {
            bail!("--protocol {p}: steps or wallclock");
        }
    }
    let out_dir = a.out.clone().unwrap_or_else(|| {
        PathBuf::from(format!("bench-paper-{}{}", a.suite, if a.quick { "-quick" } else { "" }))
    });
    let tasks = tasks::of(&a, &out_dir)?;
    // d4rl defaults to the methods the paper reports.
    let default_methods: &[&str] = if a.suite == "d4rl" { &PAPER_METHODS[..4] } else { &[] };
    // Table order: the known methods first, then the variants as asked.
    let mut methods: Vec<Method> = if asked_methods.is_empty() && b.split == Split::Validation {
        GRIDS.iter().filter_map(|g| METHODS.iter().find(|m| m.0 == g.1)).map(Method::of).collect()
    } else if asked_methods.is_empty() {
        METHODS
            .iter()
            .filter(|m| default_methods.is_empty() || default_methods.contains(&m.0))
            .map(Method::of)
            .collect()
    } else {
        let known = METHODS.iter().filter(|m| a.methods.iter().any(|x| x == m.0)).map(Method::of);
        let others = asked_methods.into_iter().filter(|m| m.name.contains('+') || m.untuned);
        known.chain(others).collect()
    };
    if b.split == Split::Validation {
        // The sweep: every grid value of each asked learner, as a `+NAME=VALUE` column.
        let mut sweep = Vec::new();
        for m in &methods {
            let Some((base, param, values)) = tasks::grid(m.algo).filter(|g| g.0 == m.name) else {
                bail!(
                    "--split validation tunes {} over their grids; {} has none",
                    GRIDS.iter().map(|g| g.1).collect::<Vec<_>>().join(", "),
                    m.name
                );
            };
            for v in values {
                sweep.push(Method::parse(&format!("{base}+{param}={v}"))?);
            }
        }
        methods = sweep;
    }
    let dtr = Method::of(METHODS.iter().find(|m| m.0 == "DTR").expect("DTR is a method"));
    let dtr = &dtr;
    let steps_of = |m: &Method| if m.is_baseline() { b.baseline_steps } else { b.steps };
    let mut cells = Vec::new();
    // `steps` first: the wall-clock budgets come from its runs.
    let asked: Vec<String> = match (a.protocol.is_empty(), a.suite.as_str()) {
        (false, _) => a.protocol.clone(),
        (true, "d4rl") => vec!["steps".into()],
        (true, _) => vec!["steps".into(), "wallclock".into()],
    };
    let protocols: Vec<&str> =
        ["steps", "wallclock"].into_iter().filter(|p| asked.iter().any(|x| x == p)).collect();
    let results = match (&a.results, a.quick) {
        (Some(r), _) => Some(r.clone()),
        (None, false) => Some(PathBuf::from("results")),
        (None, true) => None,
    };
    let rec = Recorder { suite: &a.suite, results };
    for protocol in protocols.iter().copied() {
        for t in &tasks {
            for m in &methods {
                // An untuned column where validation chose the default is the tuned column.
                if m.untuned
                    && let Some((_, why)) =
                        tuned_setting(t, &Method { untuned: false, ..m.clone() }, &b, &rec)?
                    && why["setting"] == why["default"]
                {
                    eprintln!(
                        "{}: {} chose the default ({}): no separate column",
                        t.name, m.name, why["default"]
                    );
                    continue;
                }
                let (mut last, mut last_se, mut best, mut curves) =
                    (Vec::new(), Vec::new(), Vec::new(), Vec::new());
                for seed in (0..b.seeds).map(|i| b.split.first_seed() + i) {
                    let pipe = Pipeline::of(t, &b, seed);
                    let prep = preparation(t, &b, &pipe)?;
                    let budget = if protocol == "steps" {
                        steps_of(m)
                    } else {
                        // DTR's training time under `steps`, at this method's own training
                        // pace under `steps` (evaluations left out of both).
                        let reference = run_method(t, &pipe, &prep, dtr, seed, &b, "steps", b.steps, &rec)?;
                        let own = run_method(t, &pipe, &prep, m, seed, &b, "steps", steps_of(m), &rec)?;
                        let pace = own.steps as f64 / own.train_seconds;
                        ((reference.train_seconds * pace).round() as usize).clamp(10, 1_000_000)
                    };
                    // DTR under `wallclock` is its own `steps` run.
                    let as_run = if m.name == dtr.name { "steps" } else { protocol };
                    let r = run_method(t, &pipe, &prep, m, seed, &b, as_run, budget, &rec)
                        .with_context(|| format!("{} on {} seed {seed} ({protocol})", m.name, t.name))?;
                    let best_in_training = r.curve.iter().map(|p| p.score).fold(f64::NAN, f64::max);
                    last.push(r.final_eval.score);
                    last_se.push(r.final_eval.se);
                    best.push(best_in_training);
                    curves.push(serde_json::json!(
                        r.curve.iter().map(|p| (p.step, p.score)).collect::<Vec<_>>()
                    ));
                    eprintln!(
                        "{protocol:<9} {:<28} {:<14} seed {seed}: {budget} steps, {:.0}s training, final {:.1} ± {:.1} ({} episodes), best during training {:.1} ({:.0}s elapsed)",
                        t.name,
                        m.name,
                        r.train_seconds,
                        r.final_eval.score,
                        r.final_eval.se.unwrap_or(f64::NAN),
                        r.final_eval.episodes,
                        best_in_training,
                        t0.elapsed().as_secs_f64()
                    );
                }
                cells.push(serde_json::json!({"protocol": protocol, "dataset": t.name, "method": m.name,
                    "last": last, "last_se": last_se, "best": best, "curves": curves}));
            }
        }
    }
    let seconds = t0.elapsed().as_secs_f64();
    let stand_ins = tasks.iter().any(|t| t.stand_in);
    if a.json {
        let paper: Vec<Value> = tasks
            .iter()
            .filter_map(|t| t.paper)
            .map(|p| {
                let scores: serde_json::Map<String, Value> = PAPER_METHODS
                    .iter()
                    .filter_map(|m| Some((m.to_string(), serde_json::json!(p.paper_score(m)?))))
                    .collect();
                serde_json::json!({"dataset": p.name, "scores": scores})
            })
            .collect();
        let stand_in_names: Vec<&str> =
            tasks.iter().filter(|t| t.stand_in).map(|t| t.name.as_str()).collect();
        return print_json(
            &serde_json::json!({"suite": a.suite, "quick": a.quick, "stand_ins": stand_in_names, "seeds": b.seeds,
            "steps": b.steps, "baseline_steps": b.baseline_steps, "episodes": b.episodes,
            "final_episodes": b.final_episodes,
            "cells": cells, "paper": paper, "seconds": seconds}),
        );
    }
    print_tables(&tasks, &methods, &cells, &protocols, &b);
    println!(
        "\nwall time: {seconds:.0} s{}",
        if a.quick || stand_ins {
            " (--quick, or generated stand-ins for the D4RL files: a smoke test, not a measurement)"
        } else {
            ""
        }
    );
    Ok(())
}

/// The paper's score for a method column (`DTR` at the last checkpoint is the paper's "DTR
/// (Ours)", at the best evaluation its "DTR (Best)"; the others report the last only).
fn paper_cell(t: &Task, method: &str, which: &str) -> Option<f64> {
    let p = t.paper?;
    match (method, which) {
        ("DTR", "best") => p.paper_score("DTR (best)"),
        (_, "last") => p.paper_score(method),
        _ => None,
    }
}

fn print_tables(tasks: &[Task], methods: &[Method], cells: &[Value], protocols: &[&str], b: &Budget) {
    let with_paper = tasks.iter().any(|t| t.paper.is_some());
    for protocol in protocols.iter().copied() {
        let what = if protocol == "steps" {
            if b.baseline_steps == b.steps {
                format!("{} gradient steps for every method", b.steps)
            } else {
                format!("{} gradient steps ({} for Pb-IQL and Pb-TD3BC)", b.steps, b.baseline_steps)
            }
        } else {
            "the wall time of DTR's run for every method".into()
        };
        for which in ["last", "best"] {
            println!(
                "\n[{protocol}: {what}] normalized score {}: mean ± std [95% interval] over {} seeds{}",
                if which == "last" {
                    format!("of the last policy on {} fresh episodes", b.final_episodes)
                } else {
                    format!("at the best evaluation during training ({} episodes each)", b.episodes)
                },
                b.seeds,
                if with_paper { "; (the paper's)" } else { "" }
            );
            // A cell is 27 characters, 35 with the paper's number.
            let width = if with_paper { 35 } else { 27 };
            print!("{:<28}", "dataset");
            for m in methods {
                print!(" | {:^width$}", m.name);
            }
            println!();
            let mut sums = vec![Vec::new(); methods.len()];
            let mut paper_sums = vec![Vec::new(); methods.len()];
            for t in tasks {
                print!("{:<28}", t.name);
                for (j, m) in methods.iter().enumerate() {
                    let width = if with_paper { 35 } else { 27 };
                    // An untuned column is not run where validation chose the default.
                    let Some(cell) = cells.iter().find(|c| {
                        c["protocol"] == protocol && c["dataset"] == t.name && c["method"] == m.name
                    }) else {
                        print!(" | {:^width$}", "(= tuned)");
                        continue;
                    };
                    let xs: Vec<f64> =
                        cell[which].as_array().unwrap().iter().filter_map(Value::as_f64).collect();
                    let (mean, sd, hw) = stats(&xs);
                    sums[j].push(mean);
                    print!(" | {:>6.1} ± {:<4.1} [{:>5.1},{:>5.1}]", mean, sd, mean - hw, mean + hw);
                    if with_paper {
                        match paper_cell(t, &m.name, which) {
                            Some(p) => {
                                paper_sums[j].push(p);
                                print!(" ({p:>5.1})");
                            }
                            None => print!("{:8}", ""),
                        }
                    }
                }
                println!();
            }
            print!("{:<28}", "average");
            for (j, col) in sums.iter().enumerate() {
                print!(" | {:>6.1}{:21}", col.iter().sum::<f64>() / col.len() as f64, "");
                if with_paper {
                    // The paper's average over the same rows, when it reports all of them.
                    let p = &paper_sums[j];
                    if p.len() == col.len() && !p.is_empty() {
                        print!(" ({:>5.1})", p.iter().sum::<f64>() / p.len() as f64);
                    } else {
                        print!("{:8}", "");
                    }
                }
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
                "{:<28} {:<14} {}",
                cell["dataset"].as_str().unwrap_or(""),
                cell["method"].as_str().unwrap_or(""),
                text.join(", ")
            );
        }
    }
}
