//! `preflab bench crowd`: what annotators feel of researchers' views on a big project (issue
//! 37). A project holds `--labels` imported labels (100k by default) and a reward version
//! trained on them; a `preflab serve` child serves it on loopback. First `--annotators`
//! simulated annotators label with only the health check polling (the reference, measured in
//! the same run on the same server), then the same annotators while `--browsers` label-browser
//! loads (default page, deep pages, every filter, the model's) and `--stats` dashboard-number
//! calls run back to back, each from its own researcher. Printed: annotator `next` and submit
//! p50/p99, `/healthz` p99, each view's p50/p99 and loads per second, the loaded/idle ratio of
//! `next`'s p99, and the targets (`next` p99 under 100 ms, `/healthz` under 50 ms).

use super::serve::{annotate, drop_db, make_db, pct, spawn_serve};
use crate::app::jobs::PreparePayload;
use crate::app::projects::CreateProject;
use crate::app::{App, AppConfig};
use crate::cli::print_json;
use crate::store::{JobStatus, MemberRole, Role, Store};
use anyhow::{Context, bail};
use clap::Args as ClapArgs;
use std::time::{Duration, Instant};

/// `preflab bench crowd` arguments.
#[derive(Debug, ClapArgs)]
pub struct Args {
    /// Labels imported into the project before the load.
    #[arg(long, default_value_t = 100_000)]
    labels: usize,
    /// Simulated annotators.
    #[arg(long, default_value_t = 50)]
    annotators: usize,
    /// Label-browser loads running at once, back to back.
    #[arg(long, default_value_t = 8)]
    browsers: usize,
    /// Dashboard-number calls (`/stats`) running at once, back to back.
    #[arg(long, default_value_t = 6)]
    stats: usize,
    /// Seconds of each phase (after a 1 s warm-up).
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Each annotator's mean pause between a pair and its answer (0: as fast as the server
    /// allows).
    #[arg(long, default_value_t = 500)]
    think_ms: u64,
    /// Databases: sqlite, postgres.
    #[arg(long, value_delimiter = ',', default_value = "sqlite,postgres")]
    db: Vec<String>,
    /// Train no reward version (the model filters then match nothing).
    #[arg(long)]
    no_reward: bool,
    /// PostgreSQL server to create the bench databases on.
    #[arg(long, default_value = "postgres://postgres@127.0.0.1:5432/test")]
    pg_url: String,
    /// Keep the bench's database and data folder, and print where they are (to look into its
    /// queries afterwards).
    #[arg(long)]
    keep: bool,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// One phase's numbers.
#[derive(Debug, Clone, serde::Serialize)]
struct Row {
    db: String,
    phase: String,
    labels_in_project: usize,
    annotators: usize,
    labels_per_s: f64,
    next_p50_ms: f64,
    next_p99_ms: f64,
    submit_p99_ms: f64,
    healthz_p99_ms: f64,
    browser_loads_per_s: f64,
    browser_p50_ms: f64,
    browser_p99_ms: f64,
    stats_per_s: f64,
    stats_p50_ms: f64,
    stats_p99_ms: f64,
    refused_views: usize,
    errors: usize,
}

/// The label-browser queries the loads cycle through (`{a}`: the importer's id).
const BROWSE: &[&str] = &[
    "",
    "page=40",
    "page=1900",
    "agreement=split",
    "kind=query&agreement=unanimous",
    "annotator={a}",
    "annotator={a}&page=30",
    "model=disagrees",
    "model=uncertain",
];

/// Runs the bench.
pub fn run(a: Args) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let mut rows = Vec::new();
    for db in &a.db {
        let got = rt.block_on(one(db, &a))?;
        for r in &got {
            eprintln!(
                "{:<8} {:<8} {} labels, {} annotators: {:.0} labels/s, next p50 {:.1} p99 {:.1} ms, submit p99 {:.1} ms, \
                 healthz p99 {:.1} ms | browser {:.1}/s p50 {:.0} p99 {:.0} ms | stats {:.1}/s p50 {:.0} p99 {:.0} ms | \
                 refused {} errors {}",
                r.db,
                r.phase,
                r.labels_in_project,
                r.annotators,
                r.labels_per_s,
                r.next_p50_ms,
                r.next_p99_ms,
                r.submit_p99_ms,
                r.healthz_p99_ms,
                r.browser_loads_per_s,
                r.browser_p50_ms,
                r.browser_p99_ms,
                r.stats_per_s,
                r.stats_p50_ms,
                r.stats_p99_ms,
                r.refused_views,
                r.errors
            );
        }
        if let [idle, viewing] = got.as_slice() {
            eprintln!(
                "{:<8} next p99 viewing / idle: {:.2}x ({:.1} vs {:.1} ms); targets: next p99 < 100 ms: {}, healthz p99 < 50 ms: {}",
                db,
                viewing.next_p99_ms / idle.next_p99_ms,
                viewing.next_p99_ms,
                idle.next_p99_ms,
                if viewing.next_p99_ms < 100.0 { "met" } else { "MISSED" },
                if viewing.healthz_p99_ms < 50.0 { "met" } else { "MISSED" }
            );
        }
        rows.extend(got);
    }
    if a.json {
        print_json(&rows)?;
    }
    Ok(())
}

