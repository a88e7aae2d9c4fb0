//! `preflab bench`: speed against the Python reference, measured in the same run and printed
//! as a ratio (issue 2: environment steps per second vs Gymnasium; dataset generation and load
//! time for 1M transitions, and D4RL file load vs h5py).
//!
//! The references run `scripts/bench_ref.py` with `--python` (default `python3`), which needs
//! gymnasium, gymnasium-robotics and h5py.

mod crowd;
mod dtr;
mod eval;
mod finetune;
mod gym;
mod labels;
mod paper;
mod report;
mod results;
mod retrain;
mod reward;
mod serve;
mod stats;
mod views;

use super::print_json;
use crate::data::generate::{self, GenerateConfig, PolicyKind};
use crate::data::{self, d4rl};
use crate::envs::{self, ENV_NAMES};
use anyhow::{Context, bail};
use clap::{Args, Subcommand};
use rand::{Rng, SeedableRng};
use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

/// The median of timed rounds (the upper one of an even count).
pub(super) fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// `preflab bench ...`
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Steps per second of each built-in environment vs its Gymnasium implementation.
    Envs {
        /// Steps per environment in Rust.
        #[arg(long, default_value_t = 1_000_000)]
        steps: usize,
        /// Steps per environment in Python.
        #[arg(long, default_value_t = 20_000)]
        python_steps: usize,
        #[command(flatten)]
        common: Common,
    },
    /// The Gymnasium worker's cost per step against the same environments stepped in Python
    /// alone, for batches of environments per worker.
    Gym(gym::Args),
    /// Generate, write and load a dataset of N transitions; load time vs h5py on the same file.
    Dataset {
        /// Environment to generate from.
        #[arg(long, default_value = "point-maze-large")]
        env: String,
        /// Transitions.
        #[arg(long, default_value_t = 1_000_000)]
        steps: usize,
        /// Repetitions of each load (best is reported).
        #[arg(long, default_value_t = 3)]
        repeat: usize,
        /// Also time a file shaped like D4RL's hopper-medium-v2 (obs 11, act 3, qpos/qvel 6,
        /// 1000-step episodes; smooth random-walk values so gzip compresses as on real data).
        #[arg(long)]
        hopper_shaped: bool,
        #[command(flatten)]
        common: Common,
    },
    /// Reading a Minari dataset of N one-step episodes (h5py-written, as Minari writes them)
    /// for growing N, against h5py reading the same episodes: the time per episode must not
    /// grow with N (issue 37: it did, 3.3 s at 500 episodes and 50 s at 2000).
    Minari {
        /// Episode counts, ascending.
        #[arg(long, value_delimiter = ',', default_value = "500,1000,2000,5000,10000,20000")]
        episodes: Vec<usize>,
        /// Steps per episode.
        #[arg(long, default_value_t = 1)]
        steps: usize,
        #[command(flatten)]
        common: Common,
    },
    /// One DTR training step (small and paper size) and inference latency, vs the same step in
    /// PyTorch (`scripts/dtr_torch.py --bench`, needs torch).
    Dtr(dtr::Args),
    /// One evaluation's seconds for DTR and Pb-DT, the episodes side by side against one at
    /// a time, same episodes.
    Eval(eval::Args),
    /// The paper's Table 1 on built-in datasets: Pb-IQL, Pb-TD3BC, Pb-DT, DTR and ablations
    /// over seeds, from oracle-teacher labels (resumable; `--quick` for a smoke test).
    Paper(paper::Args),
    /// The results tables and learning-curve plots, built from the run records that `bench
    /// paper` writes into the results folder.
    Report(report::ReportArgs),
    /// The results' stale records (an uncommitted tree, a revision of the code that made them
    /// since changed, or the protocol before revisions), by cell; `--rerun` makes them again.
    Stale(report::StaleArgs),
    /// Held-out accuracy vs number of oracle labels, and incremental vs from-scratch retraining.
    Labels(labels::Args),
    /// Annotators' latency while researchers load the label browser and the dashboard numbers
    /// on a project of 100k labels, against the same annotators with no viewers (same run).
    Crowd(crowd::Args),
    /// Load run of the annotation server: N simulated annotators on SQLite and PostgreSQL,
    /// labels/s and p50/p99 latency, vs bare database inserts in the same run.
    Serve(serve::Args),
    /// Fine-tune against from-scratch retraining as labels arrive, as the app's reward job runs
    /// them: seconds and accuracy on fresh pairs, per dataset and threshold.
    Finetune(finetune::Args),
    /// Time from the Nth label to a new reward version in the app (N = 100, 1000; fine-tune
    /// and from scratch), vs the same training through the pipeline alone.
    Retrain(retrain::Args),
    /// The researcher's views: live-stream events per second to N open pages while a run
    /// trains, and replay frames per second and time to first frame in headless Chromium.
    Views(views::Args),
    /// One reward-ensemble training epoch and relabeling N rows, per CPU backend, vs the
    /// authors' model in PyTorch (`scripts/bench_reward_torch.py`, needs torch).
    Reward {
        /// Labeled pairs in the epoch.
        #[arg(long, default_value_t = 2000)]
        pairs: usize,
        /// Segment length.
        #[arg(long, default_value_t = 200)]
        len: usize,
        /// Rows to relabel.
        #[arg(long, default_value_t = 1_000_000)]
        rows: usize,
        /// Observation width (hopper: 11).
        #[arg(long, default_value_t = 11)]
        obs_dim: usize,
        /// Action width (hopper: 3).
        #[arg(long, default_value_t = 3)]
        act_dim: usize,
        /// Backends to time.
        #[arg(long, value_delimiter = ',', default_value = "flex,ndarray")]
        backends: Vec<crate::nn::Backend>,
        /// A Python with torch installed (kept out of the repo's requirements: ~5 GB).
        #[arg(long, env = "PREFLAB_TORCH_PYTHON")]
        torch_python: Option<String>,
        #[command(flatten)]
        common: Common,
    },
}

