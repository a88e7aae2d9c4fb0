//! `preflab bench`: speed against the Python reference, measured in the same run, printed as a
//! ratio (issue 2: environment steps per second vs Gymnasium; dataset generation and load
//! time for 1M transitions, D4RL file load vs h5py).

use clap::Subcommand;

/// `preflab bench ...`
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Steps per second of each built-in environment vs its Gymnasium implementation.
    Envs,
}

/// Runs a `bench` subcommand.
pub fn run(_cmd: BenchCommand) -> anyhow::Result<()> {
    anyhow::bail!("not yet")
}
