//! Checkpoint (and policy bundle) folders written atomically: modules (safetensors, burn's names), optimizer
//! moments, and a JSON state. The folder is filled under a temporary name, every file synced,
//! and then renamed over the previous checkpoint, so a crash or `kill -9` leaves the old or
//! the new checkpoint whole, never half of one.

use super::optim::Adam;
use crate::learn::{Error, Result};
use burn::module::Module;
use burn::prelude::Device;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use std::path::{Path, PathBuf};

/// Writes `m` as safetensors (burn's module paths, `Linear` weights `[in, out]`).
pub fn save_module<M: Module>(m: &M, path: &Path) -> Result<()> {
    m.save_into(&mut SafetensorsStore::from_file(path).overwrite(true))
        .map_err(|e| Error::Invalid(format!("writing {}: {e}", path.display())))
}

/// Loads every tensor of `m` from `path`; a missing or an extra tensor is an error (another
/// architecture).
pub fn load_module<M: Module>(mut m: M, path: &Path) -> Result<M> {
    let res = m.load_from(&mut SafetensorsStore::from_file(path)).map_err(|e| Error::file(path, e))?;
    if !res.missing.is_empty() || !res.unused.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: does not fit this architecture (missing {:?}, unexpected {:?})",
            path.display(),
            res.missing.iter().take(4).collect::<Vec<_>>(),
            res.unused.iter().take(4).collect::<Vec<_>>()
        )));
    }
    Ok(m)
}

/// A checkpoint being written.
pub struct CheckpointWriter {
    dir: PathBuf,
    tmp: PathBuf,
}

fn io(path: &Path, e: std::io::Error) -> Error {
    Error::file(path, format!("checkpoint: {e}"))
}

impl CheckpointWriter {
    /// Starts writing the checkpoint that will replace `dir`.
    pub fn begin(dir: &Path) -> Result<CheckpointWriter> {
        let tmp = dir.with_extension("partial");
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(|e| io(&tmp, e))?;
        }
        std::fs::create_dir_all(&tmp).map_err(|e| io(&tmp, e))?;
        Ok(CheckpointWriter { dir: dir.to_path_buf(), tmp })
    }

    /// Adds `name.safetensors` with the module's weights.
    pub fn module<M: Module>(&self, name: &str, m: &M) -> Result<()> {
        save_module(m, &self.tmp.join(format!("{name}.safetensors")))
    }

    /// Adds `name.safetensors` with an optimizer's moments.
    pub fn optim(&self, name: &str, a: &Adam) -> Result<()> {
        let p = self.tmp.join(format!("{name}.safetensors"));
        a.save(&p).map_err(|e| io(&p, e))
    }

    /// The folder being filled (for files written by other code, e.g. bundle weights).
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    /// Writes `state.json`, syncs everything and swaps the folder in.
    pub fn finish<T: serde::Serialize>(self, state: &T) -> Result<()> {
        self.finish_as("state.json", state)
    }

    /// [`CheckpointWriter::finish`] with the JSON written under another name (`policy.json`).
    pub fn finish_as<T: serde::Serialize>(self, name: &str, state: &T) -> Result<()> {
        let state_path = self.tmp.join(name);
        std::fs::write(&state_path, serde_json::to_vec_pretty(state).expect("states serialize"))
            .map_err(|e| io(&state_path, e))?;
        for f in std::fs::read_dir(&self.tmp).map_err(|e| io(&self.tmp, e))? {
            let p = f.map_err(|e| io(&self.tmp, e))?.path();
            std::fs::File::open(&p).and_then(|f| f.sync_all()).map_err(|e| io(&p, e))?;
        }
        let old = self.dir.with_extension("old");
        if self.dir.exists() {
            if old.exists() {
                std::fs::remove_dir_all(&old).map_err(|e| io(&old, e))?;
            }
            std::fs::rename(&self.dir, &old).map_err(|e| io(&self.dir, e))?;
        }
        std::fs::rename(&self.tmp, &self.dir).map_err(|e| io(&self.dir, e))?;
        if let Some(parent) = self.dir.parent() {
            // Persist the rename itself.
            let _ = std::fs::File::open(parent).and_then(|d| d.sync_all());
        }
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(|e| io(&old, e))?;
        }
        Ok(())
    }
}

/// A checkpoint being read.
pub struct CheckpointReader {
    pub(crate) dir: PathBuf,
}

impl CheckpointReader {
    /// Opens `dir`, or explains why it holds no checkpoint. A crash between the two renames of
    /// [`CheckpointWriter::finish`] leaves only `dir.old`: that one is used then.
    pub fn open(dir: &Path) -> Result<CheckpointReader> {
        if dir.join("state.json").exists() {
            return Ok(CheckpointReader { dir: dir.to_path_buf() });
        }
        let old = dir.with_extension("old");
        if old.join("state.json").exists() {
            return Ok(CheckpointReader { dir: old });
        }
        Err(Error::Invalid(format!("{}: no checkpoint (state.json) there", dir.display())))
    }

    /// Whether `dir` (or its `.old` twin) holds a checkpoint.
    pub fn exists(dir: &Path) -> bool {
        dir.join("state.json").exists() || dir.with_extension("old").join("state.json").exists()
    }

    /// The JSON state.
    pub fn state<T: serde::de::DeserializeOwned>(&self) -> Result<T> {
        let p = self.dir.join("state.json");
        let text = std::fs::read_to_string(&p).map_err(|e| io(&p, e))?;
        serde_json::from_str(&text).map_err(|e| Error::file(&p, e))
    }

    /// The step a JSON state records (its `step` field).
    pub fn step_of(&self, state: &serde_json::Value) -> Result<usize> {
        let step =
            state["step"].as_u64().ok_or_else(|| Error::file(&self.dir, "checkpoint state has no step"))?;
        Ok(step as usize)
    }

    /// Loads module `name` into `m`.
    pub fn module<M: Module>(&self, name: &str, m: M) -> Result<M> {
        load_module(m, &self.dir.join(format!("{name}.safetensors")))
    }

    /// Loads optimizer `name`, keeping `like`'s settings.
    pub fn optim(&self, name: &str, like: &Adam, device: &Device) -> Result<Adam> {
        let p = self.dir.join(format!("{name}.safetensors"));
        Adam::load(like.settings(), &p, device).map_err(|e| io(&p, e))
    }
}
