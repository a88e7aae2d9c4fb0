//! The store and the crowd distribution on both databases: durability settings in force,
//! k respected and no annotator twice under 60 concurrent clients with retried submits,
//! late labels kept, undo audited, jobs reclaimed after a worker dies, one queued retraining
//! per project, cancel and hand-back, reward versions numbered once per job.

mod common;

use common::app::{TestDb, annotator, app_with_project};
use preflab::app::work::SubmitRequest;
use preflab::store::{
    Choice, JobStatus, NewRewardVersion, PairKind, Store, StoreError, Submit, SubmitOutcome,
};
use sqlx::Row;
use std::collections::{HashMap, HashSet};

#[tokio::test]
async fn durability_settings_are_in_force() {
    for db in TestDb::both().await {
        let store = Store::connect(&db.url).await.unwrap();
        let got: HashMap<String, String> = store.durability().await.unwrap().into_iter().collect();
        if db.kind == "sqlite" {
            assert_eq!(got["journal_mode"].to_lowercase(), "wal", "{got:?}");
            // 2 = FULL: the WAL is fsynced at every commit, so an acknowledged label survives
            // a power loss.
            assert_eq!(got["synchronous"], "2", "{got:?}");
        } else {
            assert_eq!(got["synchronous_commit"], "on", "{got:?}");
            assert_eq!(got["fsync"], "on", "{got:?}");
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn sixty_concurrent_annotators_never_exceed_k_nor_label_twice() {
    for db in TestDb::both().await {
        let (pairs, k, clients) = (30usize, 3i64, 60usize);
        let (app, pid) = app_with_project(&db, pairs, k, |_| {}).await;
        let mut users = Vec::new();
        for i in 0..clients {
            users.push(annotator(&app, pid, &format!("w{i}")).await);
        }
        let mut tasks = Vec::new();
        for (i, u) in users.into_iter().enumerate() {
            let app = app.clone();
            tasks.push(tokio::spawn(async move {
                let mut acked = Vec::new();
                loop {
                    let next = app.next_pair(&u, pid, &[]).await.expect("next");
                    let Some(p) = next.pair else { break };
                    let req = SubmitRequest {
                        pair_id: p.pair_id,
                        choice: [Choice::Left, Choice::Right, Choice::Equal][(i + p.pair_id as usize) % 3],
                        skip_reason: None,
                        response_ms: 900,
                        idempotency_key: format!("{}-{}", u.id, p.pair_id),
                    };
                    // The same submit three times at once: a client retrying over a flaky link.
                    let (a, b, c) =
                        tokio::join!(app.submit(&u, &req), app.submit(&u, &req), app.submit(&u, &req));
                    let outs = [a.expect("submit"), b.expect("submit"), c.expect("submit")];
                    assert!(outs.iter().all(|o| o.label_id == outs[0].label_id));
                    assert_eq!(outs.iter().filter(|o| !o.replayed).count(), 1, "one of the three stored it");
                    acked.push((u.id, p.pair_id, outs[0].label_id));
                }
                acked
            }));
        }
        let mut acked = Vec::new();
        for t in tasks {
            acked.extend(t.await.unwrap());
        }
        let labels = app.store().labels(pid).await.unwrap();
        assert_eq!(labels.len(), pairs * k as usize, "{}: every slot filled once", db.kind);
        assert_eq!(acked.len(), labels.len());
        let mut per_pair: HashMap<i64, usize> = HashMap::new();
        let mut seen = HashSet::new();
        for l in &labels {
            *per_pair.entry(l.pair_id).or_default() += 1;
            assert!(
                seen.insert((l.annotator_id, l.pair_id)),
                "annotator {} twice on pair {}",
                l.annotator_id,
                l.pair_id
            );
            assert!(!l.late);
        }
        assert!(per_pair.values().all(|&n| n == k as usize), "{}: {per_pair:?}", db.kind);
        let ids: HashSet<i64> = acked.iter().map(|a| a.2).collect();
        assert_eq!(ids, labels.iter().map(|l| l.id).collect::<HashSet<_>>());
        // The constraints themselves: a second label of the same annotator and pair is refused
        // by the database, not only by the code path above.
        let l = &labels[0];
        let dup = sqlx::query(
            "INSERT INTO labels (project_id, pair_id, annotator_id, y, shown, response_ms, idempotency_key, late, created_ms) \
             VALUES ($1, $2, $3, 0.0, 'a_left', 1, 'other-key', 0, 0)",
        )
        .bind(pid)
        .bind(l.pair_id)
        .bind(l.annotator_id)
        .execute(app.store().pool())
        .await;
        assert!(dup.is_err(), "{}: UNIQUE (pair_id, annotator_id) holds", db.kind);
        let over = sqlx::query(
            "INSERT INTO leases (pair_id, project_id, annotator_id, slot, state, shown, leased_ms, expires_ms) \
             VALUES ($1, $2, $3, 0, 'leased', 'a_left', 0, 0)",
        )
        .bind(l.pair_id)
        .bind(pid)
        .bind(l.annotator_id + 1000)
        .execute(app.store().pool())
        .await;
        assert!(over.is_err(), "{}: UNIQUE (pair_id, slot) holds", db.kind);
    }
}

#[tokio::test]
async fn a_late_label_is_kept_and_marked_even_when_its_slot_was_taken() {
    for db in TestDb::both().await {
        let (app, pid) = app_with_project(&db, 1, 1, |_| {}).await;
        // Leases of 1 ms: expired as soon as they are handed out.
        sqlx::query("UPDATE projects SET lease_ms = 1 WHERE id = $1")
            .bind(pid)
            .execute(app.store().pool())
            .await
            .unwrap();
        let (u1, u2) = (annotator(&app, pid, "a").await, annotator(&app, pid, "b").await);
        let p1 = app.next_pair(&u1, pid, &[]).await.unwrap().pair.expect("u1 gets the pair");
        tokio::time::sleep(std::time::Duration::from_millis(5)).await;
        let p2 = app.next_pair(&u2, pid, &[]).await.unwrap().pair.expect("the expired slot goes to u2");
        assert_eq!(p1.pair_id, p2.pair_id);
        let submit = |pair_id, key: &str| SubmitRequest {
            pair_id,
            choice: Choice::Right,
            skip_reason: None,
            response_ms: 10,
            idempotency_key: key.into(),
        };
        let late = app.submit(&u1, &submit(p1.pair_id, "k1")).await.unwrap();
        assert!(late.late, "{}", db.kind);
        let l2 = app.submit(&u2, &submit(p2.pair_id, "k2")).await.unwrap();
        assert!(l2.late, "u2's 1 ms lease ran out too");
        assert_eq!(app.store().labels(pid).await.unwrap().len(), 2, "human work is never thrown away");
        // A label for a pair never shown is refused with a message that says so.
        let u3 = annotator(&app, pid, "c").await;
        let err = app.submit(&u3, &submit(p1.pair_id, "k3")).await.unwrap_err();
        assert!(err.to_string().contains("was not shown to you"), "{err}");
    }
}

#[tokio::test]
async fn undo_moves_the_label_to_the_audit_log_and_reopens_the_pair() {
    for db in TestDb::both().await {
        let (app, pid) = app_with_project(&db, 3, 1, |_| {}).await;
        let u = annotator(&app, pid, "a").await;
        let other = annotator(&app, pid, "b").await;
        let p = app.next_pair(&u, pid, &[]).await.unwrap().pair.unwrap();
        let req = SubmitRequest {
            pair_id: p.pair_id,
            choice: Choice::Left,
            skip_reason: None,
            response_ms: 5,
            idempotency_key: "x".into(),
        };
        let s = app.submit(&u, &req).await.unwrap();
        assert!(app.undo(&other, s.label_id).await.is_err(), "not someone else's label");
        let again = app.undo(&u, s.label_id).await.unwrap();
        assert_eq!(again.pair_id, p.pair_id);
        assert!(app.store().labels(pid).await.unwrap().is_empty());
        let audit = sqlx::query("SELECT action, before_json FROM label_audit WHERE label_id = $1")
            .bind(s.label_id)
            .fetch_one(app.store().pool())
            .await
            .unwrap();
        assert_eq!(audit.get::<String, _>("action"), "undo");
        assert!(audit.get::<String, _>("before_json").contains(&format!("\"pair_id\":{}", p.pair_id)));
        let req2 = SubmitRequest { idempotency_key: "y".into(), choice: Choice::Right, ..req.clone() };
        let s2 = app.submit(&u, &req2).await.unwrap();
        assert!(!s2.replayed);
        // Past the window: refused, label kept.
        sqlx::query("UPDATE labels SET created_ms = created_ms - 3600000 WHERE id = $1")
            .bind(s2.label_id)
            .execute(app.store().pool())
            .await
            .unwrap();
        let err = app.undo(&u, s2.label_id).await.unwrap_err();
        assert!(err.to_string().contains("can no longer be undone"), "{err}");
        assert_eq!(app.store().labels(pid).await.unwrap().len(), 1);
    }
}

#[tokio::test]
async fn practice_gold_and_repeats_reach_each_annotator() {
    for db in TestDb::both().await {
        let (app, pid) = app_with_project(&db, 20, 2, |r| {
            r.practice_pairs = 2;
            r.gold_pairs = 4;
            r.gold_share = 0.3;
            r.repeat_share = 0.3;
        })
        .await;
        let pairs = app.store().pairs(pid).await.unwrap();
        let count = |k: PairKind| pairs.iter().filter(|p| p.kind == k).count();
        assert_eq!((count(PairKind::Practice), count(PairKind::Gold)), (2, 4));
        assert_eq!(count(PairKind::Repeat), 6, "ceil(20 * 0.3)");
        let u = annotator(&app, pid, "a").await;
        let mut kinds = Vec::new();
        while let Some(p) = app.next_pair(&u, pid, &[]).await.unwrap().pair {
            let pair = app.store().pair(p.pair_id).await.unwrap();
            kinds.push(pair.kind);
            let req = SubmitRequest {
                pair_id: p.pair_id,
                choice: Choice::Left,
                skip_reason: None,
                response_ms: 5,
                idempotency_key: format!("k{}", p.pair_id),
            };
            let s = app.submit(&u, &req).await.unwrap();
            assert_eq!(s.feedback.is_some(), pair.kind == PairKind::Practice);
        }
        assert_eq!(&kinds[..2], &[PairKind::Practice, PairKind::Practice], "practice first: {kinds:?}");
        assert_eq!(kinds.iter().filter(|k| **k == PairKind::Gold).count(), 4);
        assert_eq!(kinds.iter().filter(|k| **k == PairKind::Query).count(), 20);
        assert_eq!(
            kinds.iter().filter(|k| **k == PairKind::Repeat).count(),
            6,
            "every repeat after its original"
        );
        let stats = app.stats(pid).await.unwrap();
        let me = &stats.annotators[0];
        assert_eq!(me.gold.0, 4);
        assert_eq!(me.repeats.0, 6);
        // Always "left": consistent on a swapped repeat exactly when the two orders differ.
        assert!(me.left_share == Some(1.0));
    }
}

#[tokio::test]
async fn a_job_whose_worker_died_is_claimed_again_then_failed_after_its_attempts() {
    for db in TestDb::both().await {
        let store = Store::connect(&db.url).await.unwrap();
        let job = store.enqueue_job("noop", None, &serde_json::json!({"x": 1}), 2).await.unwrap();
        let c1 = store.claim_job("w1", 1).await.unwrap().expect("claimed");
        assert_eq!((c1.id, c1.attempts), (job.id, 1));
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
        // w1 "crashed": its 1 ms lease ran out, so the job is claimed again.
        let c2 = store.claim_job("w2", 1).await.unwrap().expect("reclaimed");
        assert_eq!((c2.id, c2.attempts), (job.id, 2));
        assert!(store.heartbeat_job(job.id, "w1", 1000, &serde_json::json!({})).await.is_err(), "w1 lost it");
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
        assert!(store.claim_job("w3", 1000).await.unwrap().is_none(), "no attempts left");
        let j = store.job(job.id).await.unwrap();
        assert_eq!(j.status, JobStatus::Failed, "{}", db.kind);
        assert!(j.error.unwrap().contains("too many times"));
    }
}

#[tokio::test]
async fn a_retried_key_for_another_pair_is_a_conflict_not_a_silent_drop() {
    for db in TestDb::both().await {
        let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
        let u = annotator(&app, pid, "a").await;
        let a = app.next_pair(&u, pid, &[]).await.unwrap().pair.unwrap();
        let b = app.next_pair(&u, pid, &[a.pair_id]).await.unwrap().pair.unwrap();
        assert_ne!(a.pair_id, b.pair_id, "prefetch gets another pair");
        let s = Submit {
            pair_id: a.pair_id,
            annotator_id: u.id,
            choice: Choice::Left,
            skip_reason: None,
            response_ms: 1,
            idempotency_key: "same".into(),
        };
        assert!(matches!(app.store().submit_label(&s).await.unwrap(), SubmitOutcome::Stored(_)));
        let err = app.store().submit_label(&Submit { pair_id: b.pair_id, ..s.clone() }).await.unwrap_err();
        assert!(err.to_string().contains("was used for pair"), "{err}");
        let skip =
            Submit { pair_id: b.pair_id, choice: Choice::Skip, idempotency_key: "s".into(), ..s.clone() };
        assert!(app.store().submit_label(&skip).await.unwrap_err().to_string().contains("needs a reason"));
    }
}

#[tokio::test]
async fn one_queued_retrain_per_project_cancel_and_hand_back() {
    for db in TestDb::both().await {
        let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
        let store = &app.store();
        // The prepare job of the project is done already (prepared in-process); clear it.
        while let Some(j) = store.claim_job("prep", 60_000).await.unwrap() {
            store.finish_job(j.id, JobStatus::Done, None, None).await.unwrap();
        }
        let payload = serde_json::json!({"kind": "train_reward", "project_id": pid});
        let first = store.enqueue_job("train_reward", Some(pid), &payload, 3).await.unwrap();
        let again = store.enqueue_job("train_reward", Some(pid), &payload, 3).await.unwrap_err();
        assert!(matches!(again, StoreError::Conflict(_)), "{}: {again}", db.kind);
        assert!(store.has_pending_job_except(pid, "train_reward", None).await.unwrap());
        // Claimed, it no longer blocks the next one.
        let claimed = store.claim_job("w1", 60_000).await.unwrap().expect("claimed");
        assert_eq!(claimed.id, first.id);
        let second = store.enqueue_job("train_reward", Some(pid), &payload, 3).await.unwrap();
        // A queued job is cancelled at once; a running one is flagged and its heartbeat says so.
        assert_eq!(store.request_cancel(second.id).await.unwrap().status, JobStatus::Cancelled);
        assert!(!store.heartbeat_job(first.id, "w1", 60_000, &serde_json::json!({})).await.unwrap());
        assert!(store.request_cancel(first.id).await.unwrap().cancel_requested);
        assert!(store.heartbeat_job(first.id, "w1", 60_000, &serde_json::json!({})).await.unwrap());
        // A job handed back on shutdown is queued again with its claim not counted.
        let other = store.enqueue_job("relabel", Some(pid), &serde_json::json!({}), 3).await.unwrap();
        let c = store.claim_job("w2", 60_000).await.unwrap().expect("claimed");
        assert_eq!((c.id, c.attempts), (other.id, 1));
        store.release_job(other.id, "w2").await.unwrap();
        let back = store.job(other.id).await.unwrap();
        assert_eq!((back.status, back.attempts), (JobStatus::Queued, 0), "{}", db.kind);
        store.finish_job(first.id, JobStatus::Cancelled, None, Some("cancelled")).await.unwrap();
        assert_eq!(
            store.request_cancel(first.id).await.unwrap().status,
            JobStatus::Cancelled,
            "stays cancelled"
        );
        store.finish_job(other.id, JobStatus::Done, None, None).await.unwrap();
        assert!(matches!(store.request_cancel(other.id).await, Err(StoreError::Conflict(_))));
    }
}

#[tokio::test]
async fn reward_versions_number_per_project_and_a_rerun_job_finds_its_row() {
    for db in TestDb::both().await {
        let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
        let v = |job_id: i64| NewRewardVersion {
            project_id: pid,
            job_id,
            parent_id: None,
            mode: "scratch".into(),
            path: format!("projects/{pid}/rewards/job-{job_id}/model"),
            label_count: 10,
            pair_count: 5,
            labels_sha256: "ab".into(),
            aggregation: "mean".into(),
            heldout_accuracy: Some(0.75),
            heldout_pairs: 1,
            train_accuracy: 1.0,
            seconds: 0.5,
        };
        let a = app.store().add_reward_version(&v(101)).await.unwrap();
        let b = app.store().add_reward_version(&v(102)).await.unwrap();
        assert_eq!((a.version, b.version), (1, 2), "{}", db.kind);
        let again = app.store().add_reward_version(&v(102)).await.unwrap();
        assert_eq!(again.id, b.id, "the same job records its version once");
        assert_eq!(app.store().latest_reward_version(pid).await.unwrap().unwrap().id, b.id);
        assert_eq!(app.store().reward_version(a.id).await.unwrap().heldout_accuracy, Some(0.75));
        let r1 = app.store().add_relabel(pid, b.id, 201, "ensemble", "x.hdf5", 100, Some(0.5)).await.unwrap();
        let r2 = app.store().add_relabel(pid, b.id, 201, "ensemble", "x.hdf5", 100, Some(0.5)).await.unwrap();
        assert_eq!(r1.id, r2.id);
        assert_eq!(app.store().relabels(pid).await.unwrap().len(), 1);
    }
}

#[tokio::test]
async fn an_import_counts_only_once_done_restarts_clean_and_a_cancelled_one_frees_its_file() {
    use preflab::store::{ImportedLabel, NewLabelImport};
    for db in TestDb::both().await {
        let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
        let store = &app.store();
        let rita = store.create_user("rita", preflab::store::Role::Researcher, None).await.unwrap();
        let new = NewLabelImport {
            project_id: pid,
            actor_id: rita.id,
            sha256: "ab".repeat(32),
            file_name: "f.jsonl".into(),
            path: "uploads/u1/f.jsonl".into(),
            bytes: 10,
            label_as: None,
        };
        let import = store.create_label_import(&new).await.unwrap();
        let batch: Vec<ImportedLabel> = (0..10)
            .map(|i| ImportedLabel {
                a: (i, 5),
                b: (i + 20, 5),
                y: Some(0.0),
                skip: None,
                source: "x".into(),
            })
            .collect();
        store.start_label_import(import.id, 20).await.unwrap();
        store.write_label_import_batch(&import, 0, &batch).await.unwrap();
        assert_eq!(store.labels(pid).await.unwrap().len(), 0, "{}: a running import does not count", db.kind);
        assert_eq!(store.crowd_label_count(pid).await.unwrap(), 0);
        assert_eq!(store.pairs(pid).await.unwrap().len(), 14);
        // The process died here; the job's next attempt starts the import over.
        store.start_label_import(import.id, 20).await.unwrap();
        assert_eq!(
            store.pairs(pid).await.unwrap().len(),
            4,
            "{}: the first attempt's rows are gone",
            db.kind
        );
        store.write_label_import_batch(&import, 0, &batch).await.unwrap();
        store.write_label_import_batch(&import, 10, &batch).await.unwrap();
        store.finish_label_import(import.id, None).await.unwrap();
        assert_eq!(store.labels(pid).await.unwrap().len(), 20, "{}", db.kind);
        assert_eq!(store.label_import(import.id).await.unwrap().imported, 20);
        let again = store.create_label_import(&new).await.unwrap_err();
        assert!(again.to_string().contains("20 labels"), "{again}");

        // An import whose job was cancelled while queued no longer holds its file's hash.
        let other = NewLabelImport { sha256: "cd".repeat(32), ..new.clone() };
        let queued = store.create_label_import(&other).await.unwrap();
        let job = store.enqueue_job("import_labels", Some(pid), &serde_json::json!({}), 3).await.unwrap();
        store.set_label_import_job(queued.id, job.id).await.unwrap();
        assert!(store.create_label_import(&other).await.is_err(), "queued: refused");
        store.request_cancel(job.id).await.unwrap();
        let retry = store.create_label_import(&other).await.unwrap();
        assert_ne!(retry.id, queued.id);
        let old = store.label_import(queued.id).await.unwrap();
        assert_eq!(old.state, "failed", "{}", db.kind);
        // A failed import's rows are deleted.
        store.start_label_import(retry.id, 10).await.unwrap();
        store.write_label_import_batch(&retry, 0, &batch).await.unwrap();
        store.finish_label_import(retry.id, Some("line 3: bad")).await.unwrap();
        assert_eq!(store.pairs(pid).await.unwrap().len(), 24, "{}", db.kind);
        assert_eq!(store.labels(pid).await.unwrap().len(), 20);
    }
}

/// Issue 23: cleaning up a failed 20k-pair import held SQLite's one writer for seconds per
/// batch (each deleted pair read the whole table to check `repeat_of`); annotators waited
/// behind it. Now the cleanup is batched over indexed keys and submits go on meanwhile.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cleaning_up_a_failed_import_does_not_hold_annotators_up() {
    use preflab::store::{ImportedLabel, NewLabelImport};
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 300, 1, |_| {}).await;
    let store = app.store().clone();
    let rita = store.create_user("rita", preflab::store::Role::Researcher, None).await.unwrap();
    let new = NewLabelImport {
        project_id: pid,
        actor_id: rita.id,
        sha256: "ef".repeat(32),
        file_name: "big.jsonl".into(),
        path: "uploads/u1/big.jsonl".into(),
        bytes: 10,
        label_as: None,
    };
    let import = store.create_label_import(&new).await.unwrap();
    const N: i64 = 20_000;
    store.start_label_import(import.id, N).await.unwrap();
    for b in 0..N / 1000 {
        let batch: Vec<ImportedLabel> = (0..1000)
            .map(|i| {
                let k = b * 1000 + i;
                ImportedLabel {
                    a: (k % 2990, 5),
                    b: (2000 + k / 2990, 5),
                    y: Some(1.0),
                    skip: None,
                    source: "x".into(),
                }
            })
            .collect();
        store.write_label_import_batch(&import, (b * 1000) as usize, &batch).await.unwrap();
    }
    assert_eq!(store.pairs(pid).await.unwrap().len(), 300 + N as usize);
    let cleanup = {
        let store = store.clone();
        tokio::spawn(async move {
            let t0 = std::time::Instant::now();
            store.finish_label_import(import.id, Some("cancelled")).await.unwrap();
            t0.elapsed()
        })
    };
    // An annotator labels while the cleanup runs; every answer comes quickly.
    let w = annotator(&app, pid, "w").await;
    let (mut worst, mut n) = (std::time::Duration::ZERO, 0);
    while !cleanup.is_finished() && n < 300 {
        let t0 = std::time::Instant::now();
        let Some(p) = app.next_pair(&w, pid, &[]).await.unwrap().pair else { break };
        let req = SubmitRequest {
            pair_id: p.pair_id,
            choice: preflab::store::Choice::Left,
            skip_reason: None,
            response_ms: 900,
            idempotency_key: format!("k{n}"),
        };
        app.submit(&w, &req).await.unwrap();
        worst = worst.max(t0.elapsed());
        n += 1;
    }
    let took = cleanup.await.unwrap();
    assert_eq!(store.pairs(pid).await.unwrap().len(), 300, "the import's pairs are gone");
    assert!(n > 0, "no label went in while the cleanup ran");
    eprintln!("cleanup of {N} imported pairs: {took:?}; {n} labels meanwhile, slowest next+submit {worst:?}");
    assert!(worst < std::time::Duration::from_secs(1), "an annotator waited {worst:?} behind the cleanup");
    assert!(took < std::time::Duration::from_secs(60), "the cleanup took {took:?}");
}

/// The tallies as the labels say they should be: every label row (counted or not) recounted
/// with plain GROUP BYs, against what the triggers kept.
async fn assert_tallies_match(store: &Store, pid: i64, kind: &str) {
    type Pair = (i64, i64, i64, i64, i64);
    let kept: Vec<Pair> = sqlx::query_as(
        "SELECT pair_id, n_a, n_b, n_eq, n_skip FROM pair_tallies WHERE project_id = $1 ORDER BY pair_id",
    )
    .bind(pid)
    .fetch_all(store.pool())
    .await
    .unwrap();
    let counted: Vec<Pair> = sqlx::query_as(
        "SELECT pair_id, SUM(CASE WHEN y < 0.5 THEN 1 ELSE 0 END), SUM(CASE WHEN y > 0.5 THEN 1 ELSE 0 END), \
         SUM(CASE WHEN y = 0.5 THEN 1 ELSE 0 END), SUM(CASE WHEN y IS NULL THEN 1 ELSE 0 END) \
         FROM labels WHERE project_id = $1 GROUP BY pair_id ORDER BY pair_id",
    )
    .bind(pid)
    .fetch_all(store.pool())
    .await
    .unwrap();
    assert_eq!(kept, counted, "{kind}: pair tallies");
    type Who = (i64, String, i64, i64, i64, i64, i64, i64);
    let kept: Vec<Who> = sqlx::query_as(
        "SELECT annotator_id, kind, import_key, labels, skips, late, decided, left_picks FROM annotator_tallies \
         WHERE project_id = $1 ORDER BY annotator_id, kind, import_key",
    )
    .bind(pid)
    .fetch_all(store.pool())
    .await
    .unwrap();
    let counted: Vec<Who> = sqlx::query_as(
        "SELECT l.annotator_id, p.kind, COALESCE(p.import_id, 0), COUNT(*), SUM(CASE WHEN l.y IS NULL THEN 1 ELSE 0 END), \
         CAST(SUM(l.late) AS BIGINT), SUM(CASE WHEN l.y = 0 OR l.y = 1 THEN 1 ELSE 0 END), \
         SUM(CASE WHEN (l.y = 0 AND l.shown = 'a_left') OR (l.y = 1 AND l.shown = 'b_left') THEN 1 ELSE 0 END) \
         FROM labels l JOIN pairs p ON p.id = l.pair_id WHERE l.project_id = $1 \
         GROUP BY l.annotator_id, p.kind, p.import_id ORDER BY l.annotator_id, p.kind, COALESCE(p.import_id, 0)",
    )
    .bind(pid)
    .fetch_all(store.pool())
    .await
    .unwrap();
    assert_eq!(kept, counted, "{kind}: annotator tallies");
    type Votes = (String, i64, i64, i64, i64, i64, i64, i64, i64, i64, i64, i64);
    let kept: Vec<Votes> = sqlx::query_as(
        // Summed over PostgreSQL's shards, as every reader sums them.
        "SELECT kind || ':' || CAST(import_key AS TEXT), m, CAST(SUM(items) AS BIGINT), CAST(SUM(unanimous) AS BIGINT), \
         CAST(SUM(sa) AS BIGINT), CAST(SUM(sb) AS BIGINT), CAST(SUM(se) AS BIGINT), CAST(SUM(saa) AS BIGINT), \
         CAST(SUM(sbb) AS BIGINT), CAST(SUM(see) AS BIGINT), CAST(SUM(sab) AS BIGINT), CAST(SUM(sbe) AS BIGINT) \
         FROM vote_tallies WHERE project_id = $1 GROUP BY kind, import_key, m HAVING SUM(items) > 0 \
         ORDER BY kind, import_key, m",
    )
    .bind(pid)
    .fetch_all(store.pool())
    .await
    .unwrap();
    let counted: Vec<Votes> = sqlx::query_as(
        "SELECT kind || ':' || CAST(ik AS TEXT), a + b + e, COUNT(*), \
         SUM(CASE WHEN a + b + e >= 2 AND (a = a + b + e OR b = a + b + e OR e = a + b + e) THEN 1 ELSE 0 END), \
         CAST(SUM(a) AS BIGINT), CAST(SUM(b) AS BIGINT), CAST(SUM(e) AS BIGINT), CAST(SUM(a * a) AS BIGINT), \
         CAST(SUM(b * b) AS BIGINT), CAST(SUM(e * e) AS BIGINT), CAST(SUM(a * b) AS BIGINT), CAST(SUM(b * e) AS BIGINT) \
         FROM (SELECT p.kind AS kind, COALESCE(p.import_id, 0) AS ik, SUM(CASE WHEN l.y < 0.5 THEN 1 ELSE 0 END) AS a, \
               SUM(CASE WHEN l.y > 0.5 THEN 1 ELSE 0 END) AS b, SUM(CASE WHEN l.y = 0.5 THEN 1 ELSE 0 END) AS e \
               FROM labels l JOIN pairs p ON p.id = l.pair_id WHERE l.project_id = $1 \
               GROUP BY l.pair_id, p.kind, p.import_id) per_pair \
         GROUP BY kind, ik, a + b + e ORDER BY kind, ik, a + b + e",
    )
    .bind(pid)
    .fetch_all(store.pool())
    .await
    .unwrap();
    assert_eq!(kept, counted, "{kind}: vote tallies");
    let kept: i64 = sqlx::query_scalar(
        "SELECT COALESCE(CAST(SUM(labels) AS BIGINT), 0) FROM hour_tallies WHERE project_id = $1",
    )
    .bind(pid)
    .fetch_one(store.pool())
    .await
    .unwrap();
    let counted: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM labels WHERE project_id = $1")
        .bind(pid)
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(kept, counted, "{kind}: hour tallies");
}

/// Issue 37: the views read tallies kept by triggers instead of every label. After every
/// kind of write (answers of all three kinds and skips on query, gold, repeat and practice
/// pairs; undos; an import done, one failed and deleted, one still running) the tallies are
/// what the labels say, and the dashboard and the browser count what the labels count.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_tallies_are_what_the_labels_say_after_every_kind_of_write() {
    use preflab::app::label_browser::{Agreement, LabelFilter};
    use preflab::store::{ImportedLabel, NewLabelImport};
    for db in TestDb::both().await {
        let (app, pid) = app_with_project(&db, 16, 3, |r| {
            r.gold_share = 0.2;
            r.repeat_share = 0.25;
            r.practice_pairs = 2;
            r.gold_pairs = 3;
        })
        .await;
        let store = app.store().clone();
        let mut stored = Vec::new();
        for w in 0..5 {
            let u = annotator(&app, pid, &format!("t{w}")).await;
            for i in 0..40usize {
                let next = app.next_pair(&u, pid, &[]).await.unwrap();
                let Some(p) = next.pair else { break };
                let pick = (w * 7 + i * 3 + p.pair_id as usize) % 7;
                let req = SubmitRequest {
                    pair_id: p.pair_id,
                    choice: [
                        Choice::Left,
                        Choice::Left,
                        Choice::Right,
                        Choice::Right,
                        Choice::Left,
                        Choice::Equal,
                        Choice::Skip,
                    ][pick],
                    skip_reason: (pick == 6).then(|| "unclear".to_string()),
                    response_ms: 500 + 37 * (i as i64 % 11),
                    idempotency_key: format!("{}-{}", u.id, p.pair_id),
                };
                let skip = req.choice == Choice::Skip;
                stored.push((u.clone(), app.submit(&u, &req).await.unwrap().label_id, skip));
            }
        }
        assert!(stored.len() > 60, "{}: {} labels", db.kind, stored.len());
        // Three undos, one of a skip: the rows leave, their tallies with them.
        let last = stored.len() - 1;
        let skipped = stored
            .iter()
            .enumerate()
            .find(|(i, s)| s.2 && *i != 3 && *i != last)
            .map(|(_, s)| s.clone())
            .expect("a skip among the answers");
        for (u, id, _) in [stored[3].clone(), stored[last].clone(), skipped] {
            app.undo(&u, id).await.unwrap();
        }
        assert_tallies_match(&store, pid, db.kind).await;
        // Imports: one done, one failed (its rows deleted), one running (kept, not counted).
        let rita = store.create_user("rita", preflab::store::Role::Researcher, None).await.unwrap();
        let batch = |y: f64| -> Vec<ImportedLabel> {
            (0..10)
                .map(|i| ImportedLabel {
                    a: (i, 5),
                    b: (i + 20, 5),
                    y: Some(y),
                    skip: None,
                    source: "x".into(),
                })
                .collect()
        };
        for (n, (sha, end)) in
            [("ab", Some(None)), ("cd", Some(Some("line 3: bad"))), ("ef", None)].into_iter().enumerate()
        {
            let import = store
                .create_label_import(&NewLabelImport {
                    project_id: pid,
                    actor_id: rita.id,
                    sha256: sha.repeat(32),
                    file_name: "f.jsonl".into(),
                    path: format!("uploads/u1/f{n}.jsonl"),
                    bytes: 10,
                    label_as: None,
                })
                .await
                .unwrap();
            store.start_label_import(import.id, 10).await.unwrap();
            store.write_label_import_batch(&import, 0, &batch(n as f64 / 2.0)).await.unwrap();
            if let Some(error) = end {
                store.finish_label_import(import.id, error).await.unwrap();
            }
        }
        assert_tallies_match(&store, pid, db.kind).await;
        // What the views say is what the counted labels say.
        let labels = store.labels(pid).await.unwrap();
        let work: Vec<_> = labels.iter().filter(|l| l.kind != PairKind::Practice).collect();
        let s = app.stats(pid).await.unwrap();
        assert_eq!(s.answers, work.iter().filter(|l| l.y.is_some()).count(), "{}", db.kind);
        assert_eq!(s.skips, work.iter().filter(|l| l.y.is_none()).count());
        assert_eq!(s.labels, labels.iter().filter(|l| l.kind == PairKind::Query).count());
        // Issue 38: the hours sum to "Crowd labels" (skips and practice left out), and a
        // practice skip is counted somewhere.
        assert_eq!(
            s.per_hour.iter().map(|h| h.1).sum::<usize>(),
            s.answers,
            "{}: every crowd label is this hour's",
            db.kind
        );
        let practice: Vec<_> = labels.iter().filter(|l| l.kind == PairKind::Practice).collect();
        assert_eq!(
            (s.practice, s.practice_skips),
            (
                practice.iter().filter(|l| l.y.is_some()).count(),
                practice.iter().filter(|l| l.y.is_none()).count()
            )
        );
        // The labels that count, as the API and the exports give them: no practice answer.
        let counted = app.project_labels(pid).await.unwrap();
        assert_eq!(counted.len(), work.len(), "{}", db.kind);
        assert!(counted.iter().all(|l| l.kind != PairKind::Practice));
        for a in &s.annotators {
            let mine: Vec<_> = work.iter().filter(|l| l.annotator_id == a.annotator_id).collect();
            assert_eq!(a.labels, mine.iter().filter(|l| l.y.is_some()).count(), "answers, skips apart");
            assert_eq!(a.skips, mine.iter().filter(|l| l.y.is_none()).count());
            // Over the crowd's labels: rita's are imported and have no response time.
            let mut rts: Vec<i64> =
                mine.iter().filter(|_| a.annotator_id != rita.id).map(|l| l.response_ms).collect();
            rts.sort_unstable();
            assert_eq!(a.median_response_ms, rts.get(rts.len() / 2).copied(), "{}: median", db.kind);
        }
        // Votes per query pair (skips are not votes), for agreement and the browser.
        let mut votes: HashMap<i64, Vec<usize>> = HashMap::new();
        let mut labeled = HashSet::new();
        for l in &labels {
            labeled.insert(l.pair_id);
            if let (Some(y), PairKind::Query) = (l.y, l.kind) {
                votes.entry(l.pair_id).or_default().push(if y < 0.5 {
                    0
                } else if y > 0.5 {
                    1
                } else {
                    2
                });
            }
        }
        let multi: Vec<&Vec<usize>> = votes.values().filter(|v| v.len() >= 2).collect();
        let alpha = preflab::app::stats::krippendorff_nominal(&multi);
        assert!(
            matches!((s.krippendorff_alpha, alpha), (Some(a), Some(b)) if (a - b).abs() < 1e-12),
            "{}: {:?} against {alpha:?}",
            db.kind,
            s.krippendorff_alpha
        );
        assert_eq!(s.complete_pairs, votes.values().filter(|v| v.len() >= 3).count());
        let page = |f: LabelFilter| {
            let app = app.clone();
            async move { app.label_browser(pid, &f).await.unwrap() }
        };
        let all = page(LabelFilter { page: 1, ..Default::default() }).await;
        assert_eq!((all.labeled, all.matched), (labeled.len(), labeled.len()), "{}", db.kind);
        let split = page(LabelFilter {
            page: 1,
            agreement: Some(Agreement::Split),
            kind: Some(PairKind::Query),
            ..Default::default()
        })
        .await;
        let want = votes.values().filter(|v| v.len() >= 2 && v.iter().any(|&c| c != v[0])).count();
        assert_eq!(split.matched, want, "{}: split query pairs", db.kind);
        assert!(split.pairs.iter().all(|p| p.agreement == Some(Agreement::Split)));
        for (agreement, want) in [
            (Agreement::Single, votes.values().filter(|v| v.len() == 1).count()),
            (
                Agreement::Unanimous,
                votes.values().filter(|v| v.len() >= 2 && v.iter().all(|&c| c == v[0])).count(),
            ),
        ] {
            let got = page(LabelFilter {
                page: 1,
                agreement: Some(agreement),
                kind: Some(PairKind::Query),
                ..Default::default()
            })
            .await;
            assert_eq!(got.matched, want, "{}: {agreement:?} query pairs", db.kind);
        }
        // One annotator's pairs: all of them, of a kind, and their split query pairs.
        for a in &s.annotators {
            let mine = |k: Option<PairKind>| -> HashSet<i64> {
                labels
                    .iter()
                    .filter(|l| l.annotator_id == a.annotator_id && k.is_none_or(|k| l.kind == k))
                    .map(|l| l.pair_id)
                    .collect()
            };
            for kind in [None, Some(PairKind::Query)] {
                let got = page(LabelFilter {
                    page: 1,
                    annotator: Some(a.annotator_id),
                    kind,
                    ..Default::default()
                })
                .await;
                assert_eq!(
                    got.matched,
                    mine(kind).len(),
                    "{}: annotator {} {kind:?}",
                    db.kind,
                    a.annotator_id
                );
            }
            let got = page(LabelFilter {
                page: 1,
                annotator: Some(a.annotator_id),
                agreement: Some(Agreement::Split),
                kind: Some(PairKind::Query),
                ..Default::default()
            })
            .await;
            let want = mine(Some(PairKind::Query))
                .iter()
                .filter(|id| votes.get(id).is_some_and(|v| v.len() >= 2 && v.iter().any(|&c| c != v[0])))
                .count();
            assert_eq!(got.matched, want, "{}: annotator {} split query pairs", db.kind, a.annotator_id);
        }
        // Newest first, each with its answers.
        let ids: Vec<i64> = all.pairs.iter().map(|p| p.pair.id).collect();
        assert!(ids.windows(2).all(|w| w[0] > w[1]));
        for p in &all.pairs {
            assert_eq!(p.answers.len(), labels.iter().filter(|l| l.pair_id == p.pair.id).count());
        }
    }
}

