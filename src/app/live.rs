//! Live progress for the pages: one feed per watched project. A poller reads what the jobs
//! leave behind (their progress in the database, every run's `metrics.jsonl`, new reward
//! versions) four times a second and broadcasts what changed to every open page, so 50 pages
//! cost the database what one does, and workers in other processes (`preflab worker`) show up
//! the same as the in-process one. Each event has an id `EPOCH.SEQ`; the last
//! [`RECENT`] are kept, so a page that reconnects with `Last-Event-ID` gets what it missed,
//! and one whose id is unknown (an older feed, a restart) gets a fresh snapshot instead.

use super::{App, AppResult};
use crate::learn::run::RunDir;
use crate::store::{Job, RewardVersionRow, RunRow};
use serde_json::{Value, json};
use std::collections::{HashMap, VecDeque};
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;
use std::sync::{Arc, Mutex, Weak};
use std::time::Duration;
use tokio::sync::broadcast;

/// How often the poller looks.
pub const POLL: Duration = Duration::from_millis(250);
/// Events kept for reconnecting pages.
pub const RECENT: usize = 4096;
/// The most metrics records one snapshot sends for a run (longer logs are thinned evenly;
/// evaluation records are always all sent).
pub const SNAPSHOT_RECORDS: usize = 5000;
/// The most new metrics bytes read per run per poll (a run that logs faster is read over
/// several polls).
const READ_CHUNK: u64 = 1 << 20;

/// One event as sent: `event:` name and `data:` JSON.
#[derive(Debug)]
pub struct LiveEvent {
    /// Sequence within the feed.
    pub seq: u64,
    /// The SSE event name: `job`, `run`, `metrics`, `reward_version`, `labels`.
    pub kind: &'static str,
    /// The JSON payload.
    pub data: String,
}

/// The live feed of one project.
pub struct Feed {
    /// The project.
    pub project_id: i64,
    /// When the feed started, ms: the first half of its event ids.
    pub epoch: i64,
    tx: broadcast::Sender<Arc<LiveEvent>>,
    recent: Mutex<VecDeque<Arc<LiveEvent>>>,
    seq: Mutex<u64>,
}

impl Feed {
    /// The SSE id of event `seq`.
    pub fn id_of(&self, seq: u64) -> String {
        format!("{}.{seq}", self.epoch)
    }

    /// The last sequence number sent.
    pub fn last_seq(&self) -> u64 {
        *self.seq.lock().expect("feed seq")
    }

    /// New events, from now on.
    pub fn subscribe(&self) -> broadcast::Receiver<Arc<LiveEvent>> {
        self.tx.subscribe()
    }

    /// The events after `last_event_id`, if that id is this feed's and still kept.
    pub fn since(&self, last_event_id: &str) -> Option<Vec<Arc<LiveEvent>>> {
        let (epoch, seq) = last_event_id.split_once('.')?;
        let (epoch, seq): (i64, u64) = (epoch.parse().ok()?, seq.parse().ok()?);
        if epoch != self.epoch || seq > self.last_seq() {
            return None;
        }
        let recent = self.recent.lock().expect("feed recent");
        match recent.front() {
            Some(first) if first.seq > seq + 1 => None,
            _ => Some(recent.iter().filter(|e| e.seq > seq).cloned().collect()),
        }
    }

    fn send(&self, kind: &'static str, data: Value) {
        let mut seq = self.seq.lock().expect("feed seq");
        *seq += 1;
        let e = Arc::new(LiveEvent { seq: *seq, kind, data: data.to_string() });
        let mut recent = self.recent.lock().expect("feed recent");
        if recent.len() == RECENT {
            recent.pop_front();
        }
        recent.push_back(e.clone());
        // No receiver is not an error: the poller stops soon after the last page leaves.
        let _ = self.tx.send(e);
    }
}

/// The feeds of the projects someone is watching.
#[derive(Default)]
pub struct Live {
    feeds: Mutex<HashMap<i64, Weak<Feed>>>,
}

/// What the poller remembers between looks.
#[derive(Default)]
struct Seen {
    jobs: HashMap<i64, String>,
    runs: HashMap<i64, String>,
    metrics: HashMap<i64, MetricsCursor>,
    versions: usize,
    labels: (i64, i64),
}

