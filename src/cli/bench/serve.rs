//! `preflab bench serve`: a bounded load run on loopback. N simulated annotators (each: ask
//! for the next pair, submit a label, again) against a `preflab serve` child process on
//! SQLite and on PostgreSQL; labels per second and p50/p99 latency of "next" and "submit",
//! next to the reference measured in the same run: the same number of concurrent clients
//! inserting single-row label transactions with the bare database client (the same pools and
//! durability settings, `Store::bare_label_inserts`), the ceiling a label store can reach.
//! With `--train dtr` each load also runs with a DTR policy run training in the server's own
//! job worker (the bench-size network: embed 128, 2 layers, H 10, batch 64), and prints the
//! latency ratio against the idle run: training must not make labeling sluggish. With
//! `--train import` the load runs while the server's worker imports a researcher's label
//! file (`--import-lines`, 150k by default, posted through the API): its p99 against the idle
//! run's is what annotators feel of a big import.

use crate::app::jobs::PreparePayload;
use crate::app::projects::CreateProject;
use crate::app::runs::LaunchRun;
use crate::app::{App, AppConfig};
use crate::cli::print_json;
use crate::store::{Store, scratch};
use anyhow::{Context, bail};
use clap::Args as ClapArgs;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// `preflab bench serve` arguments.
#[derive(Debug, ClapArgs)]
pub struct Args {
    /// Simulated annotators, one run each.
    #[arg(long, value_delimiter = ',', default_value = "50,200")]
    annotators: Vec<usize>,
    /// Databases: sqlite, postgres.
    #[arg(long, value_delimiter = ',', default_value = "sqlite,postgres")]
    db: Vec<String>,
    /// Seconds of load per run (after a 1 s warm-up).
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Each simulated annotator pauses this long on average between a pair and its answer
    /// (each pause drawn from 0.5 to 1.5 times it, each annotator starting at its own point;
    /// 0: as fast as the server allows, the stress case; real annotators take seconds).
    #[arg(long, default_value_t = 0)]
    think_ms: u64,
    /// Background work in the server during the load: `none` (idle), `dtr` (a DTR run
    /// training in the same process) and/or `import` (a label import job).
    #[arg(long, value_delimiter = ',', default_value = "none,dtr")]
    train: Vec<String>,
    /// Lines of the label file `--train import` imports.
    #[arg(long, default_value_t = 150_000)]
    import_lines: usize,
    /// PostgreSQL server to create the bench databases on.
    #[arg(long, default_value = "postgres://postgres@127.0.0.1:5432/test")]
    pg_url: String,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Clone, serde::Serialize)]
struct Row {
    db: String,
    annotators: usize,
    think_ms: u64,
    background: String,
    train_steps_per_s: Option<f64>,
    import_labels_per_s: Option<f64>,
    labels_per_s: f64,
    next_p50_ms: f64,
    next_p99_ms: f64,
    submit_p50_ms: f64,
    submit_p99_ms: f64,
    bare_inserts_per_s: f64,
    bare_p50_ms: f64,
    bare_p99_ms: f64,
    ratio_vs_bare: f64,
    errors: usize,
}

pub(super) fn pct(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() as f64 - 1.0) * p).round() as usize]
}

/// Runs the bench.
pub fn run(a: Args) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let mut rows = Vec::new();
    for db in &a.db {
        for &n in &a.annotators {
            for train in &a.train {
                let background = match train.as_str() {
                    "none" => Background::Idle,
                    "dtr" => Background::Dtr,
                    "import" => Background::Import(a.import_lines),
                    other => bail!("--train {other:?}: none, dtr or import"),
                };
                let row = rt.block_on(one(db, n, a.seconds, a.think_ms, background, &a.pg_url))?;
                eprintln!(
                    "{:<8} {:>4} annotators (think {} ms, {}): {:>7.0} labels/s (next p50 {:.1} p99 {:.1} ms, submit p50 {:.1} p99 {:.1} ms) | bare client {:>7.0} inserts/s (p50 {:.1} p99 {:.1} ms) | {:.2}x of bare",
                    row.db,
                    row.annotators,
                    row.think_ms,
                    match (row.train_steps_per_s, row.import_labels_per_s) {
                        (Some(s), _) => format!("DTR training at {s:.1} steps/s"),
                        (_, Some(l)) => format!("importing labels at {l:.0}/s"),
                        _ => "idle".into(),
                    },
                    row.labels_per_s,
                    row.next_p50_ms,
                    row.next_p99_ms,
                    row.submit_p50_ms,
                    row.submit_p99_ms,
                    row.bare_inserts_per_s,
                    row.bare_p50_ms,
                    row.bare_p99_ms,
                    row.ratio_vs_bare
                );
                rows.push(row);
            }
            let here = |r: &&Row| r.db == *db && r.annotators == n;
            let idle = rows.iter().filter(here).find(|r| r.background == "idle");
            for b in rows.iter().filter(here).filter(|r| r.background != "idle") {
                let Some(i) = idle else { break };
                eprintln!(
                    "{:<8} {:>4} annotators: p99 while {} / idle: next {:.2}x ({:.1} vs {:.1} ms), submit {:.2}x ({:.1} vs {:.1} ms)",
                    db,
                    n,
                    b.background,
                    b.next_p99_ms / i.next_p99_ms,
                    b.next_p99_ms,
                    i.next_p99_ms,
                    b.submit_p99_ms / i.submit_p99_ms,
                    b.submit_p99_ms,
                    i.submit_p99_ms
                );
            }
        }
    }
    if a.json {
        print_json(&rows)?;
    }
    Ok(())
}

