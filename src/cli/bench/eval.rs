//! `preflab bench eval`: the cost of one evaluation (N episodes of a built-in environment) for
//! DTR and Pb-DT on the `cpu` preset's network, with the episodes side by side (every
//! episode's K-RTG candidates in one forward pass per step) against one episode at a time (how
//! evaluations ran before issue 22), same episodes, same run. Prints the ratios: batched vs
//! one at a time, and DTR vs Pb-DT.
//!
//! The networks are trained for a few steps only: an evaluation's cost does not depend on
//! what the weights are, only on the shapes and on how long the episodes last, and untrained
//! policies rarely end an episode early, so every episode runs to the step limit (the
//! evaluation's worst case).

use super::median;
use crate::cli::print_json;
use crate::data::generate::{GenerateConfig, PolicyKind, generate};
use crate::envs;
use crate::learn::dtr::{DtrConfig, DtrTrainer, Selection};
use crate::learn::evaluate::{Policy, evaluate};
use crate::learn::run::trainer_policy;
use crate::learn::trajectories::Trajectories;
use anyhow::Context;
use std::time::Instant;

/// Arguments of `preflab bench eval`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Built-in environment.
    #[arg(long, default_value = "point-maze-umaze-dense")]
    env: String,
    /// Episodes per evaluation.
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Timed repetitions of each evaluation (the median is reported).
    #[arg(long, default_value_t = 3)]
    rounds: usize,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

/// Seconds of an evaluation of `episodes` from seed 0: side by side, or one episode per call.
fn time_eval(env: &str, p: &mut dyn Policy, episodes: usize, batched: bool) -> anyhow::Result<(f64, usize)> {
    let t0 = Instant::now();
    let steps = if batched {
        evaluate(env, p, episodes, 0, None, None)?.results.iter().map(|r| r.steps).sum()
    } else {
        let mut steps = 0;
        for e in 0..episodes {
            steps += evaluate(env, p, 1, e as u64, None, None)?.results[0].steps;
        }
        steps
    };
    Ok((t0.elapsed().as_secs_f64(), steps))
}

/// Runs the benchmark.
pub fn run(a: Args) -> anyhow::Result<()> {
    anyhow::ensure!(a.episodes >= 1 && a.rounds >= 1, "--episodes and --rounds must be at least 1");
    let spec = envs::spec_of(&a.env).with_context(|| format!("--env {}", a.env))?;
    let ds = generate(
        &GenerateConfig { env: a.env.clone(), policy: PolicyKind::MediumReplay, steps: 20_000, seed: 0 },
        &mut |_| {},
    )?;
    let mut rows = Vec::new();
    let methods: [(&str, bool, Selection); 3] = [
        ("DTR softmax (50 candidates)", true, Selection::Softmax),
        ("DTR argmax (5 candidates)", true, Selection::Argmax),
        ("Pb-DT", false, Selection::Argmax),
    ];
    for (name, critic, selection) in methods {
        let mut c = DtrConfig::preset("cpu", 100, spec.max_episode_steps)?;
        c.selection = selection;
        if !critic {
            c = c.as_plain_dt();
        }
        let data = Trajectories::build(&ds, c.segmentation, c.chunk_len, c.action_clip as f32, None)?;
        let mut t = DtrTrainer::new(c, data)?;
        for _ in 0..10 {
            t.train_step();
        }
        let mut p = trainer_policy(&t);
        let mut seconds = [Vec::new(), Vec::new()];
        let mut steps = 0;
        for _ in 0..a.rounds {
            for (i, batched) in [false, true].into_iter().enumerate() {
                let (s, n) = time_eval(&a.env, &mut p, a.episodes, batched)?;
                seconds[i].push(s);
                steps = n;
            }
        }
        let (alone, together) = (median(seconds[0].clone()), median(seconds[1].clone()));
        rows.push(serde_json::json!({"method": name, "env_steps": steps,
            "one_at_a_time_s": alone, "side_by_side_s": together, "speedup": alone / together}));
    }
    let dt_alone = rows[2]["one_at_a_time_s"].as_f64().unwrap_or(f64::NAN);
    let dt_together = rows[2]["side_by_side_s"].as_f64().unwrap_or(f64::NAN);
    for r in &mut rows {
        r["vs_pb_dt_one_at_a_time"] = (r["one_at_a_time_s"].as_f64().unwrap_or(f64::NAN) / dt_alone).into();
        r["vs_pb_dt_side_by_side"] = (r["side_by_side_s"].as_f64().unwrap_or(f64::NAN) / dt_together).into();
    }
    if a.json {
        return print_json(&serde_json::json!({"env": a.env, "episodes": a.episodes, "rounds": a.rounds,
            "network": "cpu preset (embed 64, 2 layers, K 10, critics 128)", "rows": rows}));
    }
    println!(
        "{} episodes of {} (cpu preset network; medians of {} rounds; same seeds both ways)",
        a.episodes, a.env, a.rounds
    );
    println!(
        "{:<28} {:>9} {:>14} {:>14} {:>8} {:>16} {:>16}",
        "method",
        "env steps",
        "one at a time",
        "side by side",
        "speedup",
        "/Pb-DT (before)",
        "/Pb-DT (after)"
    );
    for r in &rows {
        println!(
            "{:<28} {:>9} {:>12.3} s {:>12.3} s {:>7.1}x {:>15.2}x {:>15.2}x",
            r["method"].as_str().unwrap_or(""),
            r["env_steps"],
            r["one_at_a_time_s"].as_f64().unwrap_or(f64::NAN),
            r["side_by_side_s"].as_f64().unwrap_or(f64::NAN),
            r["speedup"].as_f64().unwrap_or(f64::NAN),
            r["vs_pb_dt_one_at_a_time"].as_f64().unwrap_or(f64::NAN),
            r["vs_pb_dt_side_by_side"].as_f64().unwrap_or(f64::NAN),
        );
    }
    Ok(())
}