/// Where a run's metrics log was read up to.
#[derive(Default, Clone, Copy)]
struct MetricsCursor {
    offset: u64,
    lines: u64,
}

impl App {
    /// The feed of `project_id`, started if nobody watched it; the caller holds it as long as
    /// it streams.
    pub async fn watch(self: &Arc<Self>, project_id: i64) -> AppResult<Arc<Feed>> {
        self.store.project(project_id).await?;
        if let Some(f) = self.live.feeds.lock().expect("feeds").get(&project_id).and_then(Weak::upgrade) {
            return Ok(f);
        }
        // Start from what is there now: the snapshot each page gets covers it.
        let mut seen = Seen::default();
        self.look(project_id, &mut seen, None).await?;
        let mut feeds = self.live.feeds.lock().expect("feeds");
        if let Some(f) = feeds.get(&project_id).and_then(Weak::upgrade) {
            return Ok(f); // another page started it meanwhile
        }
        let (tx, _) = broadcast::channel(1024);
        let feed = Arc::new(Feed {
            project_id,
            epoch: crate::store::now_ms(),
            tx,
            recent: Mutex::new(VecDeque::new()),
            seq: Mutex::new(0),
        });
        feeds.insert(project_id, Arc::downgrade(&feed));
        let (app, weak) = (self.clone(), Arc::downgrade(&feed));
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(POLL);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                tick.tick().await;
                let Some(feed) = weak.upgrade() else { break };
                if let Err(e) = app.look(project_id, &mut seen, Some(&feed)).await {
                    tracing::warn!("live feed of project {project_id}: {e}");
                }
            }
        });
        Ok(feed)
    }

    /// One look: compares with `seen` and sends what changed to `feed` (none: only records).
    async fn look(&self, project_id: i64, seen: &mut Seen, feed: Option<&Feed>) -> AppResult<()> {
        let jobs = self.store.project_jobs(project_id, 50).await?;
        let status_of = statuses(&jobs);
        for job in jobs {
            let print = format!("{:?}{:?}{:?}", job.status, job.progress, job.error);
            if seen.jobs.get(&job.id) != Some(&print) {
                seen.jobs.insert(job.id, print);
                if let Some(f) = feed {
                    f.send("job", serde_json::to_value(&job).expect("jobs serialize"));
                }
            }
        }
        for run in self.store.runs(project_id).await? {
            // A run's job is among the project's 50 newest, or finished long ago: then it was
            // read once and cannot change.
            let status = match run.job_id {
                Some(id) => match status_of.get(&id) {
                    Some(s) => Some(s.clone()),
                    None if seen.runs.contains_key(&run.id) => None,
                    None => Some(format!("{:?}", self.store.job(id).await?.status)),
                },
                None => Some(String::new()),
            };
            if let Some(status) = status {
                let print = format!("{status}{:?}", run.summary_json);
                if seen.runs.get(&run.id) != Some(&print) {
                    seen.runs.insert(run.id, print);
                    if let Some(f) = feed {
                        f.send("run", run_brief(&run, &status));
                    }
                }
            }
            let Ok(path) = self.data_path(&run.path) else { continue };
            let cursor = seen.metrics.entry(run.id).or_default();
            let (records, reset) = read_new_metrics(&RunDir::new(path).metrics(), cursor);
            if let Some(f) = feed
                && (!records.is_empty() || reset)
            {
                f.send("metrics", json!({"run_id": run.id, "reset": reset, "records": records}));
            }
        }
        let versions = self.store.reward_versions(project_id).await?;
        if versions.len() != seen.versions {
            for v in versions.iter().skip(seen.versions.min(versions.len())) {
                if let Some(f) = feed {
                    f.send("reward_version", version_point(v));
                }
            }
            seen.versions = versions.len();
        }
        // Labels arrive without a job: the pages' counts follow this signal.
        let labels = self.store.label_signal(project_id).await?;
        if labels != seen.labels {
            seen.labels = labels;
            if let Some(f) = feed {
                f.send("labels", json!({"rows": labels.0, "last_ms": labels.1}));
            }
        }
        Ok(())
    }

    /// What a page needs to draw before the live events: the project's jobs, runs (each with
    /// its evaluation curve), reward versions, and all of `run`'s metrics (thinned to
    /// [`SNAPSHOT_RECORDS`]).
    pub async fn live_snapshot(&self, project_id: i64, run: Option<i64>) -> AppResult<Value> {
        let jobs: Vec<Job> = self.store.project_jobs(project_id, 50).await?;
        let status_of = statuses(&jobs);
        let mut runs = Vec::new();
        let mut metrics = Value::Null;
        for r in self.store.runs(project_id).await? {
            let status = match r.job_id {
                Some(id) if status_of.contains_key(&id) => status_of[&id].clone(),
                Some(id) => format!("{:?}", self.store.job(id).await?.status),
                None => String::new(),
            };
            let path = RunDir::new(self.data_path(&r.path)?).metrics();
            let want_all = run == Some(r.id);
            let records = tokio::task::spawn_blocking(move || read_all_metrics(&path, !want_all))
                .await
                .map_err(|e| super::AppError::Internal(e.to_string()))?;
            let mut brief = run_brief(&r, &status);
            if want_all {
                metrics = json!({"run_id": r.id, "records": thin(records.clone())});
            }
            brief["evals"] = records.into_iter().filter(|m| m["kind"] == "eval").collect();
            runs.push(brief);
        }
        let versions: Vec<Value> =
            self.store.reward_versions(project_id).await?.iter().map(version_point).collect();
        let relabels: Vec<Value> = self
            .store
            .relabels(project_id)
            .await?
            .iter()
            .map(|r| json!({"id": r.id, "reward_version_id": r.reward_version_id}))
            .collect();
        Ok(json!({"project_id": project_id, "jobs": jobs, "runs": runs, "reward_versions": versions,
            "relabels": relabels, "metrics": metrics}))
    }
}

