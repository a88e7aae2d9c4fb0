//! `preflab bench finetune`: which retraining the app should run when labels arrive, a
//! fine-tune of the newest reward version or a version from scratch. On each dataset, oracle
//! labels arrive in batches of `--every` (a project's "retrain every N"), `--versions` times;
//! after each batch two versions are made exactly as the app's reward job makes them: from
//! scratch on every label so far (`reward::train`, the app's `RewardConfig`), and fine-tuned
//! from the previous fine-tuned version on the new batch, replaying the old labels
//! (`reward::fine_tune` with `RetrainSettings`' steps and replay share). Both are scored on
//! the same `--test` fresh oracle pairs that neither saw. The reference, measured in the same
//! run, is the scratch version: the ratio is fine-tune seconds over scratch seconds, and the
//! accuracy difference is fine-tune minus scratch.

use crate::app::rewards::RetrainSettings;
use crate::cli::print_json;
use crate::data::generate::{self, GenerateConfig, PolicyKind};
use crate::learn::reward::{self, RewardConfig};
use anyhow::Context;
use std::time::Instant;

/// `preflab bench finetune` arguments.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Datasets: `ENV:POLICY:ROWS`, generated (`gym:Hopper-v4` needs the Python packages).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "point-maze-umaze-dense:medium-replay:30000,pendulum:medium-replay:50000,mountain-car:medium-replay:50000,gym:Hopper-v4:medium-replay:50000"
    )]
    datasets: Vec<String>,
    /// New labels per retraining (a project's `retrain_every`).
    #[arg(long, default_value_t = 100)]
    every: usize,
    /// Retrainings after the first version.
    #[arg(long, default_value_t = 3)]
    versions: usize,
    /// Segment length of every pair.
    #[arg(long, default_value_t = 50)]
    len: usize,
    /// Fresh oracle pairs the versions are scored on.
    #[arg(long, default_value_t = 1000)]
    test: usize,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, serde::Serialize)]
struct Row {
    dataset: String,
    labels: usize,
    scratch_seconds: f64,
    scratch_accuracy: f64,
    finetune_seconds: f64,
    finetune_accuracy: f64,
    finetune_steps: usize,
}

/// Runs the bench.
pub fn run(a: Args) -> anyhow::Result<()> {
    let cfg = RewardConfig::default();
    let settings = RetrainSettings::default();
    let mut rows = Vec::new();
    for spec in &a.datasets {
        let mut parts = spec.rsplitn(3, ':');
        let (rows_text, policy, env) = (parts.next(), parts.next(), parts.next());
        let (Some(rows_text), Some(policy), Some(env)) = (rows_text, policy, env) else {
            anyhow::bail!("dataset {spec:?}: expected ENV:POLICY:ROWS");
        };
        let steps: usize = rows_text.parse().with_context(|| format!("{spec}: rows {rows_text:?}"))?;
        let policy: PolicyKind = policy.parse().map_err(|e: String| anyhow::anyhow!("{spec}: {e}"))?;
        let ds = generate::generate(&GenerateConfig { env: env.into(), policy, steps, seed: 0 }, &mut |_| {})
            .with_context(|| format!("generating {spec}"))?;
        let name = format!("{env} {}", policy.name());
        let pool = super::labels::oracle(&ds, a.every * (a.versions + 1), a.len, 1)?;
        let test = reward::pairs_of(&super::labels::oracle(&ds, a.test, a.len, 2)?);
        let score = |m: &reward::RewardEnsemble| -> anyhow::Result<f64> {
            Ok(reward::accuracy(&m.predict(&ds, &test)?, &test))
        };
        let t0 = Instant::now();
        let (mut chain, _) = reward::train(&cfg, &ds, &pool[..a.every], &mut |_| {}, &|| false)?;
        let first = (t0.elapsed().as_secs_f64(), score(&chain)?);
        eprintln!("{name}: v1 from scratch on {} labels: {:.1} s, accuracy {:.3}", a.every, first.0, first.1);
        for v in 1..=a.versions {
            let n = a.every * (v + 1);
            let t0 = Instant::now();
            let (scratch, _) = reward::train(&cfg, &ds, &pool[..n], &mut |_| {}, &|| false)?;
            let scratch_seconds = t0.elapsed().as_secs_f64();
            let (old, new) = pool[..n].split_at(n - a.every);
            let run = reward::Retrain {
                steps: settings.steps(new.len(), cfg.batch_size),
                replay: settings.replay,
                early_stop: settings.early_stop,
            };
            let t1 = Instant::now();
            let (tuned, _) = reward::fine_tune(
                &chain,
                cfg.seed,
                cfg.validation_fraction,
                &ds,
                new,
                old,
                run,
                &mut |_| {},
                &|| false,
            )?;
            let finetune_seconds = t1.elapsed().as_secs_f64();
            let row = Row {
                dataset: name.clone(),
                labels: n,
                scratch_seconds,
                scratch_accuracy: score(&scratch)?,
                finetune_seconds,
                finetune_accuracy: score(&tuned)?,
                finetune_steps: run.steps,
            };
            eprintln!(
                "{name}: {n} labels: scratch {:.1} s -> {:.3}; fine-tune ({} steps) {:.1} s -> {:.3}; time {:.2}x scratch, accuracy {:+.3}",
                row.scratch_seconds,
                row.scratch_accuracy,
                row.finetune_steps,
                row.finetune_seconds,
                row.finetune_accuracy,
                row.finetune_seconds / row.scratch_seconds,
                row.finetune_accuracy - row.scratch_accuracy
            );
            rows.push(row);
            chain = tuned;
        }
    }
    let k = rows.len().max(1) as f64;
    let time_ratio = rows.iter().map(|r| r.finetune_seconds / r.scratch_seconds).sum::<f64>() / k;
    let acc_diff = rows.iter().map(|r| r.finetune_accuracy - r.scratch_accuracy).sum::<f64>() / k;
    eprintln!(
        "over {} retrainings: fine-tune takes {time_ratio:.2}x the time of scratch, accuracy {acc_diff:+.3} (mean of fine-tune minus scratch; {} test pairs each)",
        rows.len(),
        a.test
    );
    if a.json {
        print_json(
            &serde_json::json!({"rows": rows, "mean_time_ratio": time_ratio, "mean_accuracy_diff": acc_diff,
            "every": a.every, "versions": a.versions, "test_pairs": a.test, "len": a.len}),
        )?;
    }
    Ok(())
}
