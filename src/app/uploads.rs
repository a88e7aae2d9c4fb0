//! Dataset uploads: the policy the upload page's handler streams a file through. One folder
//! per researcher (their space is the folder's size), a random file name, the HDF5 signature
//! checked on the first bytes, the per-file limit and what is left of the researcher's space
//! enforced as bytes arrive, a `.part` file renamed once whole (a crash leaves only `.part`
//! files, swept at start), and every file of an upload that did not become a project deleted.

use super::projects::{CreateProject, Source};
use super::{App, AppError, AppResult};
use crate::store::ProjectRow;
use std::path::PathBuf;
use tokio::io::AsyncWriteExt;

/// The first bytes of every HDF5 file (D4RL `.hdf5`, Minari `main_data.hdf5`).
const HDF5_SIGNATURE: &[u8] = b"\x89HDF\r\n\x1a\n";

/// An upload being received. Dropped before [`App::create_uploaded_project`] keeps it, it
/// deletes what it wrote (the request was cut off, refused, or its settings were invalid).
pub struct Upload {
    /// Relative to the data dir, as the project's source records it.
    relative: String,
    path: PathBuf,
    part: PathBuf,
    file: Option<tokio::fs::File>,
    wrote: u64,
    /// Bytes this file may take: the per-file limit or what is left of the space.
    room: u64,
    used: u64,
    space: u64,
    max_file: u64,
    kept: bool,
}

/// The form fields that come with an uploaded file.
#[derive(Debug, Clone, Default)]
pub struct UploadForm {
    /// The project's name.
    pub name: String,
    /// The environment: empty for the one the names suggest, `none` for none.
    pub env: String,
    /// The uploaded file's own name (it suggests the environment).
    pub file_name: String,
    /// Steps per segment.
    pub segment_len: usize,
    /// Labels wanted per pair.
    pub labels_per_pair: i64,
}

impl App {
    /// Where `user_id`'s uploads go, relative to the data dir.
    pub fn upload_dir(&self, user_id: i64) -> String {
        format!("uploads/u{user_id}")
    }

    /// Deletes what uploads cut off by a crash left (`*.part` under `uploads/`); returns how
    /// many. An upload streams into a `.part` file that is renamed once whole, so a `.part`
    /// seen when the server starts belongs to no request.
    pub fn sweep_partial_uploads(&self) -> usize {
        let root = self.config.data_dir.join("uploads");
        let Ok(users) = std::fs::read_dir(&root) else { return 0 };
        let mut n = 0;
        for dir in users.flatten().filter(|e| e.file_type().is_ok_and(|t| t.is_dir())) {
            let Ok(files) = std::fs::read_dir(dir.path()) else { continue };
            for f in files.flatten() {
                if f.file_name().to_string_lossy().ends_with(".part")
                    && std::fs::remove_file(f.path()).is_ok()
                {
                    n += 1;
                }
            }
        }
        n
    }

    /// Bytes `user_id`'s kept uploads take.
    pub async fn upload_space_used(&self, user_id: i64) -> u64 {
        let dir = self.config.data_dir.join(self.upload_dir(user_id));
        let Ok(mut entries) = tokio::fs::read_dir(&dir).await else { return 0 };
        let mut total = 0;
        while let Ok(Some(e)) = entries.next_entry().await {
            total += e.metadata().await.map_or(0, |m| m.len());
        }
        total
    }

    /// Starts `user_id`'s upload of one dataset file.
    pub async fn begin_upload(&self, user_id: i64) -> AppResult<Upload> {
        let folder = self.upload_dir(user_id);
        let dir = self.config.data_dir.join(&folder);
        tokio::fs::create_dir_all(&dir).await.map_err(|e| AppError::Internal(e.to_string()))?;
        let relative = format!("{folder}/{}.hdf5", super::random_token());
        let used = self.upload_space_used(user_id).await;
        let (space, max_file) = (self.config.max_upload_space_bytes, self.config.max_upload_bytes);
        let path = self.config.data_dir.join(&relative);
        Ok(Upload {
            part: path.with_extension("hdf5.part"),
            path,
            relative,
            file: None,
            wrote: 0,
            room: space.saturating_sub(used).min(max_file),
            used,
            space,
            max_file,
            kept: false,
        })
    }

    /// The project of a whole upload: the environment the form names, or the one the file's
    /// (or the project's) name suggests. The project's preparation job owns the file then.
    pub async fn create_uploaded_project(
        &self,
        mut upload: Upload,
        form: UploadForm,
        by: i64,
    ) -> AppResult<ProjectRow> {
        if upload.wrote == 0 {
            return Err(AppError::Invalid("no file was uploaded".into()));
        }
        if upload.file.is_some() {
            return Err(AppError::Internal("the upload was not finished".into()));
        }
        let env = match form.env.trim() {
            "" => crate::envs::suggest(&form.file_name).or_else(|| crate::envs::suggest(&form.name)),
            "none" => None,
            e => Some(e.to_string()),
        };
        let source = Source::Upload { path: upload.relative.clone(), name: form.name.clone() };
        let req = CreateProject {
            segment_len: form.segment_len,
            labels_per_pair: form.labels_per_pair,
            ..CreateProject::new(&form.name, env.as_deref(), source)
        };
        let (p, _) = self.create_project(req, Some(by)).await?;
        upload.kept = true;
        Ok(p)
    }
}

impl Upload {
    /// Appends the next bytes of the file, refusing a file that is not HDF5 and one over the
    /// per-file limit or the researcher's space (the message says which).
    pub async fn write(&mut self, chunk: &[u8]) -> AppResult<()> {
        if self.wrote == 0 && !chunk.starts_with(HDF5_SIGNATURE) {
            return Err(AppError::Invalid(
                "the file is not HDF5 (D4RL .hdf5 or Minari main_data.hdf5 expected)".into(),
            ));
        }
        self.wrote += chunk.len() as u64;
        if self.wrote > self.room {
            return Err(AppError::Invalid(if self.room < self.max_file {
                format!(
                    "your uploads take {} MiB of your {} MiB: delete a project's data or ask an admin for more space",
                    self.used >> 20,
                    self.space >> 20
                )
            } else {
                format!("the file is over the {} MiB limit", self.max_file >> 20)
            }));
        }
        let io = |e: std::io::Error| AppError::Internal(e.to_string());
        if self.file.is_none() {
            self.file = Some(tokio::fs::File::create(&self.part).await.map_err(io)?);
        }
        self.file.as_mut().expect("opened above").write_all(chunk).await.map_err(io)
    }

    /// The file is whole: synced and moved from its `.part` name into place.
    pub async fn finish(&mut self) -> AppResult<()> {
        let io = |e: std::io::Error| AppError::Internal(e.to_string());
        if let Some(f) = self.file.take() {
            f.sync_all().await.map_err(io)?;
            tokio::fs::rename(&self.part, &self.path).await.map_err(io)?;
        }
        Ok(())
    }

    /// Bytes received so far.
    pub fn bytes(&self) -> u64 {
        self.wrote
    }
}

impl Drop for Upload {
    fn drop(&mut self) {
        if !self.kept {
            let _ = std::fs::remove_file(&self.part);
            let _ = std::fs::remove_file(&self.path);
        }
    }
}
