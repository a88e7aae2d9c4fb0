//! The `preflab` command line: clap definitions and dispatch. Machine-readable output goes to
//! stdout (`--json`), progress bars and logs to stderr; errors exit non-zero with one message.

mod bench;
mod dataset;
mod env;
mod labels;
mod reward;
mod serve;
mod train;
mod worker;

use clap::{Parser, Subcommand};
use std::io::Write;
use std::process::ExitCode;

/// preflab: offline preference-based RL with DTR, from crowd labels to policies.
#[derive(Debug, Parser)]
#[command(name = "preflab", version, about, propagate_version = true)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// Top-level subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// The web app: crowd labeling in the browser, projects, dashboards, the JSON API.
    Serve(serve::ServeArgs),
    /// The job loop alone (reward training, relabeling, runs, evaluations) against the
    /// server's database, beside `preflab serve --no-worker`.
    Worker(worker::WorkerArgs),
    /// Built-in environments: list them, step them.
    #[command(subcommand)]
    Env(env::EnvCommand),
    /// Offline datasets: generate, inspect.
    #[command(subcommand)]
    Dataset(dataset::DatasetCommand),
    /// Preference labels: teach with a scripted teacher, import, export.
    #[command(subcommand)]
    Labels(labels::LabelsCommand),
    /// The reward ensemble: train, evaluate.
    #[command(subcommand)]
    Reward(reward::RewardCommand),
    /// Write the dataset with the learned reward (ensemble-normalized by default).
    Relabel(reward::RelabelArgs),
    /// Train a policy (DTR, Pb-DT, Pb-TD3BC or Pb-IQL) on a relabeled dataset; resumes an interrupted run.
    Train(train::TrainArgs),
    /// Evaluate a run or a policy bundle in an environment, optionally writing MCAP rollouts.
    Eval(train::EvalArgs),
    /// Benchmarks against the Python reference implementations, measured in the same run.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
}

/// Parses the arguments, runs the command, and maps failures to an exit code.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    // The server and the worker say what they do (requests, jobs); the one-shot commands only
    // what went wrong.
    let service = matches!(cli.command, Command::Serve(_) | Command::Worker(_));
    init_tracing(if service { "preflab=info,tower_http=info" } else { "warn" });
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            // A closed stdout (`preflab ... | head`) is not a failure.
            if err.chain().any(|c| {
                c.downcast_ref::<std::io::Error>().is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe)
            }) {
                return ExitCode::SUCCESS;
            }
            let mut msg = format!("error: {err}");
            for cause in err.chain().skip(1) {
                msg.push_str(&format!("\n  caused by: {cause}"));
            }
            let _ = writeln!(std::io::stderr(), "{msg}");
            ExitCode::FAILURE
        }
    }
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Serve(a) => serve::run(a),
        Command::Worker(a) => worker::run(a),
        Command::Env(c) => env::run(c),
        Command::Dataset(c) => dataset::run(c),
        Command::Labels(c) => labels::run(c),
        Command::Reward(c) => reward::run(c),
        Command::Relabel(a) => reward::relabel(a),
        Command::Train(a) => train::train(a),
        Command::Eval(a) => train::eval(a),
        Command::Bench(c) => bench::run(c),
    }
}

/// Logs to stderr: `PREFLAB_LOG` (an `EnvFilter`: `debug`, `preflab=info`, ...) or `default`.
fn init_tracing(default: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_env("PREFLAB_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    // Colours only on a terminal: a log file or a journal gets plain text.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(ansi)
        .with_writer(std::io::stderr)
        .try_init();
}

/// Writes one JSON value as a line on stdout.
pub(crate) fn print_json<T: serde::Serialize>(value: &T) -> anyhow::Result<()> {
    let mut out = std::io::stdout().lock();
    serde_json::to_writer(&mut out, value)?;
    writeln!(out)?;
    Ok(())
}

/// A progress bar on stderr (hidden when stderr is not a terminal).
pub(crate) fn progress_bar(len: u64, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} ({per_sec}, eta {eta})")
            .expect("the template is a literal that indicatif parses")
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}
