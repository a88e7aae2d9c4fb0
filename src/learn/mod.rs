//! Learning: scripted teachers, query samplers, the reward ensemble and relabeling (Phase I of
//! DTR). Synchronous library code: it takes configs and data, reports progress through a
//! callback, and knows no HTTP or SQL.

pub mod relabel;
pub mod reward;
pub mod samplers;
pub mod teachers;
