//! Evaluation rollouts as MCAP: one file per episode, timestamps from 0 (so readers that merge
//! files by time never interleave episodes), zstd chunks, JSON messages with JSON Schemas on
//! two channels, and an `index.json` listing a run's files.
//!
//! - `/rollout/step` (`preflab.RolloutStep`): t, observation, action, reward, the chosen
//!   candidate's Q and return-to-go target, terminated/truncated.
//! - `/rollout/frame` (`preflab.Frame`): the environment's drawable frame after each step
//!   (and the initial one at t = 0), the same shapes the annotation page draws.
//! - Metadata record `rollout`: env, episode, seed, policy.

use crate::envs::Frame;
use mcap::records::{MessageHeader, Metadata};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Nanoseconds between two steps on the log's clock (20 steps per second of playback).
pub const STEP_NS: u64 = 50_000_000;

/// The step channel's topic.
pub const STEP_TOPIC: &str = "/rollout/step";
/// The frame channel's topic.
pub const FRAME_TOPIC: &str = "/rollout/frame";

const STEP_SCHEMA: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "preflab.RolloutStep",
  "type": "object",
  "properties": {
    "t": {"type": "integer", "description": "step index from 0"},
    "observation": {"type": "array", "items": {"type": "number"}, "description": "observation the action was chosen on"},
    "action": {"type": "array", "items": {"type": "number"}},
    "reward": {"type": "number", "description": "the environment's reward for this step"},
    "q": {"type": ["number", "null"], "description": "min(Q1', Q2') of the chosen action"},
    "rtg": {"type": ["number", "null"], "description": "return-to-go target the action was conditioned on"},
    "terminated": {"type": "boolean"},
    "truncated": {"type": "boolean"}
  },
  "required": ["t", "observation", "action", "reward", "terminated", "truncated"]
}"#;

const FRAME_SCHEMA: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "preflab.Frame",
  "type": "object",
  "properties": {
    "t": {"type": "integer"},
    "frame": {"type": "object", "description": "view box and shapes (lines, circles, capsules, polygons, polylines, images: a renderer's PNG) in world units, y up"}
  },
  "required": ["t", "frame"]
}"#;

/// One step as logged.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct StepRecord {
    /// Step index from 0.
    pub t: usize,
    /// The observation the action was chosen on.
    pub observation: Vec<f64>,
    /// The action taken.
    pub action: Vec<f64>,
    /// The environment's reward.
    pub reward: f64,
    /// Q of the chosen action.
    pub q: Option<f64>,
    /// The return-to-go target.
    pub rtg: Option<f64>,
    /// Ended by the environment.
    pub terminated: bool,
    /// Ended by the step limit.
    pub truncated: bool,
}

#[derive(Serialize)]
struct FrameRecord<'a> {
    t: usize,
    frame: &'a Frame,
}

/// Errors writing rollouts.
#[derive(Debug, thiserror::Error)]
#[error("rollout {path}: {problem}")]
pub struct Error {
    /// The file.
    pub path: String,
    /// What failed.
    pub problem: String,
}

/// Writes one episode's MCAP file.
pub struct EpisodeWriter {
    writer: mcap::Writer<BufWriter<File>>,
    step_channel: u16,
    frame_channel: u16,
    sequence: u32,
    path: PathBuf,
}

impl EpisodeWriter {
    /// Creates `path` with its schemas, channels and metadata.
    pub fn create(path: &Path, meta: BTreeMap<String, String>) -> Result<EpisodeWriter, Error> {
        let err =
            |e: &dyn std::fmt::Display| Error { path: path.display().to_string(), problem: e.to_string() };
        let file = File::create(path).map_err(|e| err(&e))?;
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            // One episode is small: compress on the caller's thread instead of a pool per file.
            .compression_threads(0)
            .profile("")
            .create(BufWriter::new(file))
            .map_err(|e| err(&e))?;
        let step_schema = writer
            .add_schema("preflab.RolloutStep", "jsonschema", STEP_SCHEMA.as_bytes())
            .map_err(|e| err(&e))?;
        let frame_schema =
            writer.add_schema("preflab.Frame", "jsonschema", FRAME_SCHEMA.as_bytes()).map_err(|e| err(&e))?;
        let step_channel =
            writer.add_channel(step_schema, STEP_TOPIC, "json", &BTreeMap::new()).map_err(|e| err(&e))?;
        let frame_channel =
            writer.add_channel(frame_schema, FRAME_TOPIC, "json", &BTreeMap::new()).map_err(|e| err(&e))?;
        writer.write_metadata(&Metadata { name: "rollout".into(), metadata: meta }).map_err(|e| err(&e))?;
        Ok(EpisodeWriter { writer, step_channel, frame_channel, sequence: 0, path: path.to_path_buf() })
    }