/// Options every benchmark takes.
#[derive(Debug, Args)]
pub struct Common {
    /// Python interpreter for the reference measurements.
    #[arg(long, env = "PREFLAB_PYTHON", default_value = "python3")]
    pub(crate) python: String,
    /// Folder holding `bench_ref.py`.
    #[arg(long, default_value = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts"))]
    pub(crate) scripts: PathBuf,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub(crate) json: bool,
}

/// Runs a `bench` subcommand.
pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Envs { steps, python_steps, common } => bench_envs(steps, python_steps, &common),
        BenchCommand::Labels(a) => labels::run(a),
        BenchCommand::Serve(a) => serve::run(a),
        BenchCommand::Crowd(a) => crowd::run(a),
        BenchCommand::Retrain(a) => retrain::run(a),
        BenchCommand::Finetune(a) => finetune::run(a),
        BenchCommand::Views(a) => views::run(a),
        BenchCommand::Gym(a) => gym::run(a),
        BenchCommand::Dtr(a) => dtr::run(a),
        BenchCommand::Eval(a) => eval::run(a),
        BenchCommand::Paper(a) => paper::run(a),
        BenchCommand::Report(a) => report::report(a),
        BenchCommand::Stale(a) => report::stale(a),
        BenchCommand::Reward { pairs, len, rows, obs_dim, act_dim, backends, torch_python, common } => {
            reward::run(&reward::Args {
                pairs,
                len,
                rows,
                obs_dim,
                act_dim,
                backends,
                torch_python,
                scripts: common.scripts.clone(),
                json: common.json,
            })
        }
        BenchCommand::Minari { episodes, steps, common } => bench_minari(&episodes, steps, &common),
        BenchCommand::Dataset { env, steps, repeat, hopper_shaped, common } => {
            bench_dataset(&env, steps, repeat, &common)?;
            if hopper_shaped {
                bench_hopper_shaped(steps, repeat, &common)?;
            }
            Ok(())
        }
    }
}

