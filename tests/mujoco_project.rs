//! Projects on Gymnasium tasks, through the app's HTTP interface. The loop on a MuJoCo task: a
//! Hopper file in D4RL's layout (generated through Gymnasium) is uploaded and gets
//! `gym:Hopper-v4` from its name; oracle labels written as a Uni-RLHF triple are imported as the
//! `uni-rlhf` annotator's; the annotator API serves hopper segments drawn from qpos; the project
//! trains its reward from them, relabels, trains a DTR policy that is evaluated on
//! `gym:Hopper-v4` (MCAP with the robot's frames). Bad triples are refused with the reason. A
//! project on an environment drawn by its renderer (Pendulum) in Chromium. Needs gymnasium,
//! mujoco and pygame (CI fails without them).

mod common;

use common::app::TestDb;
use common::http::Api;
use preflab::app::{random_token, token_hash};
use preflab::store::{Role, Store};
use serde_json::{Value, json};
use std::path::Path;
use std::process::{Child, Command};
use std::time::Duration;

struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A server on `db` (killed when the first value drops), the line it printed at start, and an
/// API client signed in as a researcher through a token.
async fn server_and_researcher(db: &TestDb, store: &Store) -> (Proc, Value, Api) {
    let (child, started) = common::app::serve(db, &[]);
    let server = Proc(child);
    let url = started["url"].as_str().unwrap().to_string();
    let user = store.create_user("gym-researcher", Role::Researcher, None).await.unwrap();
    let token = format!("pfl_{}", random_token());
    store.create_api_token(user.id, "test", &token_hash(&token)).await.unwrap();
    let http = reqwest::Client::builder().timeout(Duration::from_secs(120)).build().unwrap();
    (server, started, Api { http, url, token })
}

/// An invite link into project `pid`, for the crowd worker `worker`.
async fn invite_link(api: &Api, pid: i64, worker: &str) -> String {
    let invite = api.post(&format!("/api/v1/projects/{pid}/invites"), json!({"name": "browser"})).await;
    format!("{}{}?PROLIFIC_PID={worker}", api.url, invite["path"].as_str().unwrap())
}

/// `web/tests/robot.mjs` run with `args` in Chromium: what it saw, with no page error.
fn robot(chromium: &str, args: &[&str]) -> Value {
    let mut cmd = Command::new("node");
    cmd.arg("tests/robot.mjs")
        .args(args)
        .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("web"))
        .env("CHROMIUM", chromium);
    if let Ok(dir) = std::env::var("PREFLAB_SCREENSHOTS") {
        cmd.env("SHOTS", std::path::absolute(dir).unwrap());
    }
    let out = cmd.output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "browser: {stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let r: Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(r["errors"], json!([]), "no page, console or HTTP error: {r}");
    r
}

