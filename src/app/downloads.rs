//! Downloads and their lineage cards: a reward version, a relabeled dataset, a run's policy
//! bundle or an evaluation's rollouts, each as a tar with the card that says what made it.

use super::{App, AppError, AppResult};
use crate::learn::bundle::POLICY_FILE;
use crate::learn::run::RunDir;
use crate::store::ProjectRow;
use serde_json::{Value, json};
use std::path::{Path, PathBuf};

impl App {
    /// The lineage card of an artifact of `project`: dataset, label set, reward version,
    /// normalization (and, from the callers below, run and evaluation).
    pub(super) async fn lineage(
        &self,
        project: &ProjectRow,
        reward_version_id: Option<i64>,
        norm: Option<&str>,
    ) -> AppResult<Value> {
        let dataset = match project.dataset_id {
            Some(id) => {
                let d = self.store.dataset(id).await?;
                json!({"id": d.id, "name": d.name, "sha256": d.sha256, "rows": d.rows, "episodes": d.episodes})
            }
            None => Value::Null,
        };
        let reward = match reward_version_id {
            Some(id) => {
                let v = self.store.reward_version(id).await?;
                json!({"id": v.id, "version": v.version, "mode": v.mode, "heldout_accuracy": v.heldout_accuracy,
                    "heldout_pairs": v.heldout_pairs, "labels": {"count": v.label_count, "pairs": v.pair_count,
                    "sha256": v.labels_sha256, "aggregation": v.aggregation}})
            }
            None => Value::Null,
        };
        Ok(json!({
            "preflab_version": env!("CARGO_PKG_VERSION"),
            "project": {"id": project.id, "name": project.settings.name, "env": project.settings.env},
            "dataset": dataset,
            "reward_version": reward,
            "normalization": norm,
        }))
    }

    /// The lineage card of a reward version.
    pub async fn reward_version_card(&self, id: i64) -> AppResult<Value> {
        let v = self.store.reward_version(id).await?;
        let project = self.store.project(v.project_id).await?;
        self.lineage(&project, Some(v.id), None).await
    }

    /// The lineage card of a relabeled dataset.
    pub async fn relabel_card(&self, id: i64) -> AppResult<Value> {
        let r = self.store.relabel(id).await?;
        let project = self.store.project(r.project_id).await?;
        let mut card = self.lineage(&project, Some(r.reward_version_id), Some(&r.normalization)).await?;
        card["relabel"] = json!({"id": r.id, "rows": r.rows_count, "pearson_with_ground_truth": r.pearson});
        Ok(card)
    }

    /// The lineage card of a run: its relabel's card, the resolved config and the scores.
    pub async fn run_card(&self, id: i64) -> AppResult<Value> {
        let run = self.store.run(id).await?;
        let project = self.store.project(run.project_id).await?;
        let mut card = match run.relabel_id {
            Some(r) => self.relabel_card(r).await?,
            None => {
                let mut c = self.lineage(&project, None, None).await?;
                c["reward"] = "ground-truth".into();
                c
            }
        };
        let run_json: Value = tokio::fs::read_to_string(RunDir::new(self.data_path(&run.path)?).run_json())
            .await
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or(Value::Null);
        let summary: Value =
            run.summary_json.as_deref().and_then(|s| serde_json::from_str(s).ok()).unwrap_or(Value::Null);
        card["run"] = json!({"id": run.id, "name": run.name, "algo": run.algo, "config": run_json["config"],
            "steps": summary["steps"]});
        card["scores"] = json!({"last": summary["last"], "best": summary["best"]});
        Ok(card)
    }

    /// The lineage card of an evaluation.
    pub async fn evaluation_card(&self, id: i64) -> AppResult<Value> {
        let e = self.store.evaluation(id).await?;
        let mut card = self.run_card(e.run_id).await?;
        let report: Value =
            e.report_json.as_deref().and_then(|s| serde_json::from_str(s).ok()).unwrap_or(Value::Null);
        card["evaluation"] = json!({"id": e.id, "episodes": e.episodes, "seed": e.seed, "best_policy": e.best != 0,
            "return_mean": report["return_mean"], "normalized_score_mean": report["normalized_score_mean"]});
        Ok(card)
    }
}

/// A download: files of a folder (or one file) under the data dir plus the lineage card.
#[derive(Debug, Clone)]
pub struct Download {
    /// The file name the browser saves.
    pub filename: String,
    /// What to send.
    pub body: DownloadBody,
}