/// Issue 37: eight label-browser loads held every connection and an annotator's `next` waited
/// 33 s. With every connection of the main pools held (as views would hold them), an
/// annotator's lane still draws a pair and stores a label at once, on both databases.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_view_holds_the_connections_annotators_need() {
    use preflab::store::{Lane, in_lane};
    use std::time::Duration;
    for db in TestDb::both().await {
        let (app, pid) = app_with_project(&db, 4, 1, |_| {}).await;
        let u = annotator(&app, pid, "w").await;
        let store = app.store().clone();
        let mut held = Vec::new();
        for _ in 0..store.pool().options().get_max_connections() {
            held.push(store.pool().acquire().await.unwrap());
        }
        // The main lane is exhausted: its queries wait.
        assert!(
            tokio::time::timeout(Duration::from_millis(300), store.project(pid)).await.is_err(),
            "{}: the main pool is held",
            db.kind
        );
        let work = async {
            let next = app.next_pair(&u, pid, &[]).await.expect("next");
            let p = next.pair.expect("a pair");
            let req = SubmitRequest {
                pair_id: p.pair_id,
                choice: Choice::Left,
                skip_reason: None,
                response_ms: 900,
                idempotency_key: "k".into(),
            };
            app.submit(&u, &req).await.expect("submit")
        };
        let stored = tokio::time::timeout(Duration::from_secs(5), in_lane(Lane::Annotators, work))
            .await
            .unwrap_or_else(|_| panic!("{}: the annotator waited on the views' connections", db.kind));
        assert!(!stored.replayed);
        drop(held);
        assert_eq!(store.labels(pid).await.unwrap().len(), 1, "{}", db.kind);
    }
}
