//! Learning: scripted teachers, query samplers, the reward ensemble and relabeling (Phase I of
//! DTR). Synchronous library code: it takes configs and data, reports progress through a
//! callback, and knows no HTTP or SQL.

pub mod bias_map;
pub mod checkpoint;
pub mod dtr;
pub mod evaluate;
pub mod iql;
pub mod optim;
pub mod pipeline;
pub mod relabel;
pub mod reward;
pub mod run;
pub mod samplers;
pub mod td3bc;
pub mod teachers;
pub mod trajectories;
pub mod transitions;
