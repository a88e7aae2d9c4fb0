//! Label imports as jobs. A researcher's JSON Lines file (up to the request limit, 64 MiB,
//! about 650k labels) is stored in their upload folder and hashed; a job then reads it, checks
//! every line and segment against the project's dataset, and writes it in short batches
//! ([`BATCH`] labels a transaction), reporting progress. Nothing counts until the last batch is
//! in (the store leaves a running import's labels out), and a failed or cancelled import's rows
//! are deleted. The same file (SHA-256) is imported into a project once.
//!
//! A Uni-RLHF label triple (three pickles, as the crowd platform writes them) goes the same
//! way: it is read against the project's dataset in the request, so a wrong file is refused at
//! once with the reason, and its labels are queued as a preflab file whose labels are the
//! `uni-rlhf` annotator's, not the researcher's: the project's own crowd can label more pairs
//! beside them, and aggregation and stats keep the two apart.
//!
//! Why a job: written in one request and one transaction, 150k labels held SQLite's only
//! writer for ~30 s, so annotators' `next` and submits waited behind it, and 650k ran into the
//! request timeout.

use super::jobs::{ImportLabelsPayload, JobCtx, JobError, JobPayload};
use super::{App, AppError, AppResult};
use crate::data::labels::Label;
use crate::store::{ImportedLabel, Job, LabelImportRow, NewLabelImport};

/// Labels written per transaction: small enough that an annotator's write waits a few tens of
/// milliseconds behind one, large enough that the commits' fsyncs do not dominate.
pub const BATCH: usize = 500;

impl App {
    /// Stores a label file and queues its import job.
    pub async fn queue_label_import(
        &self,
        project_id: i64,
        actor_id: i64,
        file_name: &str,
        body: &[u8],
    ) -> AppResult<(LabelImportRow, Job)> {
        let import = self.store_label_file(project_id, actor_id, file_name, body, None).await?;
        self.queue_stored_import(project_id, import).await
    }

    /// Reads a Uni-RLHF triple (`files`: three `(file name, bytes)`, named as Uni-RLHF names
    /// them: `human_label_…`/`fake_label_…`, `indices_1_…`, `indices_2_…`) against the
    /// project's dataset and queues its labels as the `uni-rlhf` annotator's.
    pub async fn queue_uni_rlhf_import(
        &self,
        project_id: i64,
        actor_id: i64,
        files: Vec<(String, Vec<u8>)>,
    ) -> AppResult<(LabelImportRow, Job)> {
        let project = self.store.project(project_id).await?;
        let dataset_id =
            project.dataset_id.ok_or_else(|| AppError::Conflict("project has no dataset yet".into()))?;
        if files.len() != 3 {
            return Err(AppError::Invalid(format!(
                "a Uni-RLHF label set is three files (human_label_*, indices_1_*, indices_2_*), not {}",
                files.len()
            )));
        }
        let ds = self.dataset(dataset_id).await?;
        // The names say which file is which and the segment length; parsing is CPU work.
        let read = tokio::task::spawn_blocking(move || -> AppResult<(String, Vec<u8>)> {
            // A browser may send a path: only the base name is Uni-RLHF's.
            let base = |n: &str| n.rsplit(['/', '\\']).next().unwrap_or(n).to_string();
            let files: Vec<(String, Vec<u8>)> = files.into_iter().map(|(n, b)| (base(&n), b)).collect();
            let names: Vec<&str> = files.iter().map(|(n, _)| n.as_str()).collect();
            let triple = crate::data::uni_rlhf::triple_named(&names)?;
            let bytes_of = |path: &std::path::Path| {
                files
                    .iter()
                    .find(|(n, _)| std::path::Path::new(n) == path)
                    .map_or(&[][..], |(_, b)| b.as_slice())
            };
            let bytes = [bytes_of(&triple.labels), bytes_of(&triple.indices_1), bytes_of(&triple.indices_2)];
            let labels = crate::data::uni_rlhf::import_bytes(&triple, bytes, &ds)?;
            let mut body = Vec::new();
            for l in &labels {
                serde_json::to_writer(&mut body, l).map_err(|e| AppError::Internal(e.to_string()))?;
                body.push(b'\n');
            }
            Ok((triple.labels.to_string_lossy().into_owned(), body))
        })
        .await
        .map_err(|e| AppError::Internal(format!("reading the label files: {e}")))??;
        let (name, body) = read;
        let as_user = self.store.import_annotator("uni-rlhf").await?;
        let import = self.store_label_file(project_id, actor_id, &name, &body, Some(as_user.id)).await?;
        self.queue_stored_import(project_id, import).await
    }

