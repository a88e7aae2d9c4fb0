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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_annotator_labels_pairs_in_chromium_and_the_database_has_them() {
    let Some(chromium) = common::chromium() else { return };
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 40, 2, |r| r.segment_len = 40).await;
    let token = random_token();
    app.store().create_invite(pid, "browser", &token_hash(&token), 500).await.unwrap();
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
    // Every answer counted, the undo taken back, and the skip apart from the labels (issue 25:
    // the page said "12 labeled" with a skip among them).
    assert_eq!(
        report["progress"], "11 labeled · 1 skipped",
        "the page counts every answer, the undo taken back"
    );
    // 12 in this tab, one in a second tab of the same worker (issue 37: this tab then moved on).
    assert_eq!(answers.len(), 13);
    assert!(report["moved"].as_str().is_some_and(|m| m.contains("already labeled")), "{report}");
    assert_eq!(answers.iter().filter(|a| a["how"] == "button").count(), 1);
    assert!(answers.iter().filter(|a| a["how"] != "button" && a["choice"] != "skip").count() >= 3);
    assert_eq!(answers.iter().filter(|a| a["choice"] == "skip").count(), 1);
    // The annotator the invite made, found by the worker id it carried.
    let labels = app.store().labels(pid).await.unwrap();
    assert_eq!(labels.len(), 13, "one label per answer; the undone one replaced");
    let annotator = app.store().user(labels[0].annotator_id).await.unwrap();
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
        assert_eq!(l.y, choice.y(l.shown), "pair {pair_id}: {choice:?} shown {:?}", l.shown);
        assert!(l.response_ms > 0);
        if choice == Choice::Skip {
            assert_eq!(l.skip_reason.as_deref(), a["reason"].as_str(), "the skip keeps its reason");
        }
        orders.insert(l.shown);
    }
    assert_eq!(orders.len(), 2, "both display orders occurred, so y was checked under a swap too");
    let undone = report["undone"].as_i64().unwrap();
    let audit: i64 = sqlx::Row::get(
        &sqlx::query("SELECT COUNT(*) AS n FROM label_audit WHERE action = 'undo'")
            .fetch_one(app.store().pool())
            .await
            .unwrap(),
        "n",
    );
    assert_eq!(audit, 1, "the undo of pair {undone} is in the audit log");
}

/// What a browser script printed (one JSON object), after checking that it succeeded.
fn browser_report(out: &std::process::Output) -> serde_json::Value {
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "browser run failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    eprintln!("browser: {report}");
    report
}

/// A dense point-maze project with oracle labels on every pair, its first reward version and
/// a relabeled dataset, made by a `preflab serve` child's worker: (app, project, server,
/// its start line, reward version id, relabel id).
async fn project_with_reward(
    db: &TestDb,
) -> (std::sync::Arc<preflab::app::App>, i64, std::process::Child, serde_json::Value, i64, i64) {
    let (app, pid) = app_with_project(db, 20, 1, |r| r.env = Some("point-maze-umaze-dense".into())).await;
    // Oracle labels, a reward version and a relabeled dataset, made by the server's worker.
    let body = oracle_labels(&app, pid).await.join("");
    let staff = app.store().create_user("staff", preflab::store::Role::Researcher, None).await.unwrap();
    app.import_jsonl(pid, staff.id, body.as_bytes()).await.unwrap();
    let (server, started) = serve(db, &[]);
    let job = app.request_reward_version(pid, true, "test").await.unwrap();
    let v = wait_job(&app, job.id).await.result.unwrap()["reward_version_id"].as_i64().unwrap();
    let req = preflab::app::runs::RelabelRequest { reward_version_id: v, normalization: Default::default() };
    let done = wait_job(&app, app.request_relabel(pid, &req).await.unwrap().id).await;
    let relabel = done.result.unwrap()["relabel_id"].as_i64().unwrap();
    (app, pid, server, started, v, relabel)
}

