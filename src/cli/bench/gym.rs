//! `preflab bench gym`: what the Gymnasium worker costs.
//! - **Stepping**: env steps per second through a worker of B environments (default 1 and
//!   10), random actions drawn beforehand, each env reset when its episode ends; against the
//!   same B environments stepped in turn by one Python loop with no worker
//!   (`scripts/bench_ref.py gym`), measured in the same run. The ratio is preflab's time per
//!   step over Python's: the overhead of the pipes and framing. The sides alternate for
//!   `--rounds` rounds and medians are reported, as this machine's speed drifts.
//! - **Drawing**: the time to compute the frames of a 200-step segment (one forward-kinematics
//!   request and the projection), median of repeats on a warm worker, as the annotator page
//!   asks for them.

use super::median;
use super::{Common, python_ref};
use crate::envs::Env;
use crate::envs::gym::{GymBatch, GymEnv};
use anyhow::Context;
use rand::{Rng, SeedableRng};
use std::time::Instant;

/// `preflab bench gym` arguments.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Gymnasium id.
    #[arg(long, default_value = "Hopper-v4")]
    env: String,
    /// Environment steps per measurement.
    #[arg(long, default_value_t = 5000)]
    steps: usize,
    /// Batch sizes (environments per worker).
    #[arg(long, value_delimiter = ',', default_value = "1,10")]
    batch: Vec<usize>,
    /// Alternating rounds of both sides (medians are reported).
    #[arg(long, default_value_t = 3)]
    rounds: usize,
    /// Length of the drawn segment.
    #[arg(long, default_value_t = 200)]
    segment: usize,
    #[command(flatten)]
    common: Common,
}

/// preflab's env steps per second through one worker of `n` environments.
fn worker_steps_per_s(id: &str, n: usize, steps: usize) -> anyhow::Result<f64> {
    let mut b = GymBatch::spawn(id, n)?;
    let dim = b.spec().action_space.dim();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let acts: Vec<Vec<Vec<f64>>> = (0..1000)
        .map(|_| (0..n).map(|_| (0..dim).map(|_| rng.random_range(-1.0..=1.0)).collect()).collect())
        .collect();
    b.reset(&(0..n as u64).map(Some).collect::<Vec<_>>())?;
    let rounds = (steps / n).max(1);
    let mut seed = n as u64;
    let t0 = Instant::now();
    for t in 0..rounds {
        let a: Vec<Option<&[f64]>> = acts[t % 1000].iter().map(|v| Some(v.as_slice())).collect();
        let out = b.step(&a)?;
        let done: Vec<Option<u64>> = out
            .iter()
            .map(|s| {
                s.as_ref().filter(|s| s.step.terminated || s.step.truncated).map(|_| {
                    seed += 1;
                    seed
                })
            })
            .collect();
        if done.iter().any(Option::is_some) {
            b.reset(&done)?;
        }
    }
    Ok((rounds * n) as f64 / t0.elapsed().as_secs_f64())
}

/// Median seconds to draw `len` states of a random rollout, on a warm worker.
fn draw_seconds(id: &str, len: usize) -> anyhow::Result<(f64, usize)> {
    let mut env = GymEnv::spawn(id)?;
    let dim = env.spec().action_space.dim();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut states = Vec::with_capacity(len);
    env.reset(0)?;
    while states.len() < len {
        states.push(env.state());
        let a: Vec<f64> = (0..dim).map(|_| rng.random_range(-1.0..=1.0)).collect();
        let s = env.step(&a)?;
        if s.terminated || s.truncated {
            env.reset(states.len() as u64)?;
        }
    }
    let mut times = Vec::new();
    let mut shapes = 0;
    for _ in 0..11 {
        let t0 = Instant::now();
        let frames = env.frames_of(&states)?;
        times.push(t0.elapsed().as_secs_f64());
        shapes = frames.iter().map(|f| f.shapes.len()).sum();
    }
    times.sort_by(f64::total_cmp);
    Ok((times[times.len() / 2], shapes))
}

/// Runs the benchmark.
pub fn run(a: Args) -> anyhow::Result<()> {
    anyhow::ensure!(a.rounds >= 1 && !a.batch.is_empty(), "--rounds and --batch need at least one");
    let mut rows = Vec::new();
    for &n in &a.batch {
        // This machine's speed drifts between runs minutes apart: alternate the two sides
        // and report medians.
        let (mut ours, mut theirs) = (Vec::new(), Vec::new());
        for _ in 0..a.rounds {
            ours.push(worker_steps_per_s(&a.env, n, a.steps).with_context(|| format!("worker, batch {n}"))?);
            let py = python_ref(
                &a.common,
                &["gym", "--id", &a.env, "--steps", &a.steps.to_string(), "--batch", &n.to_string()],
            )?;
            theirs.push(py["steps_per_s"].as_f64().context("bench_ref.py gym: steps_per_s")?);
        }
        let ratios: Vec<f64> = theirs.iter().zip(&ours).map(|(t, o)| t / o).collect();
        let (ours, theirs) = (median(ours), median(theirs));
        rows.push(serde_json::json!({
            "batch": n, "preflab_steps_per_s": ours, "python_steps_per_s": theirs,
            "time_ratio": median(ratios.clone()), "time_ratios": ratios,
            "overhead_us_per_step": 1e6 / ours - 1e6 / theirs,
        }));
    }
    let (draw_s, shapes) = draw_seconds(&a.env, a.segment)?;
    let out = serde_json::json!({
        "env": a.env, "steps": a.steps, "stepping": rows,
        "draw": {"segment": a.segment, "seconds": draw_s, "shapes": shapes},
    });
    if a.common.json {
        return crate::cli::print_json(&out);
    }
    println!(
        "gym:{} through preflab's worker vs the same envs stepped in Python alone ({} steps)",
        a.env, a.steps
    );
    println!(
        "{:>6} {:>14} {:>14} {:>12} {:>16}",
        "batch", "preflab st/s", "python st/s", "time ratio", "overhead µs/st"
    );
    for r in &rows {
        println!(
            "{:>6} {:>14.0} {:>14.0} {:>12.3} {:>16.1}",
            r["batch"],
            r["preflab_steps_per_s"].as_f64().unwrap_or(0.0),
            r["python_steps_per_s"].as_f64().unwrap_or(0.0),
            r["time_ratio"].as_f64().unwrap_or(0.0),
            r["overhead_us_per_step"].as_f64().unwrap_or(0.0),
        );
    }
    println!(
        "drawing a {}-step segment: {:.1} ms (median of 11, warm worker; {} shapes)",
        a.segment,
        draw_s * 1e3,
        shapes
    );
    Ok(())
}