    /// Queues the job of a stored import.
    async fn queue_stored_import(
        &self,
        project_id: i64,
        import: LabelImportRow,
    ) -> AppResult<(LabelImportRow, Job)> {
        let payload = JobPayload::ImportLabels(ImportLabelsPayload { project_id, import_id: import.id });
        let queued = async {
            let job = self.enqueue(&payload, Some(project_id)).await?;
            self.store.set_label_import_job(import.id, job.id).await?;
            Ok::<_, AppError>(job)
        };
        match queued.await {
            Ok(job) => Ok((LabelImportRow { job_id: Some(job.id), ..import }, job)),
            Err(e) => {
                let _ = self.store.finish_label_import(import.id, Some(&e.to_string())).await;
                if let Ok(file) = self.data_path(&import.path) {
                    let _ = tokio::fs::remove_file(file).await;
                }
                Err(e)
            }
        }
    }

    /// Stores a label file and its import row. Refuses a project without a dataset, an empty
    /// file, one over the researcher's upload space, and one already imported into the project.
    async fn store_label_file(
        &self,
        project_id: i64,
        actor_id: i64,
        file_name: &str,
        body: &[u8],
        label_as: Option<i64>,
    ) -> AppResult<LabelImportRow> {
        let project = self.store.project(project_id).await?;
        if project.dataset_id.is_none() {
            return Err(AppError::Conflict("project has no dataset yet".into()));
        }
        if body.iter().all(u8::is_ascii_whitespace) {
            return Err(AppError::Invalid("the file holds no labels".into()));
        }
        let used = self.upload_space_used(actor_id).await;
        let space = self.config.max_upload_space_bytes;
        if used + body.len() as u64 > space {
            return Err(AppError::Invalid(format!(
                "your uploads take {} MiB of your {} MiB: this file needs {} MiB more",
                used >> 20,
                space >> 20,
                (body.len() as u64 + (1 << 20) - 1) >> 20
            )));
        }
        use sha2::{Digest, Sha256};
        let sha256 = hex::encode(Sha256::digest(body));
        let folder = self.upload_dir(actor_id);
        let relative = format!("{folder}/labels-{}.jsonl", super::random_token());
        let path = self.config.data_dir.join(&relative);
        let written = async {
            tokio::fs::create_dir_all(self.config.data_dir.join(&folder)).await?;
            tokio::fs::write(&path, body).await?;
            tokio::fs::File::open(&path).await?.sync_all().await
        };
        written.await.map_err(|e| AppError::Internal(format!("storing the label file: {e}")))?;
        let shown_name: String = file_name.chars().filter(|c| !c.is_control()).take(200).collect();
        let new = NewLabelImport {
            project_id,
            actor_id,
            sha256,
            file_name: if shown_name.is_empty() { "labels.jsonl".into() } else { shown_name },
            path: relative,
            bytes: body.len() as i64,
            label_as,
        };
        let r = self.store.create_label_import(&new).await;
        if r.is_err() {
            let _ = tokio::fs::remove_file(&path).await;
        }
        Ok(r?)
    }

    /// A project's label imports, newest first.
    pub async fn label_imports(&self, project_id: i64) -> AppResult<Vec<LabelImportRow>> {
        self.store.project(project_id).await?;
        Ok(self.store.label_imports(project_id).await?)
    }

    /// Imports a label file now, in this task (the CLI's benches and tests): the job's work
    /// without the queue. Returns the number of labels.
    pub async fn import_jsonl(&self, project_id: i64, actor_id: i64, body: &[u8]) -> AppResult<usize> {
        let import = self.store_label_file(project_id, actor_id, "labels.jsonl", body, None).await?;
        match self.run_label_import(&import, None).await? {
            Written::All(n) => Ok(n),
            Written::Stopped => Err(AppError::Internal("the import stopped".into())),
        }
    }

    /// The job: reads, checks and writes the import, and records its end; on a shutdown the
    /// import is left as it is, for the job to start over when it is claimed again.
    pub(super) async fn import_labels_job(
        &self,
        ctx: &JobCtx,
        p: &ImportLabelsPayload,
    ) -> Result<serde_json::Value, JobError> {
        let import = self.store.label_import(p.import_id).await?;
        if import.state == "done" || import.state == "failed" {
            return Ok(
                serde_json::json!({"import_id": import.id, "labels": import.imported, "state": import.state}),
            );
        }
        match self.run_label_import(&import, Some(ctx)).await {
            Ok(Written::All(n)) => Ok(serde_json::json!({"import_id": import.id, "labels": n})),
            // A shutdown hands the job back; a cancel ends it as cancelled (the import failed).
            Ok(Written::Stopped) => Err(JobError::Cancelled),
            Err(e) => {
                let cancelled =
                    ctx.is_cancelled() || self.store.cancel_requested(ctx.job.id).await.unwrap_or(false);
                Err(if cancelled { JobError::Cancelled } else { e.into() })
            }
        }
    }