/// What a download sends.
#[derive(Debug, Clone)]
pub enum DownloadBody {
    /// A folder as a `.tar`, `lineage.json` added at its top.
    Tar {
        /// The folder.
        dir: PathBuf,
        /// The name of the folder inside the archive.
        prefix: String,
        /// The lineage card.
        lineage: Value,
    },
    /// One file as it is.
    File(PathBuf),
}

impl App {
    /// A run's policy bundle (`best`: the best evaluation's) as a tar.
    pub async fn bundle_download(&self, run_id: i64, best: bool) -> AppResult<Download> {
        let run = self.store.run(run_id).await?;
        let folder = if best { "best-policy" } else { "policy" };
        let dir = RunDir::new(self.data_path(&run.path)?).policy(best);
        if !dir.join(POLICY_FILE).exists() {
            return Err(AppError::NotFound(format!("run {run_id} has no {folder} yet")));
        }
        let lineage = self.run_card(run_id).await?;
        Ok(Download {
            filename: format!("run-{run_id}-{folder}.tar"),
            body: DownloadBody::Tar { dir, prefix: format!("run-{run_id}-{folder}"), lineage },
        })
    }

    /// A reward version's model folder (and its label set) as a tar.
    pub async fn reward_download(&self, id: i64) -> AppResult<Download> {
        let v = self.store.reward_version(id).await?;
        let model = self.data_path(&v.path)?;
        let dir = model.parent().map(Path::to_path_buf).unwrap_or(model);
        let lineage = self.reward_version_card(id).await?;
        Ok(Download {
            filename: format!("project-{}-reward-v{}.tar", v.project_id, v.version),
            body: DownloadBody::Tar { dir, prefix: format!("reward-v{}", v.version), lineage },
        })
    }

    /// A relabeled dataset (D4RL HDF5; its lineage card is in `metadata/preflab_lineage`).
    pub async fn relabel_download(&self, id: i64) -> AppResult<Download> {
        let r = self.store.relabel(id).await?;
        Ok(Download {
            filename: format!("project-{}-relabeled-{}.hdf5", r.project_id, r.id),
            body: DownloadBody::File(self.data_path(&r.path)?),
        })
    }

    /// An evaluation's MCAP files as a tar.
    pub async fn evaluation_download(&self, id: i64) -> AppResult<Download> {
        let e = self.store.evaluation(id).await?;
        if e.report_json.is_none() {
            return Err(AppError::NotFound(format!("evaluation {id} has not finished")));
        }
        let lineage = self.evaluation_card(id).await?;
        Ok(Download {
            filename: format!("evaluation-{id}-mcap.tar"),
            body: DownloadBody::Tar {
                dir: self.data_path(&e.path)?,
                prefix: format!("evaluation-{id}"),
                lineage,
            },
        })
    }
}

/// Writes `dir` (files, recursively) as a tar with `lineage.json` first into `out`. Entries
/// keep their files' times (the lineage card takes the folder's), so an unpacked download
/// says when its files were made.
pub fn write_tar(dir: &Path, prefix: &str, lineage: &Value, out: impl std::io::Write) -> std::io::Result<()> {
    let mut tar = tar::Builder::new(out);
    tar.mode(tar::HeaderMode::Complete);
    let card = serde_json::to_vec_pretty(lineage).expect("cards serialize");
    let made = std::fs::metadata(dir)?.modified()?;
    let mut header = tar::Header::new_gnu();
    header.set_size(card.len() as u64);
    header.set_mode(0o644);
    header.set_mtime(made.duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs()));
    header.set_cksum();
    tar.append_data(&mut header, format!("{prefix}/lineage.json"), card.as_slice())?;
    tar.append_dir_all(prefix, dir)?;
    tar.into_inner()?.flush()
}

#[cfg(test)]
mod tests {
    use super::write_tar;

    #[test]
    fn a_downloads_entries_carry_their_files_times_not_1970() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("episode-0000.mcap"), b"x").unwrap();
        let mut bytes = Vec::new();
        write_tar(dir.path(), "evaluation-1", &serde_json::json!({"id": 1}), &mut bytes).unwrap();
        let mut archive = tar::Archive::new(bytes.as_slice());
        let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs();
        let mut names = Vec::new();
        for e in archive.entries().unwrap() {
            let e = e.unwrap();
            let t = e.header().mtime().unwrap();
            names.push(e.path().unwrap().display().to_string());
            assert!(now - 3600 < t && t <= now + 60, "{:?} dated {t}", names.last());
        }
        assert_eq!(names[0], "evaluation-1/lineage.json");
        assert!(names.iter().any(|n| n == "evaluation-1/episode-0000.mcap"), "{names:?}");
    }
}
