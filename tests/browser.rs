//! The annotator page in a real browser (Debian's Chromium, driven by playwright-core from
//! `web/tests/annotate.mjs`): an annotator joins through an invite link, both canvases change
//! as the segments play, pairs are labeled with keys and a button, one is skipped with a
//! reason, one is undone, and every
//! answer is found in the database with its shown order and the right y. And the researcher's
//! side (`web/tests/research.mjs`): the run form, holding the preset's defaults, launches a DTR
//! run that the page shows finished.

mod common;

use common::app::{TestDb, app_with_project, serve};
use preflab::app::work::shown_for;
use preflab::app::{random_token, token_hash};
use preflab::store::Choice;
use std::path::Path;
use std::process::Command;

fn chromium() -> Option<String> {
    let path = std::env::var("CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
    let web = Path::new(env!("CARGO_MANIFEST_DIR")).join("web/node_modules/playwright-core");
    let node = Command::new("node").arg("--version").output().is_ok_and(|o| o.status.success());
    let ok = Path::new(&path).exists() && web.exists() && node;
    if !ok {
        let why = format!("needs node, {path} and web/node_modules (cd web && npm ci)");
        if std::env::var("CI").as_deref() == Ok("true") {
            panic!("the browser test {why}");
        }
        eprintln!("SKIPPED the browser test: it {why}");
        return None;
    }
    Some(path)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_annotator_labels_pairs_in_chromium_and_the_database_has_them() {
    let Some(chromium) = chromium() else { return };
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 40, 2, |r| r.segment_len = 40).await;
    let token = random_token();
    app.store.create_invite(pid, "browser", &token_hash(&token)).await.unwrap();
    let (mut server, started) = serve(&db, &[]);
    let url = started["url"].as_str().unwrap().to_string();
    let invite = format!("{url}/join/{token}?PROLIFIC_PID=browser-worker-1");
    let out = Command::new("node")
        .arg("tests/annotate.mjs")
        .arg(&invite)
        .arg("12")
        .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("web"))
        .env("CHROMIUM", &chromium)
        .output()
        .unwrap();
    server.kill().unwrap();
    server.wait().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "browser run failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    eprintln!("browser: {}", report);
    let answers = report["answers"].as_array().unwrap();
    assert_eq!(report["progress"], "12 labeled", "the page counts every answer, the undo taken back");
    assert_eq!(answers.len(), 12);
    assert_eq!(answers.iter().filter(|a| a["how"] == "button").count(), 1);
    assert!(answers.iter().filter(|a| a["how"] != "button" && a["choice"] != "skip").count() >= 3);
    assert_eq!(answers.iter().filter(|a| a["choice"] == "skip").count(), 1);
    // The annotator the invite made, found by the worker id it carried.
    let labels = app.store.labels(pid).await.unwrap();
    assert_eq!(labels.len(), 12, "one label per answer; the undone one replaced");
    let annotator = app.store.user(labels[0].annotator_id).await.unwrap();
    assert_eq!(annotator.external_id.as_deref(), Some("browser-worker-1"));
    let mut orders = std::collections::HashSet::new();
    for a in answers {
        let pair_id = a["pair_id"].as_i64().unwrap();
        let l = labels
            .iter()
            .find(|l| l.pair_id == pair_id)
            .unwrap_or_else(|| panic!("no label for pair {pair_id}"));
        let choice: Choice = serde_json::from_value(a["choice"].clone()).unwrap();
        assert_eq!(l.shown, shown_for(annotator.id, pair_id), "stored order is the one shown");
        assert_eq!(l.y, choice.y(&l.shown), "pair {pair_id}: {choice:?} shown {}", l.shown);
        assert!(l.response_ms > 0);
        if choice == Choice::Skip {
            assert_eq!(l.skip_reason.as_deref(), a["reason"].as_str(), "the skip keeps its reason");
        }
        orders.insert(l.shown.clone());
    }
    assert_eq!(orders.len(), 2, "both display orders occurred, so y was checked under a swap too");
    let undone = report["undone"].as_i64().unwrap();
    let audit: i64 = sqlx::Row::get(
        &sqlx::query("SELECT COUNT(*) AS n FROM label_audit WHERE action = 'undo'")
            .fetch_one(app.store.pool())
            .await
            .unwrap(),
        "n",
    );
    assert_eq!(audit, 1, "the undo of pair {undone} is in the audit log");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_researcher_launches_a_run_from_the_form_and_sees_it_finish() {
    let Some(chromium) = chromium() else { return };
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 20, 1, |r| r.env = Some("point-maze-umaze-dense".into())).await;
    // Oracle labels, a reward version and a relabeled dataset, made by the server's worker.
    let project = app.store.project(pid).await.unwrap();
    let ds = app.dataset(project.dataset_id.unwrap()).await.unwrap();
    let rewards = ds.rewards.clone().unwrap();
    let ret = |s: preflab::data::labels::Segment| {
        rewards[s.start..s.end()].iter().map(|r| f64::from(*r)).sum::<f64>()
    };
    let mut body = String::new();
    for p in app.store.pairs(pid).await.unwrap() {
        let seg = |(start, len): (i64, i64)| preflab::data::labels::Segment {
            start: start as usize,
            len: len as usize,
        };
        let (a, b) = (seg(p.a), seg(p.b));
        let y = if ret(b) > ret(a) {
            1.0
        } else if ret(b) < ret(a) {
            0.0
        } else {
            0.5
        };
        let l = preflab::data::labels::Label::by_teacher(a, b, Some(y), "oracle");
        body += &(serde_json::to_string(&l).unwrap() + "\n");
    }
    let staff = app.store.create_user("staff", preflab::store::Role::Researcher, None).await.unwrap();
    app.import_jsonl(pid, staff.id, body.as_bytes()).await.unwrap();
    let (mut server, started) = serve(&db, &[]);
    let wait = |job: i64| {
        let app = app.clone();
        async move {
            for _ in 0..600 {
                let j = app.store.job(job).await.unwrap();
                if j.status == preflab::store::JobStatus::Done {
                    return j;
                }
                assert!(j.status != preflab::store::JobStatus::Failed, "{j:?}");
                tokio::time::sleep(std::time::Duration::from_millis(200)).await;
            }
            panic!("job {job} did not finish");
        }
    };
    let job = app.request_reward_version(pid, true, "test").await.unwrap();
    let v = wait(job.id).await.result.unwrap()["reward_version_id"].as_i64().unwrap();
    let req = preflab::app::runs::RelabelRequest { reward_version_id: v, normalization: Default::default() };
    wait(app.request_relabel(pid, &req).await.unwrap().id).await;

    let out = Command::new("node")
        .arg("tests/research.mjs")
        .arg(started["admin_link"].as_str().unwrap())
        .arg(pid.to_string())
        .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("web"))
        .env("CHROMIUM", &chromium)
        .output()
        .unwrap();
    server.kill().unwrap();
    server.wait().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "browser run failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    eprintln!("browser: {report}");
    assert!(report["status"].as_str().unwrap().starts_with("done"), "{report}");
    assert_eq!(report["name"], "from the browser");
    assert_eq!(report["bundle"], 1, "the finished run offers its bundle");
    assert_eq!(report["shownEmbed"], "256", "the form starts at the preset's defaults");
    assert!(report["doc"].as_str().unwrap().contains("η_max"), "each field says what it is: {report}");
    // The run trained what the form said, and only the fields changed were overridden.
    let run = app.store.runs(pid).await.unwrap().remove(0);
    let spec: serde_json::Value = serde_json::from_str(&run.spec_json).unwrap();
    assert_eq!(spec["config"]["embed_dim"], 16);
    assert_eq!(spec["steps"], 30);
    assert!(
        spec["config"].get("ema_start").is_none(),
        "an untouched default is left to follow steps: {spec}"
    );
    let summary: serde_json::Value = serde_json::from_str(run.summary_json.as_deref().unwrap()).unwrap();
    assert_eq!(summary["steps"], 30);
}
