//! `preflab bench labels`: how held-out accuracy grows with the number of oracle labels, and
//! incremental retraining against training from scratch when new labels arrive (issue 3).

use crate::cli::print_json;
use crate::data::Dataset;
use crate::data::generate::{self, GenerateConfig, PolicyKind};
use crate::data::labels::Label;
use crate::learn::reward::{self, RewardConfig, RewardTrainer};
use crate::learn::samplers::{self, SamplerConfig};
use crate::learn::teachers::{self, TeacherConfig, TeacherKind};
use rand::SeedableRng;
use std::time::Instant;

/// What to measure.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Environment to generate the dataset from.
    #[arg(long, default_value = "point-maze-medium-dense")]
    env: String,
    /// Dataset size.
    #[arg(long, default_value_t = 100_000)]
    steps: usize,
    /// Segment length.
    #[arg(long, default_value_t = 50)]
    len: usize,
    /// Label counts to train on.
    #[arg(long, value_delimiter = ',', default_value = "100,250,500,1000,2000")]
    counts: Vec<usize>,
    /// Held-out oracle labels to score on.
    #[arg(long, default_value_t = 500)]
    test: usize,
    /// Epoch limit (the authors': 50).
    #[arg(long, default_value_t = 50)]
    max_epochs: usize,
    /// New labels arriving in the incremental comparison.
    #[arg(long, default_value_t = 250)]
    new_labels: usize,
    /// Fine-tuning steps per member for the incremental run.
    #[arg(long, default_value_t = 200)]
    fine_tune_steps: usize,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// `n` oracle labels of uniform pairs of `len` rows.
pub(super) fn oracle(ds: &Dataset, n: usize, len: usize, seed: u64) -> anyhow::Result<Vec<Label>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let pairs = samplers::sample_pairs(ds, n, &SamplerConfig::uniform(len), None, &mut rng)?;
    let t = TeacherConfig::new(TeacherKind::Oracle, 0.0);
    Ok(teachers::teach(&t, teachers::rewards_of(ds)?, &pairs, &mut rng))
}

/// Runs the benchmark.
pub fn run(a: Args) -> anyhow::Result<()> {
    let ds = generate::generate(
        &GenerateConfig { env: a.env.clone(), policy: PolicyKind::Medium, steps: a.steps, seed: 1 },
        &mut |_| {},
    )?;
    let max = a.counts.iter().copied().max().unwrap_or(0).max(1000 + a.new_labels);
    let pool = oracle(&ds, max, a.len, 11)?;
    let test = reward::pairs_of(&oracle(&ds, a.test, a.len, 12)?);
    let cfg = RewardConfig { max_epochs: a.max_epochs, validation_fraction: 0.0, ..RewardConfig::default() };
    let held_out = |m: &reward::RewardEnsemble| -> anyhow::Result<f64> {
        Ok(reward::accuracy(&m.predict(&ds, &test)?, &test))
    };
    let mut curve = Vec::new();
    for &n in &a.counts {
        let t0 = Instant::now();
        let (m, r) = reward::train(&cfg, &ds, &pool[..n], &mut |_| {}, &|| false)?;
        let row = serde_json::json!({"labels": n, "epochs": r.epochs, "seconds": t0.elapsed().as_secs_f64(),
                                     "train_accuracy": r.train_accuracy, "held_out_accuracy": held_out(&m)?});
        if !a.json {
            println!(
                "{n:>5} labels: held-out accuracy {:.3} ({} epochs, {:.1} s)",
                row["held_out_accuracy"].as_f64().unwrap_or(0.0),
                r.epochs,
                row["seconds"].as_f64().unwrap_or(0.0)
            );
        }
        curve.push(row);
    }
    // New labels arrive for a model trained on 1000: retrain from scratch on all, or continue.
    let (old, new) = pool[..1000 + a.new_labels].split_at(1000);
    let mut trainer = RewardTrainer::new(cfg.clone(), &ds)?;
    trainer.train_epochs(&ds, &reward::pairs_of(old), &mut |_| {}, &|| false)?;
    let base = held_out(&trainer.ensemble()?)?;
    let t0 = Instant::now();
    trainer.fine_tune(
        &ds,
        &reward::pairs_of(new),
        &reward::pairs_of(old),
        reward::FineTune::fixed(a.fine_tune_steps, 0.5),
        &mut |_| {},
        &|| false,
    )?;
    let inc_s = t0.elapsed().as_secs_f64();
    let inc_acc = held_out(&trainer.ensemble()?)?;
    let t1 = Instant::now();
    let (scratch, r) = reward::train(&cfg, &ds, &pool[..1000 + a.new_labels], &mut |_| {}, &|| false)?;
    let scratch_s = t1.elapsed().as_secs_f64();
    let scratch_acc = held_out(&scratch)?;
    let incremental = serde_json::json!({
        "base_labels": 1000, "new_labels": a.new_labels, "base_accuracy": base,
        "incremental": {"steps": a.fine_tune_steps, "seconds": inc_s, "held_out_accuracy": inc_acc},
        "from_scratch": {"epochs": r.epochs, "seconds": scratch_s, "held_out_accuracy": scratch_acc},
        "time_ratio_incremental_vs_scratch": inc_s / scratch_s,
    });
    if a.json {
        return print_json(
            &serde_json::json!({"env": a.env, "len": a.len, "curve": curve, "retraining": incremental}),
        );
    }
    println!(
        "new labels ({} on top of 1000, base accuracy {base:.3}): incremental {:.1} s -> {inc_acc:.3}; from scratch {:.1} s -> {scratch_acc:.3}; time ratio {:.2}",
        a.new_labels,
        inc_s,
        scratch_s,
        inc_s / scratch_s
    );
    Ok(())
}
