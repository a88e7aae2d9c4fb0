//! preflab: a workbench for offline preference-based RL with DTR (In-Dataset Trajectory
//! Return Regularization, AAAI 2025).
//!
//! # Layout
//! The learning core knows no HTTP and no SQL (DESIGN.md, "Layers"):
//! - [`envs`]: built-in environments (Pendulum, MountainCarContinuous, D4RL's point maze),
//!   ported exactly and checked against Gymnasium/MuJoCo traces.
//! - [`data`]: in-memory datasets of episodes, the D4RL q-learning view, D4RL HDF5 read and
//!   write, Minari read, behaviour-policy generation, normalized scores, preference labels.
//! - [`nn`]: burn modules and the run-time choice of device (flex, ndarray, wgpu, cuda).
//! - [`learn`]: scripted teachers, query samplers, the reward ensemble, relabeling, DTR and
//!   its baselines, evaluation.
//! - [`rollouts`]: evaluation rollouts as MCAP files.
//!
//! Above the core:
//! - [`cli`]: the `preflab` command line (clap), `--json` on stdout, progress on stderr.
#![warn(missing_docs)]

pub mod app;
pub mod cli;
pub mod data;
pub mod envs;
pub mod learn;
pub mod nn;
pub mod rollouts;
pub mod server;
pub mod store;
