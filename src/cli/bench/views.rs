//! `preflab bench views`: the researcher's views under load, on loopback against a
//! `preflab serve` child (SQLite):
//! - **SSE**: N pages (default 50) hold the project's live stream while a DTR run (tiny
//!   network, a loss line every step) trains in the server's worker; events per second
//!   delivered in all, and per page against the events the feed produced in the same window
//!   (the reference: 1.00 means no page missed one).
//! - **Replay** (needs node, web/node_modules and Chromium): two 999-step mountain-car
//!   episodes side by side in headless Chromium (`web/bench/replay.mjs`): frames per second
//!   against the same browser's bare `requestAnimationFrame` rate measured in the same page
//!   (the 60 fps target), and the time to the first frame (served by range requests, parsed,
//!   drawn) against fetching the same file whole.
//! - **Robot** (needs the above and Python with gymnasium and mujoco): the annotator's page on
//!   a Hopper project (`web/tests/robot.mjs`), two MuJoCo segments playing side by side:
//!   the page's frame rate while they play against the same page's rate paused (the
//!   reference; 1.00 means drawing the robots costs no frames). A timed check, so a bench and
//!   not a test: it reads low on a loaded machine.

use crate::app::jobs::PreparePayload;
use crate::app::projects::CreateProject;
use crate::app::runs::{EvaluateRequest, LaunchRun};
use crate::app::{App, AppConfig};
use crate::store::{JobStatus, Role, Store};
use anyhow::{Context, bail};
use clap::Args as ClapArgs;
use std::process::Command;
use std::time::{Duration, Instant};

/// `preflab bench views` arguments.
#[derive(Debug, ClapArgs)]
pub struct Args {
    /// Open pages on the live stream.
    #[arg(long, default_value_t = 50)]
    pages: usize,
    /// Seconds the pages listen.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Skip the browser part.
    #[arg(long)]
    no_browser: bool,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

async fn wait(app: &App, job: i64, limit: Duration) -> anyhow::Result<()> {
    let t0 = Instant::now();
    loop {
        let j = app.store().job(job).await?;
        match j.status {
            JobStatus::Done => return Ok(()),
            JobStatus::Failed | JobStatus::Cancelled => bail!("job {job}: {:?} {:?}", j.status, j.error),
            _ if t0.elapsed() > limit => bail!("job {job} not done after {limit:?}"),
            _ => tokio::time::sleep(Duration::from_millis(200)).await,
        }
    }
}

/// Runs the bench.
pub fn run(a: Args) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let out = rt.block_on(bench(&a))?;
    if a.json {
        crate::cli::print_json(&out)?;
    }
    Ok(())
}

