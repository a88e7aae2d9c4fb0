//! `preflab train` and `preflab eval`: the flags turned into the pipeline's [`TrainSpec`] and
//! [`EvalSpec`] (the app's jobs run the same specs).

use super::{print_json, progress_bar};
use crate::learn::pipeline::{self, Algo, EvalSpec, RewardSource, TrainSpec};
use crate::learn::run::RunDir;
use crate::learn::run::{EvalPoint, RunEvent};
use crate::nn::Backend;
use anyhow::Context;
use std::path::{Path, PathBuf};

/// `preflab train`
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// Learner.
    #[arg(long, default_value = "dtr")]
    algo: Algo,
    /// The (relabeled) dataset.
    #[arg(long)]
    dataset: PathBuf,
    /// Environment for periodic evaluation and action bounds (default: the dataset's task, if
    /// it is a built-in environment).
    #[arg(long)]
    env: Option<String>,
    /// Gradient steps (default: the preset's: 10000 for `cpu`, 50000 for the others; 50000
    /// for td3bc and iql).
    #[arg(long)]
    steps: Option<usize>,
    /// Seed of initialization, batches, dropout.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The run folder; an existing run with the same settings resumes.
    #[arg(long)]
    out: PathBuf,
    /// d4rl-paper (the authors' chunks, schedules and network), episodes (real episodes,
    /// schedules scaled to --steps, the paper's network: ~10 s a step on 2 cores) or cpu
    /// (episodes with a network sized for a CPU: ~0.1 s a step). Default: cpu for built-in
    /// environments on a CPU device, episodes on a GPU, d4rl-paper for other data.
    #[arg(long)]
    preset: Option<String>,
    /// A JSON file of config fields (see `DtrConfig`), applied over the preset.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override one config field, NAME=VALUE (repeatable), e.g. `--set context_len=10`.
    #[arg(long = "set", value_name = "NAME=VALUE")]
    sets: Vec<String>,
    /// Reward to learn from.
    #[arg(long, default_value = "dataset")]
    reward: RewardSource,
    /// The label file behind the reward, recorded in the lineage.
    #[arg(long)]
    labels: Option<PathBuf>,
    /// The reward model behind the reward, recorded in the lineage.
    #[arg(long)]
    reward_model: Option<String>,
    /// Evaluate every this many steps (default: steps / 10; 0: never).
    #[arg(long)]
    eval_every: Option<usize>,
    /// Episodes per evaluation.
    #[arg(long, default_value_t = 10)]
    eval_episodes: usize,
    /// First environment seed of each evaluation.
    #[arg(long, default_value_t = 1_000_000)]
    eval_seed: u64,
    /// Checkpoint every this many steps (default: the evaluation interval).
    #[arg(long)]
    checkpoint_every: Option<usize>,
    /// Log the losses every this many steps.
    #[arg(long, default_value_t = 10)]
    log_every: usize,
    /// Device (flex, ndarray, wgpu, cuda).
    #[arg(long)]
    device: Option<Backend>,
    /// Print the run summary as JSON.
    #[arg(long)]
    json: bool,
    /// Print the resolved config (what `run.json` would record) as JSON and train nothing.
    #[arg(long)]
    print_config: bool,
}

/// `preflab eval`
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// A run folder (its last policy) or a policy bundle.
    #[arg(long)]
    policy: PathBuf,
    /// With a run folder: the best evaluation's policy instead of the last.
    #[arg(long)]
    best: bool,
    /// Environment.
    #[arg(long)]
    env: String,
    /// Episodes.
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Seed of episode 0 (episode e uses seed + e).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Write one MCAP file per episode and an index.json into this folder.
    #[arg(long)]
    mcap: Option<PathBuf>,
    /// Device.
    #[arg(long, default_value = "flex")]
    device: Backend,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// SHA-256 of a file, hex.
pub fn sha256_file(path: &Path) -> anyhow::Result<String> {
    crate::data::sha256_file(path).with_context(|| format!("{}", path.display()))
}

/// The pipeline's spec for these flags.
fn spec_of(args: &TrainArgs) -> anyhow::Result<TrainSpec> {
    let mut spec = TrainSpec::new(args.algo, args.dataset.clone(), args.out.clone());
    spec.env = args.env.clone();
    spec.steps = args.steps;
    spec.seed = args.seed;
    spec.preset = args.preset.clone();
    spec.config = args.config.as_deref().map(pipeline::read_fields).transpose()?.unwrap_or_default();
    spec.sets = args.sets.clone();
    spec.reward = args.reward;
    spec.lineage.labels_sha256 = args.labels.as_deref().map(sha256_file).transpose()?;
    spec.lineage.reward_model = args.reward_model.clone();
    spec.eval_every = args.eval_every;
    spec.eval_episodes = args.eval_episodes;
    spec.eval_seed = args.eval_seed;
    spec.checkpoint_every = args.checkpoint_every;
    spec.log_every = args.log_every;
    spec.device = args.device;
    Ok(spec)
}

fn score_text(p: &Option<EvalPoint>) -> String {
    p.as_ref().and_then(|p| p.normalized_score_mean).map_or("n/a".into(), |s| format!("{s:.1}"))
}

