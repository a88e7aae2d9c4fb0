//! `preflab bench reward`: the reward ensemble's training epoch and relabeling speed per burn
//! CPU backend, against the authors' model in PyTorch measured in the same run, with the FLOP/s
//! reached next to a large matrix product's (the practical peak of these cores).

use crate::cli::print_json;
use crate::data::labels::Segment;
use crate::data::{Dataset, Matrix};
use crate::learn::reward::{Pair, RewardConfig, RewardTrainer};
use crate::nn::Backend;
use anyhow::{Context, bail};
use burn::prelude::*;
use rand::{Rng, SeedableRng};
use std::path::PathBuf;
use std::time::Instant;

/// What to measure.
pub struct Args {
    pub(crate) pairs: usize,
    pub(crate) len: usize,
    pub(crate) rows: usize,
    pub(crate) obs_dim: usize,
    pub(crate) act_dim: usize,
    pub(crate) backends: Vec<Backend>,
    pub(crate) torch_python: Option<String>,
    pub(crate) scripts: PathBuf,
    pub(crate) json: bool,
}

fn synthetic(rows: usize, obs_dim: usize, act_dim: usize) -> Dataset {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let mut m =
        |cols: usize| Matrix::new(cols, (0..rows * cols).map(|_| rng.random_range(-1.0f32..1.0)).collect());
    let observations = m(obs_dim);
    let actions = m(act_dim);
    Dataset::from_rows(observations, actions)
}