    /// Runs an import to its end: done, or failed with its rows deleted (a cancel is a
    /// failure too), unless the job's process is shutting down. The stored file goes once the
    /// import has ended.
    async fn run_label_import(&self, import: &LabelImportRow, job: Option<&JobCtx>) -> AppResult<Written> {
        let r = self.write_label_import(import, job).await;
        if matches!(r, Ok(Written::Stopped)) {
            return r;
        }
        if let Ok(file) = self.data_path(&import.path) {
            let _ = tokio::fs::remove_file(file).await;
        }
        match &r {
            Ok(Written::All(n)) => {
                self.import_boundary(n.div_ceil(BATCH)).await;
                // Counts only if no cancel landed first (the cancel's answer depends on it).
                let counted = match job {
                    Some(ctx) => self.store.finish_label_import_of_job(import.id, ctx.job.id).await?,
                    None => {
                        self.store.finish_label_import(import.id, None).await?;
                        true
                    }
                };
                if !counted {
                    let why = format!("cancelled after all {n} labels were written, before they counted");
                    self.store.finish_label_import(import.id, Some(&why)).await?;
                    return Err(AppError::Conflict(why));
                }
                self.import_boundary(n.div_ceil(BATCH) + 1).await;
                self.after_label(import.project_id).await;
            }
            Ok(Written::Stopped) => {}
            Err(e) => self.store.finish_label_import(import.id, Some(&e.to_string())).await?,
        }
        r
    }

    async fn write_label_import(&self, import: &LabelImportRow, job: Option<&JobCtx>) -> AppResult<Written> {
        let report = |done: usize, total: usize| {
            if let Some(ctx) = job {
                ctx.report(serde_json::json!({"stage": "writing labels", "done": done, "total": total}))
            }
        };
        let project = self.store.project(import.project_id).await?;
        let dataset_id =
            project.dataset_id.ok_or_else(|| AppError::Conflict("project has no dataset yet".into()))?;
        let ds = self.dataset(dataset_id).await?;
        let file = self.data_path(&import.path)?;
        let origin = std::path::PathBuf::from(&import.file_name);
        // Parsing 64 MiB is CPU work: off the runtime's threads.
        let labels = tokio::task::spawn_blocking(move || -> AppResult<Vec<Label>> {
            let body = std::fs::read(&file).map_err(|_| {
                AppError::Invalid("the stored label file is gone (the server's data dir was changed)".into())
            })?;
            let labels = crate::data::labels::parse_jsonl(&body[..], &origin)?;
            crate::data::labels::check_against(&labels, &ds, &origin)?;
            Ok(labels)
        })
        .await
        .map_err(|e| AppError::Internal(format!("reading the label file: {e}")))??;
        if labels.is_empty() {
            return Err(AppError::Invalid("the file holds no labels".into()));
        }
        let total = labels.len();
        self.store.start_label_import(import.id, total as i64).await?;
        report(0, total);
        for (b, chunk) in labels.chunks(BATCH).enumerate() {
            self.import_boundary(b).await;
            if let Some(ctx) = job {
                if ctx.is_shutting_down() {
                    return Ok(Written::Stopped);
                }
                // The database's flag, not the heartbeat's copy of it (a second late: a whole
                // import can be written in that time).
                if ctx.is_cancelled() || self.store.cancel_requested(ctx.job.id).await? {
                    return Err(AppError::Conflict(format!(
                        "cancelled after {} of {total} labels",
                        b * BATCH
                    )));
                }
            }
            let rows: Vec<ImportedLabel> = chunk
                .iter()
                .map(|l| ImportedLabel {
                    a: (l.a.start as i64, l.a.len as i64),
                    b: (l.b.start as i64, l.b.len as i64),
                    y: l.y,
                    skip: l.skip.clone(),
                    source: l.source(),
                })
                .collect();
            self.store.write_label_import_batch(import, b * BATCH, &rows).await?;
            report((b * BATCH + chunk.len()).min(total), total);
            // Let the requests waiting for the writer go before the next batch.
            tokio::task::yield_now().await;
        }
        Ok(Written::All(total))
    }
}

/// A test's hold on label imports' batch boundaries ([`App::import_stepper`]).
#[cfg(feature = "test-support")]
#[derive(Default)]
pub struct Stepper {
    /// (where the import is, the test's go-aheads).
    #[allow(clippy::type_complexity)]
    pub channels: std::sync::Mutex<
        Option<(
            tokio::sync::mpsc::UnboundedSender<usize>,
            std::sync::Arc<tokio::sync::Mutex<tokio::sync::mpsc::UnboundedReceiver<()>>>,
        )>,
    >,
}

#[cfg(feature = "test-support")]
impl std::fmt::Debug for Stepper {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Stepper")
    }
}

impl App {
    /// At batch boundary `at` of an import: a test holding [`App::import_stepper`] is told
    /// and lets it go on; otherwise nothing.
    async fn import_boundary(&self, at: usize) {
        #[cfg(feature = "test-support")]
        {
            let channels = self.import_stepper.channels.lock().unwrap_or_else(|p| p.into_inner()).clone();
            if let Some((at_tx, go)) = channels {
                let _ = at_tx.send(at);
                let _ = go.lock().await.recv().await;
            }
        }
        let _ = at;
    }
}

/// How far an import got.
enum Written {
    /// Every label is in.
    All(usize),
    /// Stopped for a shutdown; its job starts over.
    Stopped,
}