/// A view's latencies (ms), its refusals (429) and failures.
#[derive(Default)]
struct Views {
    ms: Vec<f64>,
    refused: usize,
    errors: usize,
}

async fn one(kind: &str, a: &Args) -> anyhow::Result<Vec<Row>> {
    let err = |e: crate::app::AppError| anyhow::anyhow!("{e}");
    let db = make_db(kind, &a.pg_url).await?;
    let store = Store::connect(&db.url).await?;
    let app = App::new(store, AppConfig::new(db.dir.path()));
    let mut req = CreateProject::generated("bench", "point-maze-umaze", 20_000, 0);
    (req.initial_pairs, req.labels_per_pair, req.segment_len, req.gold_pairs, req.practice_pairs) =
        (3000, 3, 50, 0, 0);
    // Versions on request only: an automatic one on 100k labels would train during the load.
    req.retrain_every = 0;
    let (p, _) = app.create_project(req.clone(), None).await.map_err(err)?;
    app.prepare_project(&PreparePayload { project_id: p.id, request: req }, &|_, _| {}).await.map_err(err)?;
    let p = app.store().project(p.id).await?;
    let ds = app.dataset(p.dataset_id.context("the project's dataset")?).await.map_err(err)?;
    let rewards = ds.rewards.clone().context("the generated dataset's rewards")?;
    // The labels: the oracle's answers (`labels teach`) on random segments of the dataset,
    // imported in two files: the reward version learns from the first (the one on all 100k
    // would take hours here) and scores its pairs; the second comes after it.
    let owner = app.store().create_user("importer", Role::Researcher, None).await?;
    app.store().set_member(p.id, owner.id, Some(MemberRole::Owner)).await?;
    let first = if a.no_reward { 0 } else { a.labels.min(REWARD_LABELS) };
    let mut imported = 0;
    let mut import = async |n: usize, seed: u64| -> anyhow::Result<()> {
        if n == 0 {
            return Ok(());
        }
        let t = Instant::now();
        let body = label_file(n, &ds, &rewards, 50, seed)?;
        let got = app.import_jsonl(p.id, owner.id, body.as_bytes()).await.map_err(err)?;
        imported += got;
        eprintln!("{kind}: imported {got} labels in {:.1} s", t.elapsed().as_secs_f64());
        Ok(())
    };
    import(first, 1).await?;
    let mut viewers = Vec::new();
    for i in 0..a.browsers + a.stats {
        let u = app.store().create_user(&format!("viewer{i}"), Role::Researcher, None).await?;
        app.store().set_member(p.id, u.id, Some(MemberRole::Viewer)).await?;
        viewers.push(app.create_api_token(u.id, "bench").await.map_err(err)?.0);
    }
    let mut creds = Vec::new();
    let (invite, _) = app
        .create_invite(p.id, "bench", Some(crate::app::accounts::MAX_INVITE_ACCOUNTS))
        .await
        .map_err(err)?;
    for i in 0..a.annotators {
        let u = app.join_invite(&invite, Some(&format!("w{i}"))).await.map_err(err)?.context("invite")?;
        let cookie = app.start_session(u.id, 3_600_000).await.map_err(err)?;
        let csrf = app.session_of_cookie(&cookie).await.map_err(err)?.context("session")?.csrf;
        creds.push((format!("preflab_session={cookie}"), csrf));
    }
    let (mut child, url) = spawn_serve(&db.url, db.dir.path())?;
    if !a.no_reward {
        // A reward version trained on the imported labels by the server's worker: the model
        // filters then read its stored scores.
        let t = Instant::now();
        let job = app.request_reward_version(p.id, true, "bench").await.map_err(err)?;
        loop {
            let j = app.store().job(job.id).await?;
            match j.status {
                JobStatus::Done => break,
                JobStatus::Failed | JobStatus::Cancelled => bail!("the reward version failed: {:?}", j.error),
                _ if t.elapsed() > Duration::from_secs(1800) => bail!("no reward version within 30 minutes"),
                _ => tokio::time::sleep(Duration::from_millis(500)).await,
            }
        }
        eprintln!("{kind}: reward version (trained and scored) in {:.1} s", t.elapsed().as_secs_f64());
    }
    import(a.labels - first, 2).await?;
    let http = reqwest::Client::builder()
        .pool_max_idle_per_host(a.annotators + viewers.len() + 1)
        .timeout(Duration::from_secs(60))
        .build()?;
    let mut out = Vec::new();
    for phase in ["idle", "viewing"] {
        let warm = Duration::from_secs(1);
        let until = warm + Duration::from_secs_f64(a.seconds);
        let t0 = Instant::now();
        let mut annotators = Vec::new();
        for (i, (cookie, csrf)) in creds.iter().cloned().enumerate() {
            annotators.push(tokio::spawn(annotate(
                http.clone(),
                url.clone(),
                p.id,
                cookie,
                csrf,
                i + out.len() * 1000,
                a.think_ms,
                t0,
                until,
                warm,
            )));
        }
        let health = {
            let (http, url) = (http.clone(), url.clone());
            tokio::spawn(async move {
                let mut v = Views::default();
                while t0.elapsed() < until {
                    let s = Instant::now();
                    match http.get(format!("{url}/healthz")).send().await {
                        Ok(r) if r.status().is_success() => {
                            if t0.elapsed() >= warm {
                                v.ms.push(s.elapsed().as_secs_f64() * 1e3)
                            }
                        }
                        _ => v.errors += 1,
                    }
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
                v
            })
        };
        let mut browsers = Vec::new();
        let mut stats = Vec::new();
        if phase == "viewing" {
            for (i, token) in viewers.iter().cloned().enumerate() {
                let (http, url, pid, importer) = (http.clone(), url.clone(), p.id, owner.id);
                let is_browser = i < a.browsers;
                let task = tokio::spawn(async move {
                    let mut v = Views::default();
                    let mut k = i;
                    while t0.elapsed() < until {
                        let path = if is_browser {
                            let q = BROWSE[k % BROWSE.len()].replace("{a}", &importer.to_string());
                            format!("{url}/api/v1/projects/{pid}/label-browser?{q}")
                        } else {
                            format!("{url}/api/v1/projects/{pid}/stats")
                        };
                        k += 1;
                        let s = Instant::now();
                        match http.get(path).bearer_auth(&token).send().await {
                            Ok(r) if r.status().is_success() => {
                                let _ = r.bytes().await;
                                if t0.elapsed() >= warm {
                                    v.ms.push(s.elapsed().as_secs_f64() * 1e3)
                                }
                            }
                            Ok(r) if r.status() == reqwest::StatusCode::TOO_MANY_REQUESTS => v.refused += 1,
                            _ => v.errors += 1,
                        }
                    }
                    v
                });
                if is_browser { browsers.push(task) } else { stats.push(task) }
            }
        }
        let (mut next_ms, mut submit_ms, mut labels, mut errors) = (Vec::new(), Vec::new(), 0, 0);
        for t in annotators {
            let (n, s, l, e) = t.await?;
            next_ms.extend(n);
            submit_ms.extend(s);
            labels += l;
            errors += e;
        }
        let collect = async |tasks: Vec<tokio::task::JoinHandle<Views>>| -> anyhow::Result<Views> {
            let mut all = Views::default();
            for t in tasks {
                let v = t.await?;
                all.ms.extend(v.ms);
                all.refused += v.refused;
                all.errors += v.errors;
            }
            Ok(all)
        };
        let mut h = collect(vec![health]).await?;
        let mut b = collect(browsers).await?;
        let mut s = collect(stats).await?;
        let secs = a.seconds;
        out.push(Row {
            db: kind.to_string(),
            phase: phase.to_string(),
            labels_in_project: imported,
            annotators: a.annotators,
            labels_per_s: labels as f64 / secs,
            next_p50_ms: pct(&mut next_ms, 0.5),
            next_p99_ms: pct(&mut next_ms, 0.99),
            submit_p99_ms: pct(&mut submit_ms, 0.99),
            healthz_p99_ms: pct(&mut h.ms, 0.99),
            browser_loads_per_s: b.ms.len() as f64 / secs,
            browser_p50_ms: pct(&mut b.ms, 0.5),
            browser_p99_ms: pct(&mut b.ms, 0.99),
            stats_per_s: s.ms.len() as f64 / secs,
            stats_p50_ms: pct(&mut s.ms, 0.5),
            stats_p99_ms: pct(&mut s.ms, 0.99),
            refused_views: b.refused + s.refused,
            errors: errors + h.errors + b.errors + s.errors,
        });
    }
    let _ = child.kill();
    let _ = child.wait();
    app.store().pool().close().await;
    if a.keep {
        eprintln!("{kind}: kept {} (data folder {})", db.url, db.dir.keep().display());
    } else {
        drop_db(db).await;
    }
    Ok(out)
}

/// Labels the reward version is trained on (the rest are imported after it).
const REWARD_LABELS: usize = 2000;

/// `n` oracle labels as `labels teach` writes them: segments of `len` rows inside episodes
/// of the dataset, drawn from a fixed generator (`seed`), y by which segment has the higher
/// true return.
fn label_file(
    n: usize,
    ds: &crate::data::Dataset,
    rewards: &[f32],
    len: usize,
    seed: u64,
) -> anyhow::Result<String> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    // A segment holds neither a timeout row nor the dataset's final row (neither has a
    // successor), so an episode offers its rows before those.
    let usable = |e: &crate::data::Episode| (e.len - e.timeout as usize).min(ds.len() - 1 - e.start);
    let episodes: Vec<(usize, usize)> =
        ds.episodes().iter().map(|e| (e.start, usable(e))).filter(|&(_, l)| l >= len).collect();
    if episodes.is_empty() {
        bail!("no episode of the dataset holds {len} rows");
    }
    let seg = |rng: &mut rand_chacha::ChaCha8Rng| {
        let (start, usable) = episodes[rng.random_range(0..episodes.len())];
        crate::data::labels::Segment { start: start + rng.random_range(0..=usable - len), len }
    };
    let ret = |s: &crate::data::labels::Segment| {
        rewards[s.start..s.start + s.len].iter().map(|&r| r as f64).sum::<f64>()
    };
    let mut out = String::with_capacity(n * 120);
    for _ in 0..n {
        let (a, b) = (seg(&mut rng), seg(&mut rng));
        let (ra, rb) = (ret(&a), ret(&b));
        let y = if (ra - rb).abs() < 1e-9 { 0.5 } else { (rb > ra) as u8 as f64 };
        let l = crate::data::labels::Label::by_teacher(a, b, Some(y), "bench");
        out.push_str(&serde_json::to_string(&l).expect("a label serializes"));
        out.push('\n');
    }
    Ok(out)
}