/// An oracle label (JSON Lines) for every pair of `pid`: the segment with the larger true
/// return is preferred, equal returns tie.
async fn oracle_labels(app: &preflab::app::App, pid: i64) -> Vec<String> {
    let project = app.store().project(pid).await.unwrap();
    let ds = app.dataset(project.dataset_id.unwrap()).await.unwrap();
    let rewards = ds.rewards.clone().unwrap();
    let ret = |s: preflab::data::labels::Segment| {
        rewards[s.start..s.end()].iter().map(|r| f64::from(*r)).sum::<f64>()
    };
    let mut lines = Vec::new();
    for p in app.store().pairs(pid).await.unwrap() {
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
        lines.push(serde_json::to_string(&l).unwrap() + "\n");
    }
    lines
}

/// Waits for job `id` to finish; panics if it fails.
async fn wait_job(app: &preflab::app::App, id: i64) -> preflab::store::Job {
    for _ in 0..1500 {
        let j = app.store().job(id).await.unwrap();
        if j.status == preflab::store::JobStatus::Done {
            return j;
        }
        assert!(j.status != preflab::store::JobStatus::Failed, "{j:?}");
        tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    }
    panic!("job {id} did not finish");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_researcher_launches_a_run_from_the_form_and_sees_it_finish() {
    let Some(chromium) = common::chromium() else { return };
    let db = TestDb::sqlite();
    let (app, pid, mut server, started, _v, _relabel) = project_with_reward(&db).await;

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
    let report = browser_report(&out);
    assert!(report["status"].as_str().unwrap().starts_with("done"), "{report}");
    assert_eq!(report["name"], "from the browser");
    assert_eq!(report["bundle"], 1, "the finished run offers its bundle");
    assert_eq!(report["shownEmbed"], "64", "the form starts at the cpu preset's defaults");
    assert!(report["doc"].as_str().unwrap().contains("η_max"), "each field says what it is: {report}");
    // The run trained what the form said, and only the fields changed were overridden.
    let run = app.store().runs(pid).await.unwrap().remove(0);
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

/// A tiny DTR network, for runs that must train in seconds.
fn tiny_dtr() -> serde_json::Value {
    serde_json::json!({"embed_dim": 16, "n_layer": 1, "n_head": 2, "n_inner": 32, "context_len": 4,
        "batch_size": 8, "critic_hidden": 16, "critic_depth": 2})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_researchers_views_chart_replay_map_and_stitch_in_chromium() {
    use preflab::app::runs::{EvaluateRequest, LaunchRun};
    let Some(chromium) = common::chromium() else { return };
    let db = TestDb::sqlite();
    let (app, pid, server, started, v, relabel) = project_with_reward(&db).await;
    // Killed however the test ends (a panic included), so no server outlives it.
    struct Kill(std::process::Child);
    impl Drop for Kill {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let server = Kill(server);
    let launch = |algo: &str, steps: usize, config: serde_json::Value| -> LaunchRun {
        serde_json::from_value(serde_json::json!({"algo": algo, "relabel_id": relabel, "steps": steps,
            "eval_every": steps / 2, "eval_episodes": 1, "config": config}))
        .unwrap()
    };
    // Two finished runs with an evaluation each, from the same seeds.
    let dtr = app.launch_run(pid, &launch("dtr", 40, tiny_dtr()), None).await.unwrap();
    let td3bc = app.launch_run(pid, &launch("td3bc", 60, serde_json::json!({})), None).await.unwrap();
    let mut evals = Vec::new();
    for r in [&dtr, &td3bc] {
        wait_job(&app, r.job_id.unwrap()).await;
        let e = app
            .request_evaluation(r.id, &EvaluateRequest { episodes: 2, seed: 3, best: false })
            .await
            .unwrap();
        wait_job(&app, e.job_id.unwrap()).await;
        evals.push(e.id);
    }
    // A third run trains while the browser watches its page.
    // Long enough to outlast the browser's whole walk on a quiet machine (at 20k steps it
    // once finished first, and the walk's Cancel had no button left to press); it is cancelled.
    let long = app.launch_run(pid, &launch("dtr", 200_000, tiny_dtr()), None).await.unwrap();
    for _ in 0..300 {
        if app.store().job(long.job_id.unwrap()).await.unwrap().status == preflab::store::JobStatus::Running {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    let shots = std::env::var("PREFLAB_SCREENSHOTS").ok();
    let mut cmd = Command::new("node");
    cmd.arg("tests/views.mjs")
        .arg(started["admin_link"].as_str().unwrap())
        .args([pid, long.id, evals[0], evals[1], v, dtr.id, td3bc.id].map(|x| x.to_string()))
        .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("web"))
        .env("CHROMIUM", &chromium);
    if let Some(dir) = &shots {
        cmd.env("SHOTS", dir);
    }
    let out = cmd.output().unwrap();
    // The browser cancels it; a failed browser run leaves it to this.
    let _ = app.cancel_job(long.job_id.unwrap()).await;
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "browser run failed:\n{stdout}\n{stderr}");
    let r: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    eprintln!("browser: {r}");
    assert_eq!(r["errors"], serde_json::json!([]), "no error on any page");
    let cancel = &r["cancel"];
    assert!(cancel["status"].as_str().unwrap().starts_with("cancelled"), "{cancel}");
    assert!(!cancel["status"].as_str().unwrap().contains("eta"), "no ETA after a cancel: {cancel}");
    assert_eq!(cancel["cancelForms"], 0, "no Cancel left on an ended run: {cancel}");
    let run = &r["run"];
    assert!(run["p2"].as_u64() > run["p1"].as_u64(), "the chart grows while the run trains: {run}");
    assert!(run["p3"].as_u64() >= run["p2"].as_u64(), "a reload draws the history again: {run}");
    assert!(run["p4"].as_u64() > run["p3"].as_u64(), "and goes on live: {run}");
    assert!(run["series"].as_u64().unwrap() >= 3, "DTR's losses (bc, q, critic, actor): {run}");
    assert_eq!(run["charts"], run["series"], "one chart per loss, each on its own axis: {run}");
    assert_eq!(run["xmax"], "200000", "x runs to the run's steps: {run}");
    assert_eq!(run["smoothingRedraws"], true, "{run}");
    let replay = &r["replay"];
    assert_eq!(replay["twoShown"], true, "another run's episode from the same seed beside it: {replay}");
    assert_eq!(replay["changedWhilePlaying"], true, "{replay}");
    assert_eq!(replay["cursorMoved"], true, "{replay}");
    assert_eq!(replay["playingAfterSpace"], "false", "{replay}");
    assert_eq!(replay["stillWhenPaused"], true, "{replay}");
    assert_eq!(replay["stepKeyMovesCursor"], true, "{replay}");
    // Issue 38: the timeline says its values: each series' value at the cursor and its range.
    let readout = replay["readout"].as_str().unwrap_or("");
    for series in ["reward ", "return-to-go ", "B reward "] {
        assert!(readout.contains(series) && readout.contains(" to "), "{series} in {readout:?}");
    }
    for (k, changed) in r["map"]["layers"].as_object().unwrap() {
        assert_eq!(changed, true, "layer {k} redraws the map: {}", r["map"]);
    }
    let added = r["map"]["added"].as_u64().unwrap();
    assert!(added > 0, "{}", r["map"]);
    assert_eq!(r["stitching"]["runs"], 2);
    assert!(r["stitching"]["paths"].as_u64().unwrap() >= 4, "two episodes per run: {}", r["stitching"]);
    assert_eq!(r["project"]["compared"].as_u64().unwrap(), 2, "both runs with evaluations: {}", r["project"]);
    assert_eq!(r["project"]["curve"], 1);
    assert_eq!(r["project"]["curveAxes"], 2, "held-out accuracy on its own axis: {}", r["project"]);
    // The finished run's home (issue 25): both in-training evaluations and the one asked for,
    // then the one asked for from the page, its score filled in live.
    let home = &r["home"];
    assert_eq!(home["before"], serde_json::json!({"training": 2, "demand": 1}), "{home}");
    let filled = home["filled"].as_str().unwrap();
    // (one episode from seed 9: a score with no standard error, and its replay link)
    assert!(filled.contains("on demand") && filled.contains("19") && filled.contains("replay"), "{home}");
    assert_eq!(home["stayed"], true, "no reload: {home}");
    assert!(home["settings"].as_u64().unwrap() >= 8, "{home}");
    assert!(home["lineage"].as_str().unwrap().contains(&format!("relabel {relabel}")), "{home}");
    assert_eq!(home["downloads"], 2, "last and best bundles: {home}");
    let fields: Vec<&str> =
        r["compare"]["fields"].as_array().unwrap().iter().map(|f| f.as_str().unwrap()).collect();
    assert!(fields.contains(&"algo") && fields.contains(&"steps"), "dtr 40 vs td3bc 60: {fields:?}");
    assert!(!fields.contains(&"eval_episodes"), "the same in both: {fields:?}");
    assert_eq!(r["compare"]["results"], 3, "{}", r["compare"]);
    assert!(r["labels"]["listed"].as_u64().unwrap() > 0, "{}", r["labels"]);
    assert_eq!(r["labels"]["playing"], true, "the pair plays in place: {}", r["labels"]);
    assert_eq!(r["labels"]["lastInView"], true, "the player is in view of the last row: {}", r["labels"]);
    drop(server);
    // The pairs "label here" queued are the next annotator's work.
    let here: Vec<i64> = app
        .store()
        .pairs(pid)
        .await
        .unwrap()
        .into_iter()
        .filter(|p| p.sampler.as_deref().is_some_and(|s| s.ends_with(":label-here")))
        .map(|p| p.id)
        .collect();
    assert_eq!(here.len() as u64, added);
    let worker = common::app::annotator(&app, pid, "after-the-map").await;
    let next = app.next_pair(&worker, pid, &[]).await.unwrap();
    let served = next.pair.expect("work for the annotator").pair_id;
    assert!(here.contains(&served), "pair {served} is not one of label-here's {here:?}");
}

/// Issue 25: the project page stays open through the whole loop, driven from outside, and
/// shows every new count, row and link as it happens: no reload, no reordering.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_project_page_follows_the_whole_loop_without_a_reload() {
    use preflab::app::runs::{EvaluateRequest, LaunchRun, RelabelRequest};
    use std::io::{BufRead, BufReader, Write};
    use std::process::Stdio;
    let Some(chromium) = common::chromium() else { return };
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 20, 1, |r| r.env = Some("point-maze-umaze-dense".into())).await;
    let labels = oracle_labels(&app, pid).await;
    let staff = app.store().create_user("staff", preflab::store::Role::Researcher, None).await.unwrap();
    struct Kill(std::process::Child);
    impl Drop for Kill {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let (server, started) = serve(&db, &[]);
    let _server = Kill(server);
    let mut cmd = Command::new("node");
    cmd.arg("tests/live.mjs")
        .arg(started["admin_link"].as_str().unwrap())
        .arg(pid.to_string())
        .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("web"))
        .env("CHROMIUM", &chromium)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit());
    if let Ok(dir) = std::env::var("PREFLAB_SCREENSHOTS") {
        cmd.env("SHOTS", dir);
    }
    let mut node = Kill(cmd.spawn().unwrap());
    let mut stdin = node.0.stdin.take().unwrap();
    let mut stdout = BufReader::new(node.0.stdout.take().unwrap());
    let mut read = move || {
        let mut line = String::new();
        tokio::task::block_in_place(|| stdout.read_line(&mut line)).unwrap();
        serde_json::from_str::<serde_json::Value>(line.trim()).unwrap_or_else(|e| panic!("{e}: {line:?}"))
    };
    assert_eq!(read()["ready"], true);
    let mut expect = |what: &str, arg: i64| {
        writeln!(stdin, "expect {what} {arg}").unwrap();
        let r = read();
        eprintln!("page: {r}");
        assert_eq!(r["ok"], true, "the page did not show {what} {arg} without a reload: {r}");
        assert_eq!(r["sameDocument"], true, "{what}: the page was reloaded");
        r
    };

    // Labels arrive in two batches.
    app.import_jsonl(pid, staff.id, labels[..10].concat().as_bytes()).await.unwrap();
    expect("labels", 10);
    app.import_jsonl(pid, staff.id, labels[10..].concat().as_bytes()).await.unwrap();
    expect("labels", 20);
    // A reward version, a relabel, a run, an evaluation: each made by the server's worker.
    let job = app.request_reward_version(pid, true, "test").await.unwrap();
    let v = wait_job(&app, job.id).await.result.unwrap()["reward_version_id"].as_i64().unwrap();
    expect("version", v);
    let req = RelabelRequest { reward_version_id: v, normalization: Default::default() };
    let done = wait_job(&app, app.request_relabel(pid, &req).await.unwrap().id).await;
    let relabel = done.result.unwrap()["relabel_id"].as_i64().unwrap();
    expect("relabel", relabel);
    let launch: LaunchRun = serde_json::from_value(serde_json::json!({"algo": "dtr", "relabel_id": relabel,
        "steps": 40, "eval_every": 20, "eval_episodes": 1, "config": tiny_dtr()}))
    .unwrap();
    let run = app.launch_run(pid, &launch, None).await.unwrap();
    expect("run", run.id);
    wait_job(&app, run.job_id.unwrap()).await;
    expect("run-done", run.id);
    let est = expect("estimate", run.id);
    let typed = est["seen"]["typed"].as_str().unwrap();
    assert!(
        typed.starts_with("Time: about ") && typed.contains("for 10000 steps, at the pace of run"),
        "{est}"
    );
    assert!(est["seen"]["other"].as_str().unwrap().contains("no td3bc run has finished"), "{est}");
    assert_eq!(est["seen"]["dtrHidden"], true, "only the chosen learner's estimate shows: {est}");
    let e =
        app.request_evaluation(run.id, &EvaluateRequest { episodes: 2, seed: 3, best: false }).await.unwrap();
    wait_job(&app, e.job_id.unwrap()).await;
    let last = expect("evaluation", e.id);
    assert!(last["parts"].as_u64().unwrap() >= 6, "the tables were re-rendered at each change: {last}");
    assert!(last["jobs"].as_array().unwrap().len() >= 3, "the jobs appeared: {last}");

    writeln!(stdin, "done").unwrap();
    drop(stdin);
    let summary = read();
    eprintln!("summary: {summary}");
    assert_eq!(summary["loads"], 0, "no reload: {summary}");
    assert_eq!(summary["reordered"], serde_json::Value::Null, "the jobs table kept its order: {summary}");
    assert_eq!(summary["errors"], serde_json::json!([]), "no error on the page: {summary}");
    assert!(node.0.wait().unwrap().success());
}

/// Issue 38: every action of the workspace and of the run page happens in place: invite and
/// revoke, import, retrain and fine-tune, relabel, a refused launch (the data chosen, the
/// inputs and the message kept, in view) and a launch, cancel, evaluate, a refused fine-tune, a refused and an
/// accepted settings save, a member's role. No step navigates: the URL stays the section's,
/// a marker set on `window` survives, and no page load fires.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_action_of_the_workspace_happens_in_place_in_chromium() {
    let Some(chromium) = common::chromium() else { return };
    let db = TestDb::sqlite();
    let (app, pid, mut server, started, _v, first_relabel) = project_with_reward(&db).await;
    // A label file to import from the page: a few of the oracle's labels again.
    let file = db.dir.path().join("more-labels.jsonl");
    std::fs::write(&file, oracle_labels(&app, pid).await[..5].concat()).unwrap();
    let out = Command::new("node")
        .arg("tests/workspace.mjs")
        .arg(started["admin_link"].as_str().unwrap())
        .arg(pid.to_string())
        .arg(&file)
        .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("web"))
        .env("CHROMIUM", &chromium)
        .output()
        .unwrap();
    server.kill().unwrap();
    server.wait().unwrap();
    let report = browser_report(&out);
    let steps = report["steps"].as_array().unwrap();
    let step =
        |name: &str| steps.iter().find(|s| s["name"] == name).unwrap_or_else(|| panic!("no step {name}"));
    let section = |name: &str| match name {
        "invite" | "revoke" | "import" => format!("/projects/{pid}/crowd"),
        "retrain" | "refused fine-tune" | "relabel" => format!("/projects/{pid}/reward"),
        "settings" | "refused settings" | "member" => format!("/projects/{pid}/settings"),
        "evaluate on the run page" => format!("/runs/{}", step("launch")["row"].as_str().unwrap()),
        _ => format!("/projects/{pid}/runs"),
    };
    assert_eq!(steps.len(), 15, "{report}");
    for s in steps {
        let name = s["name"].as_str().unwrap();
        assert_eq!(s["url"], section(name), "{name}: the address is the section's: {s}");
        assert_eq!(s["marker"], "set when the page was opened", "{name}: the page was replaced: {s}");
        assert_eq!(s["loads"], 0, "{name}: a page load: {s}");
        assert_eq!(s["resultInView"], true, "{name}: the answer is shown beside its button: {s}");
        let class = s["resultClass"].as_str().unwrap_or("");
        let refused = name.starts_with("refused");
        assert!(class.contains(if refused { "error" } else { "ok" }), "{name}: {s}");
    }
    assert!(step("invite")["link"].as_str().unwrap().contains("/join/"), "the link is shown once: {report}");
    assert!(step("revoke")["revoked"].as_u64().unwrap() >= 1);
    assert!(step("import")["row"].as_u64().unwrap() >= 1);
    assert!(step("retrain")["rows"].as_u64().unwrap() >= 2);
    let refused = step("refused fine-tune")["result"].as_str().unwrap().to_string();
    assert!(refused.starts_with("no new labels since reward version"), "{refused}");
    assert!(step("relabel")["rows"].as_u64().unwrap() >= 2);
    // The refused launch changed nothing that was chosen, and said why where it was seen.
    let r = step("refused launch");
    assert_eq!(r["dataChosen"], r["olderData"], "the data chosen stays chosen: {r}");
    assert_eq!(r["olderData"], first_relabel.to_string(), "{r}");
    assert_eq!(
        (r["steps"].as_str(), r["typedName"].as_str()),
        (Some("99999999"), Some("refused first")),
        "{r}"
    );
    assert!(r["error"].as_str().unwrap().starts_with("Not launched: steps 99999999"), "{r}");
    assert!(r["fieldError"].as_str().unwrap().starts_with("steps 99999999"), "beside its field: {r}");
    assert_eq!(r["stepsInvalid"], "true", "{r}");
    assert_eq!((r["errorInView"].as_bool(), r["dataInView"].as_bool()), (Some(true), Some(true)), "{r}");
    assert_eq!(step("launch")["errorHidden"], true, "an accepted launch clears the refusal");
    let cancel = step("cancel")["status"].as_str().unwrap_or("").to_string();
    assert!(cancel.starts_with("cancel"), "{cancel}");
    let last = step("cancel")["last"].as_str().unwrap_or("").to_string();
    assert!(last.contains("(in training, step"), "a cancelled run's last score: {last}");
    assert!(step("evaluate")["replay"].as_u64().unwrap() >= 1, "{report}");
    let refused = step("refused settings");
    assert_eq!(refused["code"], 120, "what was typed is kept: {refused}");
    assert!(refused["fieldError"].as_str().unwrap().contains("completion code"), "{refused}");
    assert!(step("settings")["rule"].as_str().unwrap().contains("every 7 new labels"), "{report}");
    assert!(step("member")["row"].as_u64().unwrap() >= 1);
    // The form's defaults are those of the steps typed (it showed the authors' constants while
    // a 400-step run trained with floored ones), to 4 significant digits.
    let eff = &report["effective"];
    assert_eq!(eff["atDefault"], "0.995", "{eff}");
    let floored: f64 = eff["floored"].as_str().unwrap().parse().unwrap();
    assert!(floored < 0.995 && eff["floored"].as_str().unwrap().len() <= 6, "{eff}");
    let at_400 = app.run_defaults(pid, preflab::learn::pipeline::Algo::Dtr, Some(400)).await.unwrap();
    assert!((at_400["ema_decay"].as_f64().unwrap() - floored).abs() < 1e-4, "{eff} against {at_400}");
    assert_eq!(eff["start"].as_str().unwrap(), at_400["ema_start"].to_string(), "{eff}");
    assert!(eff["note"].as_str().unwrap().starts_with("for 400 steps:"), "{eff}");
    assert_eq!((eff["typed"].as_str(), eff["otherHidden"].as_bool()), (Some(""), Some(true)), "{eff}");
    assert_eq!(report["sections"]["reloaded"], true, "a section's address loads as itself: {report}");
    assert_eq!(report["sections"]["runsHidden"], true);
    assert!(step("evaluate on the run page")["rows"].as_u64().unwrap() >= 2);
    assert_eq!(report["errors"], serde_json::json!([]), "no error on the page: {report}");
    assert_eq!(
        report["refusals"],
        serde_json::json!([
            format!("POST 409 /projects/{pid}/reward-versions"),
            format!("POST 422 /projects/{pid}/runs"),
            format!("POST 422 /projects/{pid}/settings")
        ]),
        "the only answers refused are the three refusals asked for: {report}"
    );
    // What the server did: the run trained on the data that was chosen before the refusal.
    let runs = app.store().runs(pid).await.unwrap();
    let run = runs.iter().find(|r| r.name == "from the workspace").unwrap();
    assert_eq!(run.relabel_id, Some(first_relabel), "the launch used the data chosen");
    let spec: serde_json::Value = serde_json::from_str(&run.spec_json).unwrap();
    assert!(spec["config"].get("ema_decay").is_none(), "an empty field follows the steps: {spec}");
    assert_eq!(spec["config"]["embed_dim"], 16, "a typed one is sent: {spec}");
    let p = app.store().project(pid).await.unwrap();
    assert_eq!((p.settings.retrain_every, p.settings.completion_code.as_str()), (7, "DONE42"));
    assert!(
        app.invites(pid)
            .await
            .unwrap()
            .iter()
            .any(|i| i.name == "batch from the browser" && i.revoked_ms.is_some())
    );
}

