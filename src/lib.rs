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
//! Above the core, each layer calling only the ones below it:
//! - [`store`]: the database (SQLite embedded, PostgreSQL for many annotators): every SQL
//!   statement of the program lives here, behind typed methods; migrations in `migrations/`.
//! - [`app`]: what the program does for its users, over the store and the core: projects and
//!   their preparation, crowd work (leases, labels, undo), imports and exports, reward
//!   versions, relabels, runs and evaluations as jobs run by a worker, accounts and invites.
//! - [`server`]: the axum web app: one route table with each route's role, thin handlers
//!   that call the app, askama pages, the JSON API, live streams, and the connection loop
//!   with its limits.
//! - [`cli`]: the `preflab` command line (clap), `--json` on stdout, progress on stderr; the
//!   benches (`bench ...`).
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
