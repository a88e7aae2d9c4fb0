//! `preflab bench retrain`: the time from the Nth label to a new reward version in the app,
//! N = 100 and 1000, from scratch and fine-tuning: labels stored, the retraining asked for
//! (what the Nth label does when `retrain_every` = N), the job claimed by the in-process
//! worker, the labels aggregated and written, the ensemble trained (the paper's size: 3
//! members, 256 x 3), the version recorded. The reference, measured in the same run, is the
//! same training run directly through the pipeline on the same label files; the ratio is
//! what the app adds.

use crate::app::jobs::PreparePayload;
use crate::app::projects::CreateProject;
use crate::app::{App, AppConfig};
use crate::cli::print_json;
use crate::data::labels::Label;
use crate::learn::pipeline::{self, FineTuneSpec, RewardSpec};
use crate::learn::samplers::{SamplerConfig, sample_pairs};
use crate::learn::teachers::{TeacherConfig, TeacherKind, teach};
use crate::store::{JobStatus, Role, Store};
use anyhow::{Context, bail};
use clap::Args as ClapArgs;
use rand::SeedableRng;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// `preflab bench retrain` arguments.
#[derive(Debug, ClapArgs)]
pub struct Args {
    /// Label counts N: the version is trained on N labels, then fine-tuned on N more.
    #[arg(long, value_delimiter = ',', default_value = "100,1000")]
    labels: Vec<usize>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, serde::Serialize)]
struct Row {
    labels: usize,
    mode: &'static str,
    app_seconds: f64,
    pipeline_seconds: f64,
    ratio: f64,
    heldout_accuracy: Option<f64>,
}

/// Runs the bench.
pub fn run(a: Args) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let mut rows = Vec::new();
    for &n in &a.labels {
        for row in rt.block_on(one(n))? {
            eprintln!(
                "{:>5} labels, {:<10}: label -> version {:.2} s in the app vs {:.2} s through the pipeline alone ({:.2}x); held-out accuracy {}",
                row.labels,
                row.mode,
                row.app_seconds,
                row.pipeline_seconds,
                row.ratio,
                row.heldout_accuracy.map_or("n/a".into(), |x| format!("{x:.3}"))
            );
            rows.push(row);
        }
    }
    if a.json {
        print_json(&rows)?;
    }
    Ok(())
}

/// `n` oracle labels of uniform pairs, as JSON Lines.
fn oracle_jsonl(ds: &crate::data::Dataset, n: usize, seed: u64) -> anyhow::Result<String> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let rewards = ds.rewards.as_ref().context("the generated dataset has rewards")?;
    let teacher = TeacherConfig::new(TeacherKind::Oracle, 0.0);
    let pairs = sample_pairs(ds, n, &SamplerConfig::uniform(50), None, &mut rng)?;
    let mut out = String::new();
    for l in teach(&teacher, rewards, &pairs, &mut rng) {
        let l = Label { annotator: Some("oracle".into()), ..l };
        out.push_str(&serde_json::to_string(&l)?);
        out.push('\n');
    }
    Ok(out)
}

async fn one(n: usize) -> anyhow::Result<Vec<Row>> {
    let dir = tempfile::tempdir()?;
    let url = format!("sqlite://{}?mode=rwc", dir.path().join("preflab.db").display());
    let app = Arc::new(App::new(Store::connect(&url).await?, AppConfig::new(dir.path())));
    let admin = app.store().create_user("bench", Role::Admin, None).await?;
    let mut req = CreateProject::generated("bench", "point-maze-umaze", 20_000, 0);
    (req.initial_pairs, req.gold_pairs, req.practice_pairs, req.repeat_share) = (10, 0, 0, 0.0);
    let (p, _) = app.create_project(req.clone(), None).await.map_err(|e| anyhow::anyhow!("{e}"))?;
    app.prepare_project(&PreparePayload { project_id: p.id, request: req }, &|_, _| {})
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let project = app.store().project(p.id).await?;
    let ds =
        app.dataset(project.dataset_id.context("prepared")?).await.map_err(|e| anyhow::anyhow!("{e}"))?;
    let dataset_path =
        app.data_path(&app.store().dataset(project.dataset_id.context("prepared")?).await?.path)?;
    let stop = tokio_util::sync::CancellationToken::new();
    let worker = tokio::spawn(crate::app::jobs::run_worker(app.clone(), "bench".into(), stop.clone()));
    // The prepare job the project queued is redundant here (prepared above); let it finish.
    tokio::time::sleep(Duration::from_millis(800)).await;

    let mut rows = Vec::new();
    for (mode, seed) in [("scratch", 1u64), ("fine-tune", 2)] {
        let body = oracle_jsonl(&ds, n, seed)?;
        app.import_jsonl(p.id, admin.id, body.as_bytes()).await.map_err(|e| anyhow::anyhow!("{e}"))?;
        // The Nth label is stored: from here to the version row.
        let t0 = Instant::now();
        let job = app
            .request_reward_version(p.id, mode == "scratch", "bench")
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let job = loop {
            let j = app.store().job(job.id).await?;
            match j.status {
                JobStatus::Done => break j,
                JobStatus::Failed | JobStatus::Cancelled => bail!("reward job failed: {:?}", j.error),
                _ => tokio::time::sleep(Duration::from_millis(10)).await,
            }
        };
        let app_seconds = t0.elapsed().as_secs_f64();
        let v = app
            .store()
            .reward_version(
                job.result.as_ref().and_then(|r| r["reward_version_id"].as_i64()).context("version")?,
            )
            .await?;
        // The reference: the same training through the pipeline, on the files the job wrote.
        let folder = app.data_path(&v.path)?.parent().context("model folder")?.to_path_buf();
        let parent = match v.parent_id {
            Some(id) => Some(app.data_path(&app.store().reward_version(id).await?.path)?),
            None => None,
        };
        let out = tempfile::tempdir()?;
        let spec = RewardSpec {
            dataset: dataset_path.clone(),
            labels: folder.join(if parent.is_some() { "new.jsonl" } else { "labels.jsonl" }),
            out: out.path().join("model"),
            config: Default::default(),
            sets: Vec::new(),
            fine_tune: parent.map(|init| FineTuneSpec {
                init,
                steps: job.result.as_ref().and_then(|r| r["fine_tune_steps"].as_u64()).unwrap_or(0) as usize,
                replay: crate::app::rewards::RetrainSettings::default().replay,
                replay_labels: Some(folder.join("replay.jsonl")).filter(|p| p.exists()),
                early_stop: crate::app::rewards::RetrainSettings::default().early_stop,
            }),
        };
        let t1 = Instant::now();
        app.compute(move || pipeline::fit_reward(&spec, &mut |_| {}, &|| false).map(|_| ()))
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))??;
        let pipeline_seconds = t1.elapsed().as_secs_f64();
        rows.push(Row {
            labels: n,
            mode,
            app_seconds,
            pipeline_seconds,
            ratio: app_seconds / pipeline_seconds,
            heldout_accuracy: v.heldout_accuracy,
        });
    }
    stop.cancel();
    let _ = worker.await;
    Ok(rows)
}