/// GFLOP/s of a 1024³ matrix product on `device` (best of 5).
fn gemm_gflops(device: &Device) -> f64 {
    let n = 1024;
    let a = Tensor::<2>::ones([n, n], device);
    let b = Tensor::<2>::ones([n, n], device);
    let _ = a.clone().matmul(b.clone()).into_data();
    let best = (0..5)
        .map(|_| {
            let t0 = Instant::now();
            let _ = a.clone().matmul(b.clone()).into_data();
            t0.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min);
    2.0 * (n as f64).powi(3) / best / 1e9
}

/// Runs the benchmark.
pub fn run(a: &Args) -> anyhow::Result<()> {
    let rows = a.rows.max(a.pairs * a.len + 1);
    let ds = synthetic(rows, a.obs_dim, a.act_dim);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let ys = [0.0f32, 0.5, 1.0];
    let pairs: Vec<Pair> = (0..a.pairs)
        .map(|_| Pair {
            a: Segment { start: rng.random_range(0..rows - a.len), len: a.len },
            b: Segment { start: rng.random_range(0..rows - a.len), len: a.len },
            y: ys[rng.random_range(0..3)],
        })
        .collect();
    let cfg = RewardConfig {
        max_epochs: 1,
        stop_accuracy: 2.0,
        validation_fraction: 0.0,
        ..RewardConfig::default()
    };
    // FLOPs: forward 2·(I·H + (depth−1)·H² + H) per row, backward about twice that.
    let width = (a.obs_dim + a.act_dim) as f64;
    let h = cfg.hidden as f64;
    let fwd_row = 2.0 * (width * h + (cfg.depth as f64 - 1.0) * h * h + h);
    let epoch_flops = 3.0 * fwd_row * (cfg.members * a.pairs * 2 * a.len) as f64;
    let relabel_flops = fwd_row * (cfg.members * a.rows) as f64;

    let mut results = Vec::new();
    for &backend in &a.backends {
        let cfg = RewardConfig { device: backend, ..cfg.clone() };
        let device = backend.device().map_err(|e| anyhow::anyhow!(e))?;
        let mut trainer = RewardTrainer::new(cfg.clone(), &ds)?;
        // Warm-up: two minibatches.
        trainer.train_epochs(&ds, &pairs[..(2 * cfg.batch_size).min(pairs.len())], &mut |_| {}, &|| false)?;
        let t0 = Instant::now();
        trainer.train_epochs(&ds, &pairs, &mut |_| {}, &|| false)?;
        let epoch_s = t0.elapsed().as_secs_f64();
        let model = trainer.ensemble()?;
        let sub = Dataset::from_rows(
            Matrix::new(a.obs_dim, ds.observations.data[..a.rows * a.obs_dim].to_vec()),
            Matrix::new(a.act_dim, ds.actions.data[..a.rows * a.act_dim].to_vec()),
        );
        let t1 = Instant::now();
        let r = model.rewards(&sub, 8192)?;
        let relabel_s = t1.elapsed().as_secs_f64();
        std::hint::black_box(r);
        results.push(serde_json::json!({
            "backend": backend, "epoch_s": epoch_s, "relabel_s": relabel_s,
            "epoch_gflops": epoch_flops / epoch_s / 1e9, "relabel_gflops": relabel_flops / relabel_s / 1e9,
            "gemm_gflops": gemm_gflops(&device),
        }));
    }
    let torch = match &a.torch_python {
        None => None,
        Some(py) => {
            let script = a.scripts.join("bench_reward_torch.py");
            let out = std::process::Command::new(py)
                .arg(&script)
                .args([
                    "--pairs",
                    &a.pairs.to_string(),
                    "--len",
                    &a.len.to_string(),
                    "--rows",
                    &a.rows.to_string(),
                ])
                .args([
                    "--obs-dim",
                    &a.obs_dim.to_string(),
                    "--act-dim",
                    &a.act_dim.to_string(),
                    "--threads",
                    "2",
                ])
                .output()
                .with_context(|| format!("running {py} {}", script.display()))?;
            if !out.status.success() {
                bail!("{} failed: {}", script.display(), String::from_utf8_lossy(&out.stderr));
            }
            let v: serde_json::Value =
                serde_json::from_slice(&out.stdout).context("torch benchmark printed no JSON")?;
            Some(v)
        }
    };
    for r in results.iter_mut() {
        if let Some(t) = &torch {
            r["epoch_ratio_vs_torch"] = serde_json::json!(
                r["epoch_s"].as_f64().unwrap_or(0.0) / t["epoch_s"].as_f64().unwrap_or(f64::NAN)
            );
            r["relabel_ratio_vs_torch"] = serde_json::json!(
                r["relabel_s"].as_f64().unwrap_or(0.0) / t["relabel_s"].as_f64().unwrap_or(f64::NAN)
            );
        }
    }
    let summary = serde_json::json!({
        "pairs": a.pairs, "len": a.len, "rows": a.rows, "obs_dim": a.obs_dim, "act_dim": a.act_dim,
        "epoch_gflop": epoch_flops / 1e9, "relabel_gflop": relabel_flops / 1e9,
        "preflab": results, "torch": torch,
    });
    if a.json {
        return print_json(&summary);
    }
    println!(
        "reward ensemble: {} pairs x {} steps, relabel {} rows, obs {} + act {}",
        a.pairs, a.len, a.rows, a.obs_dim, a.act_dim
    );
    if let Some(t) = &torch {
        println!(
            "  torch {} ({} threads): epoch {:.2} s, relabel {:.2} s",
            t["torch"].as_str().unwrap_or("?"),
            t["threads"],
            t["epoch_s"].as_f64().unwrap_or(f64::NAN),
            t["relabel_s"].as_f64().unwrap_or(f64::NAN)
        );
    } else {
        println!("  torch: not measured (pass --torch-python or set PREFLAB_TORCH_PYTHON)");
    }
    for r in &results {
        let f = |k: &str| r[k].as_f64().unwrap_or(f64::NAN);
        println!(
            "  {:<8} epoch {:>7.2} s ({:>5.1} GFLOP/s, ratio {:.2})  relabel {:>6.2} s ({:>5.1} GFLOP/s, ratio {:.2})  gemm peak {:.0} GFLOP/s",
            r["backend"].as_str().unwrap_or("?"),
            f("epoch_s"),
            f("epoch_gflops"),
            f("epoch_ratio_vs_torch"),
            f("relabel_s"),
            f("relabel_gflops"),
            f("relabel_ratio_vs_torch"),
            f("gemm_gflops")
        );
    }
    Ok(())
}
