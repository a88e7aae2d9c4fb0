//! `preflab bench dtr`: one DTR training step (critic update, EMA bootstrap, actor update,
//! targets) at the paper's size and at a small size, vs the same model and step in PyTorch CPU
//! (`scripts/dtr_torch.py --bench`, 2 threads) measured in the same run: time ratio, peak
//! memory, FLOP/s against the cores' nominal peak; and inference latency per action (K-target
//! candidates in one batched forward pass).

use super::median;
use crate::cli::print_json;
use crate::data::{Dataset, Matrix};
use crate::learn::dtr::{DtrConfig, DtrTrainer, Selection};
use crate::learn::run::trainer_policy;
use crate::learn::trajectories::{Segmentation, Trajectories};
use anyhow::{Context, bail};
use rand::{Rng, SeedableRng};
use std::path::PathBuf;
use std::time::Instant;

/// Arguments of `preflab bench dtr`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Sizes to time: `small` (embed 128, 2 layers, H 10, batch 64) and `paper` (embed 256,
    /// 4 layers, H 20, batch 256).
    #[arg(long, value_delimiter = ',', default_value = "small,paper")]
    sizes: Vec<String>,
    /// Timed steps per size (after one warm-up step); the median is reported.
    #[arg(long, default_value_t = 5)]
    steps: usize,
    /// Actions timed for the inference latency.
    #[arg(long, default_value_t = 50)]
    actions: usize,
    /// A Python with torch installed (kept out of the repo's requirements: ~5 GB).
    #[arg(long, env = "PREFLAB_TORCH_PYTHON")]
    torch_python: Option<String>,
    /// Folder holding `dtr_torch.py`.
    #[arg(long, default_value = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts"))]
    scripts: PathBuf,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

struct Size {
    name: &'static str,
    embed: usize,
    layers: usize,
    heads: usize,
    k: usize,
    batch: usize,
}

const SIZES: [Size; 2] = [
    Size { name: "small", embed: 128, layers: 2, heads: 4, k: 10, batch: 64 },
    Size { name: "paper", embed: 256, layers: 4, heads: 4, k: 20, batch: 256 },
];

const OBS: usize = 17;
const ACT: usize = 6;

/// Floating-point operations of one step: the EMA actor's forward, the online actor's forward
/// and backward (≈ 2× forward), the critics (three forward passes and two backward passes).
fn step_flops(s: &Size) -> f64 {
    let (b, l, d, inner) = (s.batch as f64, 3.0 * s.k as f64, s.embed as f64, 4.0 * s.embed as f64);
    let per_token_layer = 2.0 * (4.0 * d * d + 2.0 * d * inner) + 4.0 * l * d;
    let embed = 2.0 * d * (1.0 + OBS as f64 + ACT as f64) / 3.0 + 2.0 * d * ACT as f64 / 3.0;
    let fwd = b * l * (s.layers as f64 * per_token_layer + embed);
    let critic_fwd = 2.0 * b * s.k as f64 * 2.0 * ((OBS + ACT) as f64 * d + 2.0 * d * d + d);
    4.0 * fwd + 7.0 * critic_fwd
}

/// Nominal peak FLOP/s of this machine: cores × clock × FLOPs per cycle (two FMA units of the
/// widest vectors the CPU reports).
fn peak_flops() -> (f64, String) {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let mhz = info
        .lines()
        .find(|l| l.starts_with("cpu MHz"))
        .and_then(|l| l.split(':').nth(1))
        .and_then(|v| v.trim().parse::<f64>().ok())
        .unwrap_or(2000.0);
    let per_cycle = if info.contains("avx512f") {
        64.0
    } else if info.contains(" fma") {
        32.0
    } else {
        8.0
    };
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1) as f64;
    let name = info
        .lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split(':').nth(1))
        .unwrap_or("")
        .trim();
    (
        cores * mhz * 1e6 * per_cycle,
        format!("{name}, {cores} cores at {mhz} MHz, {per_cycle} FLOP/cycle/core"),
    )
}