/// Each job's status by id, as the run briefs show it.
fn statuses(jobs: &[Job]) -> HashMap<i64, String> {
    jobs.iter().map(|j| (j.id, format!("{:?}", j.status))).collect()
}

/// A run as the live pages show it.
fn run_brief(run: &RunRow, status: &str) -> Value {
    let summary: Option<Value> = run.summary_json.as_deref().and_then(|s| serde_json::from_str(s).ok());
    json!({"id": run.id, "name": run.name, "algo": run.algo, "relabel_id": run.relabel_id,
        "status": status.to_lowercase(), "summary": summary})
}

/// A reward version as a point of the label-value curve.
fn version_point(v: &RewardVersionRow) -> Value {
    json!({"id": v.id, "version": v.version, "labels": v.label_count, "pairs": v.pair_count,
        "heldout_accuracy": v.heldout_accuracy, "heldout_pairs": v.heldout_pairs,
        "train_accuracy": v.train_accuracy, "mode": v.mode,
        "created_ms": v.created_ms})
}

/// Parses complete lines, numbering them from `first_line` (a record gets `"line"`).
fn parse_lines(text: &str, first_line: u64) -> Vec<Value> {
    text.lines()
        .enumerate()
        .filter_map(|(i, l)| {
            let mut v: Value = serde_json::from_str(l).ok()?;
            v["line"] = (first_line + i as u64).into();
            Some(v)
        })
        .collect()
}

/// The records appended to `path` since `cursor` (complete lines only); `reset` when the
/// file shrank (a resumed run truncated it back to its checkpoint), and then from the start.
fn read_new_metrics(path: &Path, cursor: &mut MetricsCursor) -> (Vec<Value>, bool) {
    let Ok(mut f) = std::fs::File::open(path) else { return (Vec::new(), false) };
    let len = f.metadata().map_or(0, |m| m.len());
    let reset = len < cursor.offset;
    if reset {
        *cursor = MetricsCursor::default();
    }
    if len == cursor.offset || f.seek(SeekFrom::Start(cursor.offset)).is_err() {
        return (Vec::new(), reset);
    }
    let mut buf = Vec::new();
    if f.take(READ_CHUNK).read_to_end(&mut buf).is_err() {
        return (Vec::new(), reset);
    }
    let Some(end) = buf.iter().rposition(|&b| b == b'\n') else { return (Vec::new(), reset) };
    let text = String::from_utf8_lossy(&buf[..=end]);
    let records = parse_lines(&text, cursor.lines);
    cursor.offset += end as u64 + 1;
    cursor.lines += text.lines().count() as u64;
    (records, reset)
}