async fn bench(a: &Args) -> anyhow::Result<serde_json::Value> {
    let dir = tempfile::tempdir()?;
    let url = format!("sqlite://{}?mode=rwc", dir.path().join("preflab.db").display());
    let app = App::new(Store::connect(&url).await?, AppConfig::new(dir.path()));
    let mut req = CreateProject::generated("bench", "mountain-car", 20_000, 0);
    (req.initial_pairs, req.gold_pairs, req.practice_pairs) = (50, 0, 0);
    let (p, _) = app.create_project(req.clone(), None).await.map_err(|e| anyhow::anyhow!("{e}"))?;
    app.prepare_project(&PreparePayload { project_id: p.id, request: req }, &|_, _| {})
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let user = app.store().create_user("bench", Role::Researcher, None).await?;
    app.store().set_member(p.id, user.id, Some(crate::store::MemberRole::Owner)).await?;
    let err = |e: crate::app::AppError| anyhow::anyhow!("{e}");
    let (token, _) = app.create_api_token(user.id, "bench").await.map_err(err)?;
    let signin = app.create_signin_link(user.id, 3_600_000).await.map_err(err)?;
    let (mut child, base) = super::serve::spawn_serve(&url, dir.path())?;
    let tiny = serde_json::json!({"embed_dim": 16, "n_layer": 1, "n_head": 2, "n_inner": 32, "context_len": 4,
        "batch_size": 8, "critic_hidden": 16, "critic_depth": 2});
    let launch = |algo: &str, steps: usize, config: &serde_json::Value| -> anyhow::Result<LaunchRun> {
        Ok(serde_json::from_value(
            serde_json::json!({"algo": algo, "reward": "ground-truth", "steps": steps,
            "eval_every": 0, "eval_episodes": 1, "checkpoint_every": steps, "config": config}),
        )?)
    };

    // The replay's episodes first (the worker is free): a TD3BC policy one step from its
    // random start pushes too weakly to climb the hill, so both episodes run all 999 steps.
    let mut replay = serde_json::Value::Null;
    if !a.no_browser {
        let r = app
            .launch_run(p.id, &launch("td3bc", 1, &serde_json::json!({}))?, None)
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        wait(&app, r.job_id.context("job")?, Duration::from_secs(300)).await?;
        let e = app
            .request_evaluation(r.id, &EvaluateRequest { episodes: 2, seed: 0, best: false })
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        wait(&app, e.job_id.context("job")?, Duration::from_secs(300)).await?;
        let web = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("web");
        let out = Command::new("node")
            .arg("bench/replay.mjs")
            .arg(format!("{base}/signin/{signin}"))
            .arg(e.id.to_string())
            .current_dir(&web)
            .output()
            .context(
                "node (the replay bench needs node, web/node_modules and Chromium; --no-browser skips it)",
            )?;
        if !out.status.success() {
            bail!("the replay bench failed: {}", String::from_utf8_lossy(&out.stderr));
        }
        replay = serde_json::from_slice(&out.stdout)?;
        eprintln!(
            "replay: two {}-step episodes side by side at {:.1} fps ({:.2}x the browser's bare frame rate of {:.1}); first frame after {:.0} ms ({:.2}x fetching the file whole, {:.0} ms)",
            replay["steps"],
            replay["fps"].as_f64().unwrap_or(0.0),
            replay["fps"].as_f64().unwrap_or(0.0) / replay["raf_fps"].as_f64().unwrap_or(1.0),
            replay["raf_fps"].as_f64().unwrap_or(0.0),
            replay["first_frame_ms"].as_f64().unwrap_or(0.0),
            replay["first_frame_ms"].as_f64().unwrap_or(0.0) / replay["fetch_ms"].as_f64().unwrap_or(1.0),
            replay["fetch_ms"].as_f64().unwrap_or(0.0),
        );
    }

    let mut robot = serde_json::Value::Null;
    if !a.no_browser {
        robot = robot_page(&app, dir.path(), &base).await?;
        eprintln!(
            "robot: the hopper pair plays at {:.1} fps, {:.2}x the same page paused ({:.1} fps)",
            robot["playingFps"].as_f64().unwrap_or(0.0),
            robot["playingFps"].as_f64().unwrap_or(0.0) / robot["pausedFps"].as_f64().unwrap_or(1.0),
            robot["pausedFps"].as_f64().unwrap_or(0.0),
        );
    }

    // SSE: a run that logs every step trains while the pages listen.
    let mut train = launch("dtr", 1_000_000, &tiny)?;
    train.checkpoint_every = Some(1_000_000);
    let r = app.launch_run(p.id, &train, None).await.map_err(|e| anyhow::anyhow!("{e}"))?;
    let t0 = Instant::now();
    while app.store().job(r.job_id.context("job")?).await?.status != JobStatus::Running {
        if t0.elapsed() > Duration::from_secs(120) {
            bail!("the background run did not start");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let http = reqwest::Client::builder().pool_max_idle_per_host(a.pages).build()?;
    let window = Duration::from_secs_f64(a.seconds);
    let mut tasks = Vec::new();
    for _ in 0..a.pages {
        let (http, url, token) =
            (http.clone(), format!("{base}/api/v1/projects/{}/events", p.id), token.clone());
        tasks.push(tokio::spawn(async move {
            let mut res = http.get(&url).bearer_auth(&token).send().await?.error_for_status()?;
            // (events after the snapshot, first and last sequence number seen)
            let (mut n, mut first, mut last, mut text) = (0u64, None, 0u64, String::new());
            let mut started: Option<Instant> = None;
            loop {
                let left = match started {
                    Some(s) if s.elapsed() >= window => break,
                    Some(s) => window - s.elapsed(),
                    None => Duration::from_secs(30),
                };
                let Ok(chunk) = tokio::time::timeout(left, res.chunk()).await else { break };
                let Some(chunk) = chunk? else { break };
                text += &String::from_utf8_lossy(&chunk);
                while let Some(end) = text.find("\n\n") {
                    let event: String = text.drain(..end + 2).collect();
                    let id = event.lines().find_map(|l| l.strip_prefix("id:")).map(str::trim);
                    let seq = id.and_then(|i| i.split_once('.')).and_then(|(_, s)| s.parse::<u64>().ok());
                    if event.contains("event: snapshot") || event.contains("event:snapshot") {
                        started = Some(Instant::now());
                        first = seq;
                    } else if let Some(seq) = seq {
                        n += 1;
                        last = seq;
                    }
                }
            }
            anyhow::Ok((n, first.unwrap_or(0), last))
        }));
    }
    let mut received = Vec::new();
    for t in tasks {
        received.push(t.await??);
    }
    let _ = child.kill();
    let _ = child.wait();
    let total: u64 = received.iter().map(|r| r.0).sum();
    let per_page = received.iter().map(|r| r.0 as f64).sum::<f64>() / received.len().max(1) as f64;
    // Each page's reference: what the feed produced between its snapshot and its last event.
    let ratios: Vec<f64> = received
        .iter()
        .filter(|r| r.2 > r.1)
        .map(|(n, first, last)| *n as f64 / (last - first) as f64)
        .collect();
    let min_ratio = ratios.iter().copied().fold(f64::INFINITY, f64::min);
    let sse = serde_json::json!({"pages": a.pages, "seconds": a.seconds, "events_per_s": total as f64 / a.seconds,
        "events_per_page_per_s": per_page / a.seconds, "min_delivered_vs_produced": min_ratio});
    eprintln!(
        "sse: {} pages while a run trains: {:.0} events/s in all ({:.1} per page per s); every page got {:.2}x of what the feed produced",
        a.pages,
        total as f64 / a.seconds,
        per_page / a.seconds,
        min_ratio
    );
    Ok(serde_json::json!({"sse": sse, "replay": replay, "robot": robot}))
}

/// The annotator's page on a Hopper project made from a file generated through Gymnasium:
/// `robot.mjs`'s measurement (frames per second playing and paused, canvases changing).
async fn robot_page(app: &App, dir: &std::path::Path, base: &str) -> anyhow::Result<serde_json::Value> {
    use crate::app::projects::Source;
    let file = "hopper-random-v2.hdf5";
    let out = Command::new(std::env::current_exe()?)
        .args(["dataset", "generate", "--env", "gym:Hopper-v4", "--policy", "random", "--steps", "2000"])
        .args(["--seed", "3", "--out"])
        .arg(dir.join(file))
        .output()?;
    if !out.status.success() {
        bail!(
            "generating the hopper file (the robot bench needs Python with gymnasium and mujoco; --no-browser skips it): {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let mut req = CreateProject::new(
        "robot",
        Some("gym:Hopper-v4"),
        Source::Upload { path: file.into(), name: file.into() },
    );
    (req.segment_len, req.initial_pairs, req.gold_pairs, req.practice_pairs) = (10, 20, 0, 0);
    let err = |e: crate::app::AppError| anyhow::anyhow!("{e}");
    let (p, _) = app.create_project(req.clone(), None).await.map_err(err)?;
    app.prepare_project(&PreparePayload { project_id: p.id, request: req }, &|_, _| {}).await.map_err(err)?;
    let (token, _) = app.create_invite(p.id, "bench", None).await.map_err(err)?;
    let web = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("web");
    let out = Command::new("node")
        .arg("tests/robot.mjs")
        .arg(format!("{base}/join/{token}?PROLIFIC_PID=bench-1"))
        .arg("hopper")
        .current_dir(&web)
        .output()
        .context("node (the robot bench needs node, web/node_modules and Chromium)")?;
    if !out.status.success() {
        bail!("the robot bench failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    let r: serde_json::Value = serde_json::from_slice(&out.stdout)?;
    if r["errors"] != serde_json::json!([]) {
        bail!("the annotator page logged errors: {r}");
    }
    Ok(r)
}