fn triple(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".pkl"))
        .map(|e| (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).unwrap()))
        .collect();
    files.sort();
    assert_eq!(files.len(), 3, "{files:?}");
    files
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hopper_project_from_a_d4rl_file_and_uni_rlhf_labels_trains_and_evaluates_on_gymnasium() {
    if !common::python_has(&["gymnasium", "mujoco", "numpy", "mcap"], "the MuJoCo project") {
        return;
    }
    let work = tempfile::tempdir().unwrap();
    let w = |n: &str| work.path().join(n).to_str().unwrap().to_string();
    // The dataset, in D4RL's layout, named as D4RL names hopper files.
    common::preflab_ok(&[
        "dataset",
        "generate",
        "--env",
        "gym:Hopper-v4",
        "--policy",
        "random",
        "--steps",
        "4000",
        "--seed",
        "3",
        "--out",
        &w("hopper-random-v2.hdf5"),
    ]);
    // Oracle labels, written as Uni-RLHF writes crowd labels.
    common::preflab_ok(&[
        "labels",
        "teach",
        "--dataset",
        &w("hopper-random-v2.hdf5"),
        "--teacher",
        "oracle",
        "--queries",
        "240",
        "--len",
        "10",
        "--seed",
        "1",
        "--out",
        &w("oracle.jsonl"),
    ]);
    std::fs::create_dir_all(w("uni")).unwrap();
    common::preflab_ok(&[
        "labels",
        "export",
        "--format",
        "uni-rlhf",
        "--labels",
        &w("oracle.jsonl"),
        "--dataset",
        &w("hopper-random-v2.hdf5"),
        "--out",
        &w("uni"),
        "--env",
        "hopper-random-v2",
    ]);
    let files = triple(&work.path().join("uni"));

    let db = TestDb::sqlite();
    let store = Store::connect(&db.url).await.unwrap();
    let (_server, _, api) = server_and_researcher(&db, &store).await;

    // Upload: no environment chosen, the file name suggests gym:Hopper-v4.
    let file = std::fs::read(w("hopper-random-v2.hdf5")).unwrap();
    let (s, at, page) = api
        .form(
            "/projects/upload",
            &[
                ("name", None, b"Hopper crowd"),
                ("env", None, b""),
                ("segment_len", None, b"10"),
                ("labels_per_pair", None, b"1"),
                ("file", Some("hopper-random-v2.hdf5"), &file),
            ],
        )
        .await;
    assert_eq!(s, 200, "{page}");
    let pid: i64 = at.rsplit('/').next().unwrap().parse().unwrap_or_else(|_| panic!("{at}: {page}"));
    api.settle(pid, Duration::from_secs(120)).await;
    let project = api.get(&format!("/api/v1/projects/{pid}")).await;
    assert_eq!(project["env"], "gym:Hopper-v4", "{project}");

    // A wrong triple is refused with its reason: two files, then a label file of another dataset.
    let two: Vec<(&str, Option<&str>, &[u8])> =
        files[..2].iter().map(|(n, b)| ("files", Some(n.as_str()), b.as_slice())).collect();
    let (s, _, e) = api.form(&format!("/api/v1/projects/{pid}/labels/uni-rlhf"), &two).await;
    assert_eq!(s, 422, "{e}");
    assert!(e.contains("three files"), "{e}");

    // The crowd labels, as the uni-rlhf annotator's.
    let parts: Vec<(&str, Option<&str>, &[u8])> =
        files.iter().map(|(n, b)| ("files", Some(n.as_str()), b.as_slice())).collect();
    let (s, _, body) = api.form(&format!("/api/v1/projects/{pid}/labels/uni-rlhf"), &parts).await;
    assert_eq!(s, 202, "{body}");
    let queued: Value = serde_json::from_str(&body).unwrap();
    api.wait_done(queued["job"]["id"].as_i64().unwrap(), Duration::from_secs(60)).await;
    let labels = api.get(&format!("/api/v1/projects/{pid}/labels")).await;
    let labels = labels.as_array().unwrap();
    assert_eq!(labels.len(), 240, "every crowd label is in");
    let crowd = store.user_by_name("uni-rlhf").await.unwrap().expect("the uni-rlhf annotator exists");
    assert!(crowd.password_hash.is_none(), "nobody signs in as it");
    assert!(
        labels.iter().all(|l| l["annotator_id"] == crowd.id),
        "labels are uni-rlhf's, not the researcher's"
    );
    // The same triple again is the same labels: refused.
    let (s, _, e) = api.form(&format!("/api/v1/projects/{pid}/labels/uni-rlhf"), &parts).await;
    assert_eq!(s, 409, "{e}");

    // The annotator API draws hopper segments from qpos: capsules, a camera that follows.
    let (s, next) = api.call(reqwest::Method::POST, &format!("/api/v1/projects/{pid}/next"), None).await;
    assert_eq!(s, 200, "{next}");
    let left = &next["pair"]["left"];
    assert_eq!(left["frames"].as_array().unwrap().len(), 10, "{next}");
    let capsules = left["frames"][0].as_array().unwrap().iter().filter(|s| s["kind"] == "capsule").count();
    assert_eq!(capsules, 4, "torso, thigh, leg, foot: {}", left["frames"][0]);
    assert!(left["views"].as_array().is_some_and(|v| v.len() == 10), "per-frame views: {left}");

    // The annotator page draws it in Chromium: both clips play, robots and floor drawn.
    if let Some(chromium) = common::chromium() {
        let link = invite_link(&api, pid, "hopper-1").await;
        let r = robot(&chromium, &[&link, "hopper"]);
        eprintln!("hopper page: {r}");
        assert!(
            r["changes"].as_array().unwrap().iter().all(|c| c.as_u64() >= Some(2)),
            "the clips play: {r}"
        );
        assert!(r["ink"].as_f64().unwrap() > 0.02, "a robot and a floor are drawn, not a blank canvas: {r}");
        // The frame rate while playing is measured by `preflab bench views` (robot), not
        // asserted here: a timed check reads low whenever the machine is loaded.
    }

    // Reward from the crowd labels, relabel, DTR, evaluation on Gymnasium's hopper.
    let job = api.post(&format!("/api/v1/projects/{pid}/reward-versions"), json!({})).await;
    api.wait_done(job["id"].as_i64().unwrap(), Duration::from_secs(240)).await;
    api.settle(pid, Duration::from_secs(240)).await;
    let versions = api.get(&format!("/api/v1/projects/{pid}/reward-versions")).await;
    let v = versions.as_array().unwrap().last().unwrap().clone();
    assert!(v["heldout_accuracy"].as_f64().unwrap() >= 0.65, "the oracle's labels are learnt: {v}");
    let job = api
        .post(
            &format!("/api/v1/projects/{pid}/relabels"),
            json!({"reward_version_id": v["id"], "normalization": "ensemble"}),
        )
        .await;
    let done = api.wait_done(job["id"].as_i64().unwrap(), Duration::from_secs(120)).await;
    let relabel_id = done["result"]["relabel_id"].as_i64().unwrap();
    let tiny = json!({"embed_dim": 16, "n_layer": 1, "n_head": 2, "n_inner": 32, "context_len": 4, "batch_size": 8,
        "critic_hidden": 16, "critic_depth": 2});
    let run = api
        .post(
            &format!("/api/v1/projects/{pid}/runs"),
            json!({"algo": "dtr", "relabel_id": relabel_id, "steps": 30, "seed": 1, "eval_every": 30,
                "eval_episodes": 1, "config": tiny}),
        )
        .await;
    let run_id = run["id"].as_i64().unwrap();
    api.wait_done(run["job_id"].as_i64().unwrap(), Duration::from_secs(300)).await;
    let view = api.get(&format!("/api/v1/runs/{run_id}")).await;
    let last = &view["summary"]["last"];
    assert!(last["normalized_score_mean"].is_number(), "scored against D4RL's hopper references: {view}");
    let ev = api.post(&format!("/api/v1/runs/{run_id}/evaluations"), json!({"episodes": 2, "seed": 5})).await;
    api.wait_done(ev["job_id"].as_i64().unwrap(), Duration::from_secs(120)).await;
    let ev_view = api.get(&format!("/api/v1/evaluations/{}", ev["id"])).await;
    let report: Value = serde_json::from_str(ev_view["evaluation"]["report_json"].as_str().unwrap()).unwrap();
    assert_eq!(report["env"], "gym:Hopper-v4", "{ev_view}");
    assert_eq!(report["results"][0]["mcap"], "episode-0000.mcap", "{report}");
    assert!(ev_view["lineage"]["relabel"]["pearson_with_ground_truth"].as_f64().unwrap() > 0.5, "{ev_view}");

    // The stitching inspector places the hopper's states on (forward velocity, torso height):
    // the rollouts' paths start at Gymnasium's standing pose; the dataset's pieces are there.
    let pic = api.get(&format!("/api/v1/projects/{pid}/stitching?evaluations={}", ev["id"])).await;
    assert_eq!(pic["plane"]["axes"], json!(["forward velocity", "torso height"]), "{pic}");
    let eps = pic["runs"][0]["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), 2);
    assert!(!pic["dataset"].as_array().unwrap().is_empty(), "{pic}");
    for e in eps {
        let start = &e["points"][0];
        let height = start[1].as_f64().unwrap();
        assert!((height - 1.25).abs() < 0.01, "an episode starts standing (z = 1.25 ± reset noise): {e}");
    }
}

/// Issue 25: a project on a Gymnasium environment that has no vector drawing
/// (`gym:Pendulum-v1`) is drawn from its renderer's pictures, in the annotator's page and in
/// an evaluation's replay, in Chromium: the API serves one picture a frame, both clips play,
/// the replay plays, and every canvas holds a drawing (not white). A DTR run on the file's own
/// reward gives the evaluation.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pendulum_project_is_drawn_from_its_renderers_pictures_in_chromium() {
    if !common::python_has(&["gymnasium", "pygame", "numpy"], "the picture-drawn project") {
        return;
    }
    let Some(chromium) = common::chromium() else { return };
    let work = tempfile::tempdir().unwrap();
    let file = work.path().join("pendulum-v1-random.hdf5");
    common::preflab_ok(&[
        "dataset",
        "generate",
        "--env",
        "gym:Pendulum-v1",
        "--policy",
        "random",
        "--steps",
        "1000",
        "--seed",
        "4",
        "--out",
        file.to_str().unwrap(),
    ]);
    let db = TestDb::sqlite();
    let store = Store::connect(&db.url).await.unwrap();
    let (_server, started, api) = server_and_researcher(&db, &store).await;
    let bytes = std::fs::read(&file).unwrap();
    let (s, at, page) = api
        .form(
            "/projects/upload",
            &[
                ("name", None, b"Pendulum pictures"),
                ("env", None, b"gym:Pendulum-v1"),
                ("segment_len", None, b"12"),
                ("labels_per_pair", None, b"1"),
                ("file", Some("pendulum-v1-random.hdf5"), &bytes),
            ],
        )
        .await;
    assert_eq!(s, 200, "{page}");
    let pid: i64 = at.rsplit('/').next().unwrap().parse().unwrap_or_else(|_| panic!("{at}: {page}"));
    api.settle(pid, Duration::from_secs(120)).await;
    assert_eq!(api.get(&format!("/api/v1/projects/{pid}")).await["env"], "gym:Pendulum-v1");

    // The API's segments: one PNG picture a frame.
    let (s, next) = api.call(reqwest::Method::POST, &format!("/api/v1/projects/{pid}/next"), None).await;
    assert_eq!(s, 200, "{next}");
    let frames = next["pair"]["left"]["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 12, "{next}");
    for f in frames {
        let shapes = f.as_array().unwrap();
        assert_eq!(shapes.len(), 1, "{f}");
        assert_eq!(shapes[0]["kind"], "image", "{f}");
        assert!(shapes[0]["png"].as_str().unwrap().starts_with("data:image/png;base64,"), "{f}");
    }

    // A finished run and an evaluation of it, for the replay page.
    let tiny = json!({"embed_dim": 16, "n_layer": 1, "n_head": 2, "n_inner": 32, "context_len": 4, "batch_size": 8,
        "critic_hidden": 16, "critic_depth": 2});
    let run = api
        .post(
            &format!("/api/v1/projects/{pid}/runs"),
            json!({"algo": "dtr", "reward": "ground-truth", "steps": 20, "seed": 1, "eval_every": 20,
                "eval_episodes": 1, "config": tiny}),
        )
        .await;
    api.wait_done(run["job_id"].as_i64().unwrap(), Duration::from_secs(300)).await;
    let ev =
        api.post(&format!("/api/v1/runs/{}/evaluations", run["id"]), json!({"episodes": 1, "seed": 5})).await;
    api.wait_done(ev["job_id"].as_i64().unwrap(), Duration::from_secs(120)).await;
    // Pendulum-v1 has no reference scores: the runs table shows returns, and says so (it
    // showed "-" for every run of such a project).
    let (_, dashboard) = api.bytes(&format!("/projects/{pid}")).await;
    let dashboard = String::from_utf8(dashboard).unwrap();
    assert!(dashboard.contains("return -"), "the runs table's scores are returns: {dashboard}");

    let link = invite_link(&api, pid, "pendulum-1").await;
    let eval_id = ev["id"].to_string();
    let signin = started["admin_link"].as_str().unwrap();
    let r = robot(&chromium, &[&link, "pendulum", signin, &eval_id]);
    eprintln!("pendulum pages: {r}");
    assert!(r["changes"].as_array().unwrap().iter().all(|c| c.as_u64() >= Some(2)), "the clips play: {r}");
    // The renderer's pendulum (a red rod on white, its axle) covers a few percent of a canvas.
    assert!(r["ink"].as_f64().unwrap() > 0.01, "a picture is drawn, not a blank canvas: {r}");
    assert!(r["replay"]["changes"].as_u64() >= Some(2), "the replay plays: {r}");
    assert!(r["replay"]["ink"].as_f64().unwrap() > 0.01, "the replay draws its pictures: {r}");
}