/// Every record of a run's metrics log (only evaluations when `evals_only`).
pub(super) fn read_all_metrics(path: &Path, evals_only: bool) -> Vec<Value> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let complete = match text.rfind('\n') {
        Some(end) => &text[..=end],
        None => "",
    };
    let all = parse_lines(complete, 0);
    if evals_only { all.into_iter().filter(|m| m["kind"] == "eval").collect() } else { all }
}

/// At most [`SNAPSHOT_RECORDS`] training records, evenly spaced, the last kept; every
/// evaluation record.
fn thin(records: Vec<Value>) -> Vec<Value> {
    let train = records.iter().filter(|m| m["kind"] != "eval").count();
    if train <= SNAPSHOT_RECORDS {
        return records;
    }
    let stride = train.div_ceil(SNAPSHOT_RECORDS);
    let mut i = 0;
    records
        .into_iter()
        .filter(|m| {
            if m["kind"] == "eval" {
                return true;
            }
            i += 1;
            (i - 1) % stride == 0 || i == train
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    #[test]
    fn new_metrics_are_read_once_numbered_and_a_truncated_log_starts_over() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("metrics.jsonl");
        let mut f = std::fs::File::create(&path).unwrap();
        writeln!(f, r#"{{"kind":"train","step":0}}"#).unwrap();
        write!(f, r#"{{"kind":"train","st"#).unwrap(); // half a line: not yet
        let mut c = MetricsCursor::default();
        let (r, reset) = read_new_metrics(&path, &mut c);
        assert_eq!((r.len(), reset), (1, false));
        assert_eq!(r[0]["line"], 0);
        writeln!(f, r#"ep":1}}"#).unwrap();
        writeln!(f, r#"{{"kind":"eval","step":1}}"#).unwrap();
        let (r, _) = read_new_metrics(&path, &mut c);
        assert_eq!(r.iter().map(|m| m["line"].as_u64().unwrap()).collect::<Vec<_>>(), [1, 2]);
        assert_eq!(r[0]["step"], 1);
        assert!(read_new_metrics(&path, &mut c).0.is_empty(), "nothing new, nothing sent");
        std::fs::write(&path, "{\"kind\":\"train\",\"step\":0}\n").unwrap();
        let (r, reset) = read_new_metrics(&path, &mut c);
        assert!(reset, "a resumed run's log shrank");
        assert_eq!(r.len(), 1);
    }

    #[test]
    fn thinning_keeps_every_evaluation_and_the_last_training_record() {
        let mut records: Vec<Value> = (0..12_000).map(|i| json!({"kind": "train", "step": i})).collect();
        records.push(json!({"kind": "eval", "step": 5}));
        let out = thin(records);
        assert!(out.len() <= SNAPSHOT_RECORDS + 1);
        assert_eq!(out.iter().filter(|m| m["kind"] == "eval").count(), 1);
        assert_eq!(out.iter().rev().find(|m| m["kind"] == "train").unwrap()["step"], 11_999);
    }

    #[test]
    fn a_reconnect_gets_what_it_missed_or_nothing_it_can_trust() {
        let (tx, _) = broadcast::channel(8);
        let feed =
            Feed { project_id: 1, epoch: 7, tx, recent: Mutex::new(VecDeque::new()), seq: Mutex::new(0) };
        for i in 0..3 {
            feed.send("job", json!({"i": i}));
        }
        let missed = feed.since("7.1").unwrap();
        assert_eq!(missed.iter().map(|e| e.seq).collect::<Vec<_>>(), [2, 3]);
        assert!(feed.since("7.3").unwrap().is_empty());
        assert!(feed.since("6.1").is_none(), "another feed's id");
        assert!(feed.since("7.9").is_none(), "an id from the future");
        assert!(feed.since("garbage").is_none());
        for i in 0..RECENT {
            feed.send("job", json!({"i": i}));
        }
        assert!(feed.since("7.1").is_none(), "fell out of the buffer: snapshot instead");
    }
}