/// What the server does besides serving the annotators.
#[derive(Debug, Clone, Copy)]
enum Background {
    Idle,
    Dtr,
    /// A label import of this many lines.
    Import(usize),
}

pub(super) struct Db {
    pub(super) url: String,
    pub(super) dir: tempfile::TempDir,
    pg: Option<(String, String)>,
}

pub(super) async fn make_db(kind: &str, pg_url: &str) -> anyhow::Result<Db> {
    let dir = tempfile::tempdir()?;
    match kind {
        "sqlite" => Ok(Db {
            url: format!("sqlite://{}?mode=rwc", dir.path().join("preflab.db").display()),
            dir,
            pg: None,
        }),
        "postgres" => {
            let (url, name) = scratch::create_pg_database(pg_url, "preflab_bench")
                .await
                .with_context(|| format!("PostgreSQL at {pg_url}"))?;
            Ok(Db { url, dir, pg: Some((pg_url.to_string(), name)) })
        }
        other => bail!("unknown database {other:?}: sqlite or postgres"),
    }
}

pub(super) async fn drop_db(db: Db) {
    if let Some((admin, name)) = db.pg {
        let _ = scratch::drop_pg_database(&admin, &name).await;
    }
}

/// A `preflab serve` child on loopback (any port, no demo) over `database_url` and `data_dir`,
/// and the URL it printed.
pub(super) fn spawn_serve(
    database_url: &str,
    data_dir: &std::path::Path,
) -> anyhow::Result<(std::process::Child, String)> {
    let mut child = Command::new(std::env::current_exe()?)
        .args(["serve", "--addr", "127.0.0.1:0", "--no-demo", "--database-url", database_url, "--data-dir"])
        .arg(data_dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()?;
    let mut line = String::new();
    BufReader::new(child.stdout.take().context("child stdout")?).read_line(&mut line)?;
    let url = serde_json::from_str::<serde_json::Value>(&line)?["url"].as_str().context("url")?.to_string();
    Ok((child, url))
}

async fn one(
    kind: &str,
    n: usize,
    seconds: f64,
    think_ms: u64,
    work: Background,
    pg_url: &str,
) -> anyhow::Result<Row> {
    let db = make_db(kind, pg_url).await?;
    let store = Store::connect(&db.url).await?;
    let app = App::new(store, AppConfig::new(db.dir.path()));
    let mut req = CreateProject::generated("bench", "point-maze-umaze", 20_000, 0);
    (req.initial_pairs, req.labels_per_pair, req.segment_len, req.gold_pairs, req.practice_pairs) =
        (3000, 3, 50, 0, 0);
    let (p, _) = app.create_project(req.clone(), None).await.map_err(|e| anyhow::anyhow!("{e}"))?;
    app.prepare_project(&PreparePayload { project_id: p.id, request: req }, &|_, _| {})
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    // The background run: DTR at the bench size on the true reward, long enough to outlast
    // the load; the server's worker claims it.
    let background = if matches!(work, Background::Dtr) {
        let req: LaunchRun = serde_json::from_value(
            serde_json::json!({"algo": "dtr", "reward": "ground-truth",
            "steps": 1_000_000, "eval_every": 0, "checkpoint_every": 1_000_000,
            "config": {"embed_dim": 128, "n_layer": 2, "n_head": 4, "n_inner": 512, "context_len": 10, "batch_size": 64}}),
        )?;
        Some(app.launch_run(p.id, &req, None).await.map_err(|e| anyhow::anyhow!("{e}"))?)
    } else {
        None
    };
    let mut creds = Vec::new();
    let err = |e: crate::app::AppError| anyhow::anyhow!("{e}");
    let (invite, _) = app
        .create_invite(p.id, "bench", Some(crate::app::accounts::MAX_INVITE_ACCOUNTS))
        .await
        .map_err(err)?;
    for i in 0..n {
        let u = app.join_invite(&invite, Some(&format!("w{i}"))).await.map_err(err)?.context("invite")?;
        let cookie = app.start_session(u.id, 3_600_000).await.map_err(err)?;
        let csrf = app.session_of_cookie(&cookie).await.map_err(err)?.context("session")?.csrf;
        creds.push((format!("preflab_session={cookie}"), csrf));
    }
    let (mut child, url) = spawn_serve(&db.url, db.dir.path())?;
    let progress = |job: i64| {
        let store = app.store().clone();
        async move { store.job(job).await.ok().and_then(|j| j.progress?["done"].as_u64()) }
    };
    let import_job = match work {
        Background::Import(lines) => Some(start_import(&app, p.id, &url, lines).await?),
        _ => None,
    };
    let imported_at_start = match import_job {
        Some(job) => progress(job).await,
        None => None,
    };
    let mut steps_at_start = None;
    if let Some(job) = background.as_ref().and_then(|r| r.job_id) {
        let t = Instant::now();
        while progress(job).await.unwrap_or(0) < 3 {
            if t.elapsed() > Duration::from_secs(300) {
                bail!("the background DTR run did not start training within 5 minutes");
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        steps_at_start = progress(job).await;
    }
    let http =
        reqwest::Client::builder().pool_max_idle_per_host(n).timeout(Duration::from_secs(30)).build()?;
    let warm = Duration::from_secs(1);
    let run = Duration::from_secs_f64(seconds);
    let t0 = Instant::now();
    let mut tasks = Vec::new();
    for (i, (cookie, csrf)) in creds.into_iter().enumerate() {
        let (http, url, pid) = (http.clone(), url.clone(), p.id);
        tasks.push(tokio::spawn(annotate(http, url, pid, cookie, csrf, i, think_ms, t0, warm + run, warm)));
    }
    let (mut next_ms, mut submit_ms, mut labels, mut errors) = (Vec::new(), Vec::new(), 0, 0);
    for t in tasks {
        let (a, b, c, d) = t.await?;
        next_ms.extend(a);
        submit_ms.extend(b);
        labels += c;
        errors += d;
    }
    let load_seconds = t0.elapsed().as_secs_f64();
    let mut train_steps_per_s = None;
    if let (Some(job), Some(s0)) = (background.as_ref().and_then(|r| r.job_id), steps_at_start) {
        let s1 = progress(job).await.unwrap_or(s0);
        train_steps_per_s = Some((s1 - s0) as f64 / load_seconds);
    }
    let mut import_labels_per_s = None;
    if let (Some(job), Some(l0)) = (import_job, imported_at_start) {
        let l1 = progress(job).await.unwrap_or(l0);
        if app.store().job(job).await?.finished_ms.is_some() && l1 > l0 {
            eprintln!("  (the import ended during the load: use more --import-lines for a full overlap)");
        }
        import_labels_per_s = Some((l1 - l0) as f64 / load_seconds);
    }
    let _ = child.kill();
    let _ = child.wait();
    let mut bare_ms = app.store().bare_label_inserts(n, run).await?;
    let bare = bare_ms.len() as f64 / seconds;
    let labels_per_s = labels as f64 / seconds;
    let row = Row {
        db: kind.to_string(),
        annotators: n,
        think_ms,
        background: match work {
            Background::Idle => "idle".into(),
            Background::Dtr => "training".into(),
            Background::Import(n) => format!("importing {n} labels"),
        },
        train_steps_per_s,
        import_labels_per_s,
        labels_per_s,
        next_p50_ms: pct(&mut next_ms, 0.5),
        next_p99_ms: pct(&mut next_ms, 0.99),
        submit_p50_ms: pct(&mut submit_ms, 0.5),
        submit_p99_ms: pct(&mut submit_ms, 0.99),
        bare_inserts_per_s: bare,
        bare_p50_ms: pct(&mut bare_ms, 0.5),
        bare_p99_ms: pct(&mut bare_ms, 0.99),
        ratio_vs_bare: labels_per_s / bare,
        errors,
    };
    app.store().pool().close().await;
    drop_db(db).await;
    Ok(row)
}

/// Posts a label file of `lines` labels (the project's pairs, repeated) through the API as the
/// project's owner and waits until the server's worker is writing it; returns the job.
async fn start_import(app: &App, project_id: i64, url: &str, lines: usize) -> anyhow::Result<i64> {
    let user = app.store().create_user("importer", crate::store::Role::Researcher, None).await?;
    app.store().set_member(project_id, user.id, Some(crate::store::MemberRole::Owner)).await?;
    let (token, _) = app.create_api_token(user.id, "bench").await.map_err(|e| anyhow::anyhow!("{e}"))?;
    let pairs = app.store().pairs(project_id).await?;
    let mut body = String::new();
    for (i, p) in pairs.iter().cycle().take(lines).enumerate() {
        let seg = |(start, len): (i64, i64)| crate::data::labels::Segment {
            start: start as usize,
            len: len as usize,
        };
        let l = crate::data::labels::Label::by_teacher(seg(p.a), seg(p.b), Some((i % 2) as f64), "bench");
        body.push_str(&serde_json::to_string(&l)?);
        body.push('\n');
    }
    let r = reqwest::Client::new()
        .post(format!("{url}/api/v1/projects/{project_id}/labels/import?name=bench.jsonl"))
        .bearer_auth(&token)
        .body(body)
        .send()
        .await?;
    if r.status() != reqwest::StatusCode::ACCEPTED {
        bail!("the import was refused: {} {}", r.status(), r.text().await?);
    }
    let job = r.json::<serde_json::Value>().await?["job"]["id"].as_i64().context("job id")?;
    let t = Instant::now();
    loop {
        let j = app.store().job(job).await?;
        if j.progress.as_ref().and_then(|p| p["done"].as_u64()).unwrap_or(0) > 0 {
            return Ok(job);
        }
        if j.finished_ms.is_some() {
            bail!("the import ended before the load: {:?}", j.error);
        }
        if t.elapsed() > Duration::from_secs(120) {
            bail!("the import did not start writing within 2 minutes");
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// What one simulated annotator measured: `next` and submit latencies (ms), labels stored and
/// requests that failed, between `warm` and `until` after `t0`.
pub(super) type Measured = (Vec<f64>, Vec<f64>, usize, usize);

/// One simulated annotator (`i`): asks for the next pair, thinks, submits, again, until
/// `until` after `t0`; what it measures after `warm`.
#[allow(clippy::too_many_arguments)]
pub(super) async fn annotate(
    http: reqwest::Client,
    url: String,
    pid: i64,
    cookie: String,
    csrf: String,
    i: usize,
    think_ms: u64,
    t0: Instant,
    until: Duration,
    warm: Duration,
) -> Measured {
    use rand::{Rng, SeedableRng};
    let (mut next_ms, mut submit_ms, mut labels, mut errors) = (Vec::new(), Vec::new(), 0usize, 0usize);
    let mut k = 0;
    // Annotators work independently: each starts at its own point of a think period
    // and thinks 0.5 to 1.5 times `think_ms` (the mean) per pair. (All starting at
    // once and thinking exactly as long made them arrive in waves of N requests.)
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(i as u64);
    let think = move |rng: &mut rand_chacha::ChaCha8Rng| {
        Duration::from_secs_f64(think_ms as f64 / 1e3 * rng.random_range(0.5..1.5))
    };
    if think_ms > 0 {
        tokio::time::sleep(Duration::from_secs_f64(think_ms as f64 / 1e3 * rng.random::<f64>())).await;
    }
    while t0.elapsed() < until {
        let measured = t0.elapsed() >= warm;
        let s = Instant::now();
        let r = http
            .post(format!("{url}/api/v1/projects/{pid}/next"))
            .header("cookie", &cookie)
            .header("x-csrf-token", &csrf)
            .send()
            .await;
        let v = match r {
            Ok(r) if r.status().is_success() => r.json::<serde_json::Value>().await.ok(),
            _ => None,
        };
        let Some(pair_id) = v.as_ref().and_then(|v| v["pair"]["pair_id"].as_i64()) else {
            errors += 1;
            continue;
        };
        if measured {
            next_ms.push(s.elapsed().as_secs_f64() * 1e3);
        }
        k += 1;
        if think_ms > 0 {
            tokio::time::sleep(think(&mut rng)).await;
        }
        let choice = ["left", "right", "equal"][(i + k) % 3];
        let body = serde_json::json!({"pair_id": pair_id, "choice": choice,
            "response_ms": 1000, "idempotency_key": format!("{i}-{k}")});
        let s = Instant::now();
        let r = http
            .post(format!("{url}/api/v1/labels"))
            .header("cookie", &cookie)
            .header("x-csrf-token", &csrf)
            .json(&body)
            .send()
            .await;
        match r {
            Ok(r) if r.status().is_success() => {
                if measured {
                    submit_ms.push(s.elapsed().as_secs_f64() * 1e3);
                    labels += 1;
                }
            }
            _ => errors += 1,
        }
    }
    (next_ms, submit_ms, labels, errors)
}
