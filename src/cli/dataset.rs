//! `preflab dataset generate | info | reference-scores`.

use super::{print_json, progress_bar};
use crate::data::generate::{self, GenerateConfig, PolicyKind, Skill};
use crate::data::{self, d4rl, score};
use crate::envs::ENV_NAMES;
use anyhow::Context;
use clap::Subcommand;
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

/// `preflab dataset ...`
#[derive(Debug, Subcommand)]
pub enum DatasetCommand {
    /// Generate a behaviour dataset for a built-in environment or `gym:<id>`, written in the D4RL layout.
    Generate {
        /// Environment name (see `preflab env list`).
        #[arg(long)]
        env: String,
        /// Behaviour policy: random, medium, expert, medium-replay, medium-expert, or (mazes)
        /// waypoints, D4RL maze2d's own generation (legs between random cells, for stitching).
        #[arg(long)]
        policy: PolicyKind,
        /// Number of transitions (raw rows).
        #[arg(long)]
        steps: usize,
        /// Seed of all randomness.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output HDF5 file.
        #[arg(long)]
        out: PathBuf,
        /// Write float64 arrays (like D4RL's medium-replay files) instead of float32.
        #[arg(long)]
        float64: bool,
        /// Print a JSON summary on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Summarize a D4RL file or a Minari dataset (episodes, transitions, returns, ...).
    Info {
        /// A D4RL `.hdf5` file, a Minari dataset directory, or its `main_data.hdf5`.
        path: PathBuf,
        /// Print JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Measure the random and expert reference returns of the built-in environments.
    ReferenceScores {
        /// Episodes per policy and environment.
        #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..))]
        episodes: u64,
        /// Print JSON lines on stdout.
        #[arg(long)]
        json: bool,
    },
}

/// Runs a `dataset` subcommand.
pub fn run(cmd: DatasetCommand) -> anyhow::Result<()> {
    match cmd {
        DatasetCommand::Generate { env, policy, steps, seed, out, float64, json } => {
            let cfg = GenerateConfig { env, policy, steps, seed };
            let bar = progress_bar(steps as u64, "generating");
            let t0 = Instant::now();
            let ds = generate::generate(&cfg, &mut |n| bar.set_position(n as u64))?;
            bar.finish_and_clear();
            let gen_s = t0.elapsed().as_secs_f64();
            let precision = if float64 { d4rl::Precision::F64 } else { d4rl::Precision::F32 };
            let t1 = Instant::now();
            d4rl::write(&ds, &out, precision)?;
            let write_s = t1.elapsed().as_secs_f64();
            let info = ds.info();
            let normalized = score::reference(&cfg.env).zip(info.return_mean).map(|(r, m)| r.normalize(m));
            let summary = serde_json::json!({
                "out": out,
                "env": cfg.env,
                "policy": cfg.policy,
                "seed": cfg.seed,
                "episodes": info.episodes,
                "transitions": info.transitions,
                "return_mean": info.return_mean,
                "normalized_score_mean": normalized,
                "generate_s": gen_s,
                "write_s": write_s,
            });
            if json {
                print_json(&summary)?;
            } else {
                // An environment without reference scores has no normalized score: "n/a", as
                // `train` and `eval` say it, not NaN.
                let or_na =
                    |v: Option<f64>, digits: usize| v.map_or("n/a".into(), |v| format!("{v:.digits$}"));
                eprintln!(
                    "wrote {} ({} transitions, {} episodes, mean return {}, normalized {}) in {:.2}s + {:.2}s",
                    out.display(),
                    info.transitions,
                    info.episodes,
                    or_na(info.return_mean, 2),
                    or_na(normalized, 1),
                    gen_s,
                    write_s
                );
            }
            Ok(())
        }
        DatasetCommand::Info { path, json } => {
            let ds = data::load(&path).with_context(|| format!("loading {}", path.display()))?;
            let info = ds.info();
            if json {
                print_json(&info)?;
            } else {
                let mut out = std::io::stdout().lock();
                let text = serde_json::to_string_pretty(&info)?;
                writeln!(out, "{text}")?;
            }
            Ok(())
        }
        DatasetCommand::ReferenceScores { episodes, json } => {
            let mut out = std::io::stdout().lock();
            for env in ENV_NAMES {
                let mean = |skill| -> anyhow::Result<f64> {
                    let r = generate::episode_returns(env, skill, episodes as usize, 0)?;
                    Ok(r.iter().sum::<f64>() / r.len() as f64)
                };
                let (random, expert, medium) =
                    (mean(Skill::RANDOM)?, mean(Skill::EXPERT)?, mean(Skill::medium(env))?);
                let normalized_medium = 100.0 * (medium - random) / (expert - random);
                if json {
                    serde_json::to_writer(
                        &mut out,
                        &serde_json::json!({"env": env, "random": random, "expert": expert,
                                            "medium": medium, "medium_normalized": normalized_medium}),
                    )?;
                    writeln!(out)?;
                } else {
                    writeln!(
                        out,
                        "{env:<26} random {random:>10.2}  expert {expert:>10.2}  medium {medium:>10.2} ({normalized_medium:.1})"
                    )?;
                }
            }
            Ok(())
        }
    }
}