/// `bench minari`: preflab's read of each file against h5py's, and the time per episode.
fn bench_minari(episodes: &[usize], steps: usize, common: &Common) -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let mut rows = Vec::new();
    for &n in episodes {
        if n == 0 || n > 1_000_000 {
            bail!("--episodes {n}: 1 to 1000000");
        }
        let folder = dir.path().join(format!("minari-{n}"));
        let folder_s = folder.display().to_string();
        let made = python_ref(
            common,
            &["minari", &folder_s, "--episodes", &n.to_string(), "--steps", &steps.to_string()],
        )?;
        let t0 = Instant::now();
        let ds = data::load(&folder)?;
        let ours = t0.elapsed().as_secs_f64();
        if ds.episodes().len() != n {
            bail!("read {} episodes of {n}", ds.episodes().len());
        }
        let theirs = made["h5py_read_s"].as_f64().unwrap_or(f64::NAN);
        rows.push(serde_json::json!({"episodes": n, "rows": ds.len(), "preflab_s": ours, "h5py_s": theirs,
            "preflab_us_per_episode": ours / n as f64 * 1e6, "ratio": ours / theirs}));
    }
    if common.json {
        return print_json(&serde_json::json!({"steps_per_episode": steps, "reads": rows}));
    }
    println!(
        "Minari read, {steps}-step episodes (h5py-written); preflab against h5py reading the same episodes"
    );
    println!(
        "{:>9} {:>11} {:>10} {:>16} {:>15}",
        "episodes", "preflab s", "h5py s", "preflab µs/ep", "preflab/h5py"
    );
    for r in &rows {
        println!(
            "{:>9} {:>11.3} {:>10.3} {:>16.1} {:>15.2}",
            r["episodes"].as_u64().unwrap_or(0),
            r["preflab_s"].as_f64().unwrap_or(f64::NAN),
            r["h5py_s"].as_f64().unwrap_or(f64::NAN),
            r["preflab_us_per_episode"].as_f64().unwrap_or(f64::NAN),
            r["ratio"].as_f64().unwrap_or(f64::NAN)
        );
    }
    Ok(())
}

pub(crate) fn python_ref(common: &Common, args: &[&str]) -> anyhow::Result<serde_json::Value> {
    let script = common.scripts.join("bench_ref.py");
    let out = Command::new(&common.python)
        .arg(&script)
        .args(args)
        .output()
        .with_context(|| format!("running {} {}", common.python, script.display()))?;
    if !out.status.success() {
        bail!("{} failed: {}", script.display(), String::from_utf8_lossy(&out.stderr));
    }
    serde_json::from_slice(&out.stdout).with_context(|| format!("{} printed no JSON", script.display()))
}

/// Rust steps/s of one env: random actions drawn beforehand, reset at episode end.
fn rust_steps_per_s(name: &str, steps: usize) -> anyhow::Result<f64> {
    let mut env = envs::make(name)?;
    let spec = env.spec().clone();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let actions: Vec<Vec<f64>> = (0..1000)
        .map(|_| {
            (0..spec.action_space.dim())
                .map(|i| rng.random_range(spec.action_space.low[i]..=spec.action_space.high[i]))
                .collect()
        })
        .collect();
    env.reset(0)?;
    let mut episodes = 0u64;
    let t0 = Instant::now();
    for t in 0..steps {
        let s = env.step(&actions[t % 1000])?;
        if s.terminated || s.truncated {
            episodes += 1;
            env.reset(episodes)?;
        }
    }
    let dt = t0.elapsed().as_secs_f64();
    std::hint::black_box(episodes);
    Ok(steps as f64 / dt)
}

fn bench_envs(steps: usize, python_steps: usize, common: &Common) -> anyhow::Result<()> {
    let py = python_ref(common, &["envs", "--steps", &python_steps.to_string()])?;
    let mut rows = Vec::new();
    for name in ENV_NAMES {
        let rust = rust_steps_per_s(name, steps)?;
        let gym = py[name]["steps_per_s"].as_f64().with_context(|| format!("no reference for {name}"))?;
        rows.push(serde_json::json!({
            "env": name, "reference": py[name]["gym_id"], "rust_steps_per_s": rust,
            "python_steps_per_s": gym, "speedup": rust / gym,
        }));
    }
    if common.json {
        return print_json(&rows);
    }
    println!("{:<26} {:<26} {:>14} {:>14} {:>9}", "env", "Gymnasium", "preflab st/s", "python st/s", "ratio");
    for r in &rows {
        println!(
            "{:<26} {:<26} {:>14.0} {:>14.0} {:>8.0}x",
            r["env"].as_str().unwrap_or(""),
            r["reference"].as_str().unwrap_or(""),
            r["rust_steps_per_s"].as_f64().unwrap_or(0.0),
            r["python_steps_per_s"].as_f64().unwrap_or(0.0),
            r["speedup"].as_f64().unwrap_or(0.0)
        );
    }
    Ok(())
}

fn best_of<T>(repeat: usize, mut f: impl FnMut() -> anyhow::Result<T>) -> anyhow::Result<(f64, T)> {
    let mut best = f64::INFINITY;
    let mut last = None;
    for _ in 0..repeat.max(1) {
        let t0 = Instant::now();
        let v = f()?;
        best = best.min(t0.elapsed().as_secs_f64());
        last = Some(v);
    }
    Ok((best, last.expect("repeat is at least 1")))
}