/// Issue 38: practice pairs answered by keyboard as fast as the page allows: the next pair
/// comes at once (the feedback waited 0.9 s and the keys pressed meanwhile were lost), the
/// feedback stays over it, and every press is a stored answer.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn practice_feedback_does_not_hold_up_the_next_pair() {
    let Some(chromium) = common::chromium() else { return };
    let db = TestDb::sqlite();
    let (app, pid) = app_with_project(&db, 20, 1, |r| r.practice_pairs = 3).await;
    let token = random_token();
    app.store().create_invite(pid, "practice", &token_hash(&token), 500).await.unwrap();
    let (mut server, started) = serve(&db, &[]);
    let url = started["url"].as_str().unwrap().to_string();
    let out = Command::new("node")
        .arg("tests/practice.mjs")
        .arg(format!("{url}/join/{token}?PROLIFIC_PID=quick-worker"))
        .arg("5")
        .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("web"))
        .env("CHROMIUM", &chromium)
        .output()
        .unwrap();
    server.kill().unwrap();
    server.wait().unwrap();
    let report = browser_report(&out);
    let presses = report["presses"].as_array().unwrap();
    for (i, p) in presses.iter().take(3).enumerate() {
        assert!(p["ms"].as_u64().unwrap() < 800, "practice pair {i}: the next pair took {p}");
        assert!(
            p["feedback"].as_str().is_some_and(|f| f.starts_with("Practice pair you just answered")),
            "{p}"
        );
    }
    let labels = app.store().labels(pid).await.unwrap();
    assert_eq!(labels.len(), 5, "every press is an answer: {report}");
    assert_eq!(labels.iter().filter(|l| l.kind == preflab::store::PairKind::Practice).count(), 3);
    assert_eq!(report["errors"], serde_json::json!([]));
}