/// Peak resident memory of this process so far (VmHWM), MiB.
fn peak_rss_mb() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find(|l| l.starts_with("VmHWM"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|kb| kb.parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn synthetic_data(seed: u64) -> Trajectories {
    let n = 20_000;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let obs: Vec<f32> = (0..n * OBS).map(|_| rng.random_range(-1.0..1.0)).collect();
    let act: Vec<f32> = (0..n * ACT).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut ds = Dataset::from_rows(Matrix::new(OBS, obs), Matrix::new(ACT, act));
    ds.rewards = Some((0..n).map(|_| rng.random_range(-1.0..1.0)).collect());
    Trajectories::build(&ds, Segmentation::Chunks, 1000, 0.999, None).expect("synthetic data")
}

fn trainer(s: &Size) -> anyhow::Result<DtrTrainer> {
    let c = DtrConfig {
        embed_dim: s.embed,
        n_layer: s.layers,
        n_head: s.heads,
        n_inner: 4 * s.embed,
        context_len: s.k,
        batch_size: s.batch,
        ..Default::default()
    };
    let mut t = DtrTrainer::new(c, synthetic_data(0))?;
    // Past the EMA start and with η > 0, so every part of the step runs.
    t.step = 2000;
    Ok(t)
}

/// Runs the benchmark.
pub fn run(a: Args) -> anyhow::Result<()> {
    let (peak, machine) = peak_flops();
    let mut rows = Vec::new();
    for name in &a.sizes {
        let s = SIZES
            .iter()
            .find(|s| s.name == name)
            .with_context(|| format!("--sizes {name}: small or paper"))?;
        let mut t = trainer(s)?;
        t.train_step();
        let times: Vec<f64> = (0..a.steps.max(1))
            .map(|_| {
                let t0 = Instant::now();
                t.train_step();
                t0.elapsed().as_secs_f64()
            })
            .collect();
        let step_s = median(times);
        let rss = peak_rss_mb();
        // Inference: one action = all candidates in one forward pass + the critics.
        let mut latency = serde_json::Map::new();
        for sel in [Selection::Softmax, Selection::Argmax] {
            t.config.selection = sel;
            let mut p = trainer_policy(&t);
            p.reset(0);
            let obs = vec![0.1f32; OBS];
            p.act(&obs);
            let t0 = Instant::now();
            let mut candidates = 0;
            for _ in 0..a.actions {
                candidates = p.act(&obs).candidates;
            }
            let per = t0.elapsed().as_secs_f64() / a.actions as f64;
            latency.insert(
                format!("{sel:?}").to_lowercase(),
                serde_json::json!({"seconds_per_action": per, "actions_per_second": 1.0 / per, "candidates": candidates}),
            );
        }
        let flops = step_flops(s);
        let mut row = serde_json::json!({
            "size": s.name, "embed": s.embed, "layers": s.layers, "k": s.k, "batch": s.batch,
            "step_s": step_s, "gflops": flops / step_s / 1e9, "share_of_peak": flops / step_s / peak,
            "peak_rss_mb_so_far": rss, "inference": latency,
        });
        if let Some(py) = &a.torch_python {
            let script = a.scripts.join("dtr_torch.py");
            let out = std::process::Command::new(py)
                .arg(&script)
                .args([
                    "--bench",
                    "--steps",
                    &a.steps.to_string(),
                    "--threads",
                    "2",
                    "--actions",
                    &a.actions.to_string(),
                ])
                .args([
                    "--embed",
                    &s.embed.to_string(),
                    "--layers",
                    &s.layers.to_string(),
                    "--heads",
                    &s.heads.to_string(),
                ])
                .args(["--k", &s.k.to_string(), "--batch", &s.batch.to_string()])
                .output()
                .with_context(|| format!("running {py} {}", script.display()))?;
            if !out.status.success() {
                bail!("{} failed: {}", script.display(), String::from_utf8_lossy(&out.stderr));
            }
            let v: serde_json::Value =
                serde_json::from_slice(&out.stdout).context("the torch benchmark printed no JSON")?;
            let torch_s = v["median_s"].as_f64().unwrap_or(f64::NAN);
            row["torch_step_s"] = torch_s.into();
            row["torch_gflops"] = (flops / torch_s / 1e9).into();
            row["torch_peak_rss_mb"] = v["peak_rss_mb"].clone();
            row["ratio_vs_torch"] = (step_s / torch_s).into();
            for sel in ["softmax", "argmax"] {
                let theirs = v["inference"][sel]["seconds_per_action"].as_f64().unwrap_or(f64::NAN);
                let ours = row["inference"][sel]["seconds_per_action"].as_f64().unwrap_or(f64::NAN);
                row["inference"][sel]["torch_seconds_per_action"] = theirs.into();
                row["inference"][sel]["ratio_vs_torch"] = (ours / theirs).into();
            }
        }
        rows.push(row);
    }
    let doc = serde_json::json!({ "machine": machine, "peak_gflops": peak / 1e9, "sizes": rows });
    if a.json {
        return print_json(&doc);
    }
    println!("machine: {machine}; nominal peak {:.0} GFLOP/s", peak / 1e9);
    println!(
        "{:<6} {:>9} {:>9} {:>7} {:>9} {:>8} {:>8} | {:>10} {:>9} {:>6} | {:>10} {:>9} {:>6}",
        "size",
        "step_s",
        "torch_s",
        "ratio",
        "GFLOP/s",
        "of peak",
        "rss_MB",
        "softmax_ms",
        "torch_ms",
        "ratio",
        "argmax_ms",
        "torch_ms",
        "ratio"
    );
    for r in &rows {
        let f = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
        let inf = |k: &str, f2: &str| f(&r["inference"][k][f2]);
        println!(
            "{:<6} {:>9.3} {:>9.3} {:>7.2} {:>9.1} {:>7.1}% {:>8.0} | {:>10.2} {:>9.2} {:>6.2} | {:>10.2} {:>9.2} {:>6.2}",
            r["size"].as_str().unwrap_or(""),
            f(&r["step_s"]),
            f(&r["torch_step_s"]),
            f(&r["ratio_vs_torch"]),
            f(&r["gflops"]),
            100.0 * f(&r["share_of_peak"]),
            f(&r["peak_rss_mb_so_far"]),
            inf("softmax", "seconds_per_action") * 1e3,
            inf("softmax", "torch_seconds_per_action") * 1e3,
            inf("softmax", "ratio_vs_torch"),
            inf("argmax", "seconds_per_action") * 1e3,
            inf("argmax", "torch_seconds_per_action") * 1e3,
            inf("argmax", "ratio_vs_torch"),
        );
    }
    Ok(())
}