    fn err(&self, e: &dyn std::fmt::Display) -> Error {
        Error { path: self.path.display().to_string(), problem: e.to_string() }
    }

    fn write(&mut self, channel: u16, t: usize, bytes: &[u8]) -> Result<(), Error> {
        let time = t as u64 * STEP_NS;
        let header = MessageHeader {
            channel_id: channel,
            sequence: self.sequence,
            log_time: time,
            publish_time: time,
        };
        self.sequence += 1;
        self.writer.write_to_known_channel(&header, bytes).map_err(|e| self.err(&e))
    }

    /// Logs the frame shown at time `t` (t = 0: after reset).
    pub fn frame(&mut self, t: usize, frame: &Frame) -> Result<(), Error> {
        let bytes = serde_json::to_vec(&FrameRecord { t, frame }).expect("frames serialize");
        self.write(self.frame_channel, t, &bytes)
    }

    /// Logs one step at time `t`.
    pub fn step(&mut self, step: &StepRecord) -> Result<(), Error> {
        let bytes = serde_json::to_vec(step).expect("steps serialize");
        self.write(self.step_channel, step.t, &bytes)
    }

    /// Writes the summary and footer.
    pub fn finish(mut self) -> Result<PathBuf, Error> {
        self.writer.finish().map_err(|e| self.err(&e))?;
        Ok(self.path)
    }
}

/// One entry of a run's `index.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct IndexEntry {
    /// Episode number in the evaluation.
    pub episode: usize,
    /// The file, relative to the index.
    pub file: String,
    /// The environment seed of the episode.
    pub seed: u64,
    /// Return.
    pub r#return: f64,
    /// Steps.
    pub steps: usize,
}

/// Writes `index.json` in `dir`.
pub fn write_index(dir: &Path, meta: &serde_json::Value, entries: &[IndexEntry]) -> Result<(), Error> {
    let path = dir.join("index.json");
    let doc = serde_json::json!({ "rollout": meta, "episodes": entries });
    std::fs::write(&path, serde_json::to_vec_pretty(&doc).expect("serializes"))
        .map_err(|e| Error { path: path.display().to_string(), problem: e.to_string() })
}

/// The largest episode file [`read_steps`] reads (a 1000-step episode is ~100 KB).
pub const MAX_EPISODE_BYTES: u64 = 256 << 20;

/// The steps of one episode file, in order (the frames are left to the browser).
pub fn read_steps(path: &Path) -> Result<Vec<StepRecord>, Error> {
    let err = |e: &dyn std::fmt::Display| Error { path: path.display().to_string(), problem: e.to_string() };
    let len = std::fs::metadata(path).map_err(|e| err(&e))?.len();
    if len > MAX_EPISODE_BYTES {
        return Err(err(&format!("{len} bytes, more than the {MAX_EPISODE_BYTES} an episode may have")));
    }
    let bytes = std::fs::read(path).map_err(|e| err(&e))?;
    let mut steps = Vec::new();
    for m in mcap::MessageStream::new(&bytes).map_err(|e| err(&e))? {
        let m = m.map_err(|e| err(&e))?;
        if m.channel.topic == STEP_TOPIC {
            steps.push(serde_json::from_slice::<StepRecord>(&m.data).map_err(|e| err(&e))?);
        }
    }
    steps.sort_by_key(|s| s.t);
    Ok(steps)
}

/// A run's `index.json`: its metadata and episodes.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Index {
    /// What was evaluated (env, policy, seed).
    pub rollout: serde_json::Value,
    /// The episodes.
    pub episodes: Vec<IndexEntry>,
}

/// Reads `index.json` in `dir`.
pub fn read_index(dir: &Path) -> Result<Index, Error> {
    let path = dir.join("index.json");
    let err = |e: &dyn std::fmt::Display| Error { path: path.display().to_string(), problem: e.to_string() };
    let bytes = std::fs::read(&path).map_err(|e| err(&e))?;
    serde_json::from_slice(&bytes).map_err(|e| err(&e))
}