/// Write, load and h5py-load timings of one dataset.
struct FileTimes {
    transitions: usize,
    bytes: u64,
    write_s: f64,
    load_s: f64,
    h5py_s: f64,
}

/// Writes `ds` to a temporary D4RL file, then times preflab's and h5py's loads of it.
fn time_file(ds: data::Dataset, repeat: usize, common: &Common) -> anyhow::Result<FileTimes> {
    let dir = tempfile_dir()?;
    let path = dir.join("bench.hdf5");
    let t0 = Instant::now();
    d4rl::write(&ds, &path, d4rl::Precision::F32)?;
    let write_s = t0.elapsed().as_secs_f64();
    drop(ds);
    let bytes = std::fs::metadata(&path)?.len();
    let (load_s, loaded) = best_of(repeat, || Ok(data::load(&path)?))?;
    let py = python_ref(
        common,
        &["h5py", path.to_str().context("temp path is UTF-8")?, "--repeat", &repeat.to_string()],
    );
    let _ = std::fs::remove_dir_all(&dir);
    let h5py_s = py?["load_s"].as_f64().context("h5py reference printed no load_s")?;
    Ok(FileTimes { transitions: loaded.len(), bytes, write_s, load_s, h5py_s })
}

fn report(
    what: &str,
    extra: Option<(&str, f64)>,
    t: &FileTimes,
    repeat: usize,
    common: &Common,
) -> anyhow::Result<()> {
    if common.json {
        let mut out = serde_json::json!({
            "dataset": what, "transitions": t.transitions, "file_bytes": t.bytes, "write_s": t.write_s,
            "load_s": t.load_s, "h5py_load_s": t.h5py_s, "load_ratio_vs_h5py": t.load_s / t.h5py_s,
        });
        if let Some((k, v)) = extra {
            out[k] = serde_json::json!(v);
        }
        return print_json(&out);
    }
    println!("{} transitions {what} ({:.1} MB, gzip)", t.transitions, t.bytes as f64 / 1e6);
    if let Some((k, v)) = extra {
        println!("  {:<15} {v:>8.3} s", k.trim_end_matches("_s"));
    }
    println!("  write (D4RL)    {:>8.3} s", t.write_s);
    println!("  load preflab    {:>8.3} s   (best of {repeat}, validation included)", t.load_s);
    println!("  load h5py       {:>8.3} s   (best of {repeat}, all datasets to numpy)", t.h5py_s);
    println!("  ratio           {:>8.2}     (preflab time / h5py time; < 1 is faster)", t.load_s / t.h5py_s);
    Ok(())
}

fn bench_dataset(env: &str, steps: usize, repeat: usize, common: &Common) -> anyhow::Result<()> {
    let cfg = GenerateConfig { env: env.into(), policy: PolicyKind::MediumReplay, steps, seed: 0 };
    let t0 = Instant::now();
    let ds = generate::generate(&cfg, &mut |_| {})?;
    let generate_s = t0.elapsed().as_secs_f64();
    let t = time_file(ds, repeat, common)?;
    report(&format!("of {env}"), Some(("generate_s", generate_s)), &t, repeat, common)
}

/// A dataset of `n` rows with hopper-medium-v2's widths: random walks, 1000-step episodes.
fn hopper_shaped(n: usize) -> data::Dataset {
    use data::Matrix;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let mut walk = |cols: usize| {
        let mut x = vec![0f32; cols];
        let mut out = Vec::with_capacity(n * cols);
        for _ in 0..n {
            for v in x.iter_mut() {
                *v += rng.random_range(-0.05f32..0.05);
            }
            out.extend_from_slice(&x);
        }
        Matrix::new(cols, out)
    };
    let observations = walk(11);
    let next_observations = Some(walk(11));
    let actions = walk(3);
    let qpos = Some(walk(6));
    let qvel = Some(walk(6));
    let rewards = Some(walk(1).data);
    data::Dataset {
        next_observations,
        rewards,
        timeouts: (0..n).map(|i| i % 1000 == 999).collect(),
        qpos,
        qvel,
        task: Some("hopper-medium-v2".into()),
        ..data::Dataset::from_rows(observations, actions)
    }
}

fn bench_hopper_shaped(steps: usize, repeat: usize, common: &Common) -> anyhow::Result<()> {
    let t = time_file(hopper_shaped(steps), repeat, common)?;
    report("shaped like hopper-medium-v2", None, &t, repeat, common)
}

/// A fresh folder under the system temp dir, removed by the caller.
fn tempfile_dir() -> anyhow::Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("preflab-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}