/// `preflab train`
pub fn train(args: TrainArgs) -> anyhow::Result<()> {
    let spec = spec_of(&args)?;
    if args.print_config {
        return print_json(&pipeline::resolved_config(&spec)?);
    }
    let algo = spec.algo.name();
    let bar = progress_bar(args.steps.unwrap_or(50_000) as u64, &format!("train {algo}"));
    // The measured pace after a few steps, said once: (time and step of the first one seen).
    let mut pace: Option<(std::time::Instant, u64)> = None;
    let mut told = false;
    let mut total = 0u64;
    let mut on_event = |e: &RunEvent| match e {
        RunEvent::Started { total: t, config } => {
            total = *t as u64;
            bar.set_length(total);
            say(&bar, network_line(algo, config, total));
        }
        RunEvent::Resumed(s) => {
            bar.set_position(*s as u64);
            say(&bar, format!("resuming {} from step {s}", args.out.display()));
        }
        RunEvent::Step(l) => {
            let step = l["step"].as_u64().unwrap_or(0);
            bar.set_position(step + 1);
            // The first step pays for warm-up; the pace counts from the second.
            let (t0, first) = *pace.get_or_insert((std::time::Instant::now(), step + 1));
            let timed = step + 1 - first;
            if !told && (timed >= 5 || (timed >= 1 && t0.elapsed().as_secs_f64() > 10.0)) {
                told = true;
                let per = t0.elapsed().as_secs_f64() / timed as f64;
                say(
                    &bar,
                    format!(
                        "about {per:.3} s a step here: {} steps in all, about {} to go",
                        total,
                        duration_text(per * total.saturating_sub(step + 1) as f64)
                    ),
                );
            }
            if step % 50 == 0 {
                let f = |k: &str| l[k].as_f64().map_or(String::new(), |v| format!(" {k} {v:.4}"));
                bar.set_message(format!("train {algo}{}{}{}{}", f("bc"), f("q"), f("critic"), f("actor")));
            }
        }
        RunEvent::Eval { step, report } => say(
            &bar,
            format!(
                "step {step}: return {:.2} ± {:.2}, normalized {}",
                report.return_mean,
                report.return_std,
                report.normalized_score_mean.map_or("n/a".into(), |s| format!("{s:.1}"))
            ),
        ),
    };
    let summary = pipeline::train_policy(&spec, &mut on_event, &|| false)
        .with_context(|| format!("training {}", args.dataset.display()))?;
    bar.finish_and_clear();
    if args.json {
        return print_json(&summary);
    }
    eprintln!(
        "trained {} steps in {:.1}s ({:.2} steps/s); last {}, best {}; policy in {}",
        summary.steps,
        summary.seconds,
        summary.steps_per_second,
        score_text(&summary.last),
        score_text(&summary.best),
        RunDir::new(&args.out).policy(false).display()
    );
    Ok(())
}

/// A line above the progress bar, or on stderr when there is no bar to draw (not a terminal).
fn say(bar: &indicatif::ProgressBar, line: String) {
    if bar.is_hidden() { eprintln!("{line}") } else { bar.println(line) }
}

/// What will train, said before the first step: the network's size (DTR/DT) and the steps.
fn network_line(algo: &str, config: &serde_json::Value, total: u64) -> String {
    let n = |k: &str| config[k].as_u64().map_or("?".into(), |v| v.to_string());
    match algo {
        "dtr" | "dt" => format!(
            "{algo}: embed {} x {} layers, {} heads, context {}, batch {}; {total} steps (--preset d4rl-paper or \
             episodes for the paper's network, --preset cpu for a CPU-sized one)",
            n("embed_dim"),
            n("n_layer"),
            n("n_head"),
            n("context_len"),
            n("batch_size")
        ),
        _ => format!(
            "{algo}: hidden {} x {}, batch {}; {total} steps",
            n("hidden"),
            n("depth"),
            n("batch_size")
        ),
    }
}

/// `3 h 05 min`, `12 min`, `40 s`.
fn duration_text(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    match s {
        0..60 => format!("{s} s"),
        60..3600 => format!("{} min", s / 60),
        _ => format!("{} h {:02} min", s / 3600, (s % 3600) / 60),
    }
}

/// `preflab eval`
pub fn eval(args: EvalArgs) -> anyhow::Result<()> {
    let spec = EvalSpec {
        policy: args.policy.clone(),
        best: args.best,
        env: args.env.clone(),
        episodes: args.episodes,
        seed: args.seed,
        mcap: args.mcap.clone(),
        policy_name: None,
        device: args.device,
    };
    let report = pipeline::evaluate(&spec, &|| false)?;
    if args.json {
        let returns: Vec<f64> = report.results.iter().map(|r| r.r#return).collect();
        let seeds: Vec<u64> = report.results.iter().map(|r| r.seed).collect();
        return print_json(&serde_json::json!({
            "env": report.env,
            "episodes": report.episodes,
            "seed": report.seed,
            "return_mean": report.return_mean,
            "return_std": report.return_std,
            "return_se": report.return_se,
            "normalized_score_mean": report.normalized_score_mean,
            "normalized_score_std": report.normalized_score_std,
            "normalized_score_se": report.normalized_score_se,
            "seconds": report.seconds,
            "returns": returns,
            "seeds": seeds,
            "results": report.results,
            "steps_per_second": report.steps_per_second,
            "seconds_per_action": report.seconds_per_action,
            "mcap": args.mcap,
        }));
    }
    eprintln!(
        "{} episodes: return {:.2} ± {:.2} (sd), normalized {} ± {} (standard error)",
        report.episodes,
        report.return_mean,
        report.return_std,
        report.normalized_score_mean.map_or("n/a".into(), |s| format!("{s:.1}")),
        report.normalized_score_se.map_or("n/a".into(), |s| format!("{s:.1}"))
    );
    Ok(())
}
