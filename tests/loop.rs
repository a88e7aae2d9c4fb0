//! The loop inside the app, over HTTP against `preflab serve` children (issue 10): a simulated
//! crowd (an oracle teacher answering through the JSON API, three annotators, k = 2) labels
//! until the reward retrains on its own twice, then the researcher relabels, trains a DTR run,
//! evaluates it and fetches every download, which are checked by their real readers (the
//! bundle by scripts/bundle_forward.py, MCAP by the `mcap` reader, HDF5 by h5py). The same loop
//! runs with the job worker in the server on SQLite and with `preflab worker` beside
//! `preflab serve --no-worker` on PostgreSQL. A run killed with the server (kill -9) resumes
//! from its checkpoint on the same losses; a cancelled run stops and says so; SIGTERM hands
//! the running job back to the queue and the next server finishes it.

mod common;

use common::app::TestDb;
use common::http::Api;
use preflab::app::{random_token, token_hash};
use preflab::data::Dataset;
use preflab::store::{Role, Store};
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A `preflab serve` (or `preflab worker`) child, killed when dropped.
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn serve(db: &TestDb, worker: bool) -> (Proc, String) {
    let (child, started) = common::app::serve(db, if worker { &[] } else { &["--no-worker"] });
    (Proc(child), started["url"].as_str().unwrap().to_string())
}

fn worker(db: &TestDb) -> Proc {
    let child = Command::new(env!("CARGO_BIN_EXE_preflab"))
        .args(["worker", "--database-url", &db.url, "--data-dir"])
        .arg(db.dir.path())
        .env("PREFLAB_LOG", "warn")
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    Proc(child)
}

/// A researcher's view of the API (a bearer token), and annotators' (session cookies).
async fn researcher(store: &Store, http: &reqwest::Client, url: &str) -> Api {
    let name = format!("researcher-{}", &random_token()[..6]);
    let user = store.create_user(&name, Role::Researcher, None).await.unwrap();
    let token = format!("pfl_{}", random_token());
    store.create_api_token(user.id, "test", &token_hash(&token)).await.unwrap();
    Api { http: http.clone(), url: url.to_string(), token }
}

/// The crowd: annotators with sessions, answering as the oracle teacher does (the segment
/// with the larger true return; equal returns are equal), through `next` and `labels`.
struct Crowd {
    people: Vec<(String, String)>,
    ds: Dataset,
    labeled: usize,
}

impl Crowd {
    async fn join(store: &Store, pid: i64, n: usize, ds: Dataset) -> Crowd {
        let mut people = Vec::new();
        for i in 0..n {
            let invite = random_token();
            store.create_invite(pid, "crowd", &token_hash(&invite), 500).await.unwrap();
            let u = store.join_invite(&token_hash(&invite), Some(&format!("w{i}"))).await.unwrap().unwrap();
            let (token, csrf) = (random_token(), random_token());
            store.create_session(&token_hash(&token), u.id, &csrf, 3_600_000).await.unwrap();
            people.push((format!("preflab_session={token}"), csrf));
        }
        Crowd { people, ds, labeled: 0 }
    }

    /// One label from annotator `who`; false when there is no pair for them.
    async fn label(&mut self, api: &Api, store: &Store, pid: i64, who: usize) -> bool {
        let (cookie, csrf) = &self.people[who];
        let r = api
            .http
            .post(format!("{}/api/v1/projects/{pid}/next", api.url))
            .header("cookie", cookie)
            .header("x-csrf-token", csrf)
            .send()
            .await
            .unwrap();
        let next: Value = r.json().await.unwrap();
        let Some(pair) = next["pair"].as_object() else { return false };
        // What the page showed on the left, from the lease (the oracle knows the segments).
        let lease = store.lease(pair["lease_id"].as_i64().unwrap()).await.unwrap();
        let rewards = self.ds.rewards.as_ref().unwrap();
        let ret = |(s, l): (i64, i64)| {
            rewards[s as usize..(s + l) as usize].iter().map(|r| f64::from(*r)).sum::<f64>()
        };
        let (ra, rb) = (ret(lease.pair.a), ret(lease.pair.b));
        let b_better = rb > ra;
        let choice = if (ra - rb).abs() < 1e-9 {
            "equal"
        } else if b_better == (lease.shown == preflab::store::Shown::BLeft) {
            "left"
        } else {
            "right"
        };
        let body = json!({"pair_id": pair["pair_id"], "choice": choice, "response_ms": 900,
            "idempotency_key": format!("{csrf}-{}", pair["pair_id"])});
        let r = api
            .http
            .post(format!("{}/api/v1/labels", api.url))
            .header("cookie", cookie)
            .header("x-csrf-token", csrf)
            .json(&body)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "submit: {}", r.text().await.unwrap());
        let got: Value = r.json().await.unwrap();
        let want_y = if choice == "equal" {
            0.5
        } else if b_better {
            1.0
        } else {
            0.0
        };
        assert_eq!(got["y"].as_f64(), Some(want_y), "y follows the shown order");
        self.labeled += 1;
        true
    }

    /// Labels round-robin until `n` labels in all (or nobody has work).
    async fn label_until(&mut self, api: &Api, store: &Store, pid: i64, n: usize) {
        let (mut idle, mut turn) = (0, 0);
        while self.labeled < n && idle < self.people.len() {
            let who = turn % self.people.len();
            turn += 1;
            if self.label(api, store, pid, who).await {
                idle = 0;
            } else {
                idle += 1;
            }
        }
    }
}

fn project_request(name: &str, retrain_every: i64) -> Value {
    json!({"name": name, "env": "point-maze-umaze-dense",
        "source": {"kind": "generate", "policy": "medium-replay", "steps": 3000, "seed": 1},
        "segment_len": 20, "labels_per_pair": 2, "gold_share": 0.0, "repeat_share": 0.0, "practice_pairs": 0,
        "initial_pairs": 30, "gold_pairs": 0, "sampler": "disagreement", "retrain_every": retrain_every})
}

/// A project made through the API and prepared by the worker; (id, its dataset file).
async fn new_project(api: &Api, store: &Store, data_dir: &Path, req: Value) -> (i64, PathBuf) {
    let created = api.post("/api/v1/projects", req).await;
    api.wait_done(created["job_id"].as_i64().unwrap(), Duration::from_secs(120)).await;
    let pid = created["project"]["id"].as_i64().unwrap();
    let p = store.project(pid).await.unwrap();
    let path = data_dir.join(store.dataset(p.dataset_id.unwrap()).await.unwrap().path);
    (pid, path)
}

/// A tiny DTR that trains in seconds; argmax selection so that bundle_forward.py can replay it.
fn tiny_dtr() -> Value {
    json!({"embed_dim": 16, "n_layer": 1, "n_head": 2, "n_inner": 32, "context_len": 4, "batch_size": 8,
        "critic_hidden": 16, "critic_depth": 2, "selection": "argmax"})
}

fn untar(bytes: &[u8], into: &Path) {
    tar::Archive::new(bytes).unpack(into).unwrap();
}

fn python(code: &str) -> Value {
    let out = Command::new(common::python()).args(["-c", code]).output().unwrap();
    assert!(out.status.success(), "python: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

async fn versions(api: &Api, path: &str) -> Vec<Value> {
    api.get(path).await.as_array().unwrap().clone()
}

async fn whole_loop(db: TestDb, separate_worker: bool) {
    let peers = common::python_has(&["h5py", "mcap", "safetensors", "numpy"], "the loop's downloads");
    let store = Store::connect(&db.url).await.unwrap();
    let (_server, url) = serve(&db, !separate_worker);
    let _worker = separate_worker.then(|| worker(&db));
    let http = reqwest::Client::builder().timeout(Duration::from_secs(60)).build().unwrap();
    let api = researcher(&store, &http, &url).await;
    let data_dir = db.dir.path().canonicalize().unwrap();

    let (pid, ds_path) = new_project(&api, &store, &data_dir, project_request("loop", 60)).await;
    let (empty, _) = new_project(&api, &store, &data_dir, project_request("empty", 0)).await;
    // Named errors on a project without labels; nothing is written.
    let (s, e) =
        api.call(reqwest::Method::POST, &format!("/api/v1/projects/{empty}/reward-versions"), None).await;
    assert_eq!(s, 422, "{e}");
    assert!(e["error"].as_str().unwrap().contains("no labels"), "{e}");
    let (s, e) = api
        .call(
            reqwest::Method::POST,
            &format!("/api/v1/projects/{empty}/runs"),
            Some(json!({"algo": "dtr", "steps": 10})),
        )
        .await;
    assert_eq!(s, 422, "{e}");
    assert!(e["error"].as_str().unwrap().contains("no labels"), "{e}");
    assert_eq!(api.get(&format!("/api/v1/projects/{empty}/runs")).await, json!([]));
    // Issue 23: no answer names where the server keeps its data, and a refused export leaves
    // no folder behind.
    let r = http
        .get(format!("{url}/projects/{empty}/export/uni-rlhf/human_label"))
        .bearer_auth(&api.token)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 409);
    let text = r.text().await.unwrap();
    assert!(
        text.contains("no answered query labels") && !text.contains(&*data_dir.to_string_lossy()),
        "{text}"
    );
    let scratch = data_dir.join("tmp");
    assert!(
        !scratch.exists() || std::fs::read_dir(&scratch).unwrap().next().is_none(),
        "the refused export left a folder"
    );

    // The crowd labels; the reward retrains every 60 labels by itself.
    let ds = preflab::data::load(&ds_path).unwrap();
    let mut crowd = Crowd::join(&store, pid, 3, ds).await;
    let versions_path = format!("/api/v1/projects/{pid}/reward-versions");
    let t0 = Instant::now();
    let mut target = 60;
    loop {
        crowd.label_until(&api, &store, pid, target).await;
        // Wait for the version these labels started (so the next refill can use it).
        let want = target / 60;
        while versions(&api, &versions_path).await.len() < want.min(2) {
            let jobs = api.get(&format!("/api/v1/projects/{pid}/jobs")).await;
            let failed = jobs.as_array().unwrap().iter().find(|j| j["status"] == "failed").cloned();
            if t0.elapsed() > Duration::from_secs(240) || failed.is_some() {
                panic!("no reward version {want} after {} labels; jobs: {jobs:#}", crowd.labeled);
            }
            tokio::time::sleep(Duration::from_millis(300)).await;
        }
        let pairs = api.get(&format!("/api/v1/projects/{pid}/pairs")).await;
        let refilled = pairs
            .as_array()
            .unwrap()
            .iter()
            .any(|p| p["sampler"].as_str().is_some_and(|s| s.starts_with("disagreement@v")));
        if versions(&api, &versions_path).await.len() >= 2 && refilled {
            break;
        }
        assert!(crowd.labeled < 600, "no disagreement refill after {} labels", crowd.labeled);
        target += 60;
    }
    let vs = versions(&api, &versions_path).await;
    let (v1, v2) = (&vs[0], &vs[1]);
    assert_eq!((v1["version"].as_i64(), v2["version"].as_i64()), (Some(1), Some(2)));
    // Automatic retraining trains from scratch (faster, as accurate: `bench finetune`).
    assert_eq!((v1["mode"].as_str(), v2["mode"].as_str()), (Some("scratch"), Some("scratch")), "{v2}");
    assert_eq!(v2["parent_id"], Value::Null);
    for v in [v1, v2] {
        assert!(v["heldout_pairs"].as_i64().unwrap() > 0, "{v}");
        let acc = v["heldout_accuracy"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&acc), "{v}");
        assert!(v["label_count"].as_i64().unwrap() >= 60, "{v}");
    }
    assert!(v2["label_count"].as_i64() > v1["label_count"].as_i64());
    // The oracle's labels are learnable: the newest version fits them and is no worse than
    // chance on its held-out pairs. (About 12 pairs here: at a true accuracy of 0.8, 7 of 12 or
    // fewer happens 7% of the time, so a bar of 0.6 failed runs at random; 5 of 12 or fewer,
    // under this bar, happens 0.4% of the time.)
    let newest = vs.last().unwrap();
    assert!(newest["train_accuracy"].as_f64().unwrap() >= 0.9, "{newest}");
    assert!(newest["heldout_accuracy"].as_f64().unwrap() >= 0.5, "{newest}");
    // A fine-tune when asked for: the newest version continued on the labels since (asked
    // once no retraining runs and some labels are new, short of the next threshold).
    let base = loop {
        api.settle(pid, Duration::from_secs(240)).await;
        let latest = versions(&api, &versions_path).await.last().unwrap().clone();
        let since = crowd.labeled as i64 - latest["label_count"].as_i64().unwrap();
        if (1..40).contains(&since) {
            break latest;
        }
        crowd.label_until(&api, &store, pid, crowd.labeled + 1).await;
    };
    // (A label that leaves its pair's aggregated target as it was is nothing new to learn:
    // label once more until a pair changed.)
    for tries in 0.. {
        let job = api.post(&versions_path, json!({"from_scratch": false})).await;
        let done = api.wait_job(job["id"].as_i64().unwrap(), Duration::from_secs(240)).await;
        if done["status"] == "done" {
            break;
        }
        assert!(tries < 15 && done["error"].as_str().is_some_and(|e| e.contains("no new labels")), "{done}");
        crowd.label_until(&api, &store, pid, crowd.labeled + 1).await;
    }
    let tuned = versions(&api, &versions_path).await.last().unwrap().clone();
    assert_eq!(tuned["mode"], "fine-tune", "{tuned}");
    assert_eq!(tuned["parent_id"], base["id"], "it continues the newest: {tuned}");

    // Bad input: another project's reward version, an unknown config field.
    let (s, e) = api
        .call(
            reqwest::Method::POST,
            &format!("/api/v1/projects/{empty}/relabels"),
            Some(json!({"reward_version_id": v2["id"]})),
        )
        .await;
    assert_eq!(s, 404, "{e}");
    assert!(e["error"].as_str().unwrap().contains("not found in project"), "{e}");

    // Relabel with v2, ensemble normalization.
    let job = api
        .post(
            &format!("/api/v1/projects/{pid}/relabels"),
            json!({"reward_version_id": v2["id"], "normalization": "ensemble"}),
        )
        .await;
    let done = api.wait_done(job["id"].as_i64().unwrap(), Duration::from_secs(120)).await;
    let relabel_id = done["result"]["relabel_id"].as_i64().unwrap();
    // The same reward and normalization again: refused, naming the file there is.
    let (s, e) = api
        .call(
            reqwest::Method::POST,
            &format!("/api/v1/projects/{pid}/relabels"),
            Some(json!({"reward_version_id": v2["id"], "normalization": "ensemble"})),
        )
        .await;
    assert_eq!(s, 409, "{e}");
    assert!(
        e["error"].as_str().unwrap().contains(&format!("relabeled dataset {relabel_id} already holds")),
        "{e}"
    );

    let mut cfg = tiny_dtr();
    cfg["embed_dimm"] = 3.into();
    let launch = |config: Value| {
        json!({"algo": "dtr", "relabel_id": relabel_id, "steps": 40, "seed": 1,
        "eval_every": 20, "eval_episodes": 1, "checkpoint_every": 10, "config": config})
    };
    let (s, e) =
        api.call(reqwest::Method::POST, &format!("/api/v1/projects/{pid}/runs"), Some(launch(cfg))).await;
    assert_eq!(s, 422, "{e}");
    assert!(e["error"].as_str().unwrap().contains("embed_dimm"), "{e}");
    // A size is an allocation: a network too large for the server is refused up front.
    let mut huge = tiny_dtr();
    huge["embed_dim"] = 1_000_000_000.into();
    let (s, e) =
        api.call(reqwest::Method::POST, &format!("/api/v1/projects/{pid}/runs"), Some(launch(huge))).await;
    assert_eq!(s, 422, "{e}");
    // (Its training memory is estimated before any field's own limit is looked at.)
    let e = e["error"].as_str().unwrap();
    assert!(e.contains("embed_dim 1000000000") && e.contains("GiB to train"), "{e}");
    assert_eq!(
        api.get(&format!("/api/v1/projects/{pid}/runs")).await,
        json!([]),
        "a refused launch writes nothing"
    );

    // A short DTR run, launched through the API.
    let run = api.post(&format!("/api/v1/projects/{pid}/runs"), launch(tiny_dtr())).await;
    let run_id = run["id"].as_i64().unwrap();
    api.wait_done(run["job_id"].as_i64().unwrap(), Duration::from_secs(300)).await;
    let view = api.get(&format!("/api/v1/runs/{run_id}")).await;
    assert_eq!(view["summary"]["steps"], 40, "{view}");
    assert!(view["summary"]["last"]["normalized_score_mean"].is_number(), "{view}");
    assert_eq!(view["summary"]["out"], view["path"], "the summary names the run's folder in the data folder");

    // Evaluate with MCAP.
    let ev = api.post(&format!("/api/v1/runs/{run_id}/evaluations"), json!({"episodes": 2, "seed": 5})).await;
    api.wait_done(ev["job_id"].as_i64().unwrap(), Duration::from_secs(120)).await;
    let ev_id = ev["id"].as_i64().unwrap();

    // Every download, with its lineage card.
    let out = tempfile::tempdir().unwrap();
    let (h, bundle) = api.bytes(&format!("/api/v1/runs/{run_id}/bundle")).await;
    assert!(h["content-disposition"].to_str().unwrap().contains(&format!("run-{run_id}-policy.tar")));
    untar(&bundle, out.path());
    let bundle_dir = out.path().join(format!("run-{run_id}-policy"));
    let card: Value =
        serde_json::from_str(&std::fs::read_to_string(bundle_dir.join("lineage.json")).unwrap()).unwrap();
    let sha = preflab::data::sha256_file(&ds_path).unwrap();
    assert_eq!(card["dataset"]["sha256"], sha.as_str(), "{card}");
    assert_eq!(card["reward_version"]["version"], 2);
    assert_eq!(card["reward_version"]["heldout_accuracy"], v2["heldout_accuracy"]);
    assert_eq!(card["reward_version"]["labels"]["count"], v2["label_count"]);
    assert_eq!(card["reward_version"]["labels"]["sha256"], v2["labels_sha256"]);
    assert_eq!(card["normalization"], "ensemble");
    assert_eq!(card["run"]["config"]["embed_dim"], 16);
    assert_eq!(card["scores"]["last"], view["summary"]["last"]);
    assert_eq!(card["preflab_version"], env!("CARGO_PKG_VERSION"));
    let policy: Value =
        serde_json::from_str(&std::fs::read_to_string(bundle_dir.join("policy.json")).unwrap()).unwrap();
    assert_eq!(policy["lineage"]["reward_version"], 2);

    let (_, mcap) = api.bytes(&format!("/api/v1/evaluations/{ev_id}/download")).await;
    untar(&mcap, out.path());
    let mcap_dir = out.path().join(format!("evaluation-{ev_id}"));
    let ev_card: Value =
        serde_json::from_str(&std::fs::read_to_string(mcap_dir.join("lineage.json")).unwrap()).unwrap();
    assert_eq!(ev_card["evaluation"]["episodes"], 2);
    assert!(mcap_dir.join("episode-0001.mcap").exists());
    let bytes = std::fs::read(mcap_dir.join("episode-0001.mcap")).unwrap();
    let has = |s: &str| bytes.windows(s.len()).any(|w| w == s.as_bytes());
    assert!(has(&format!("run {run_id} (")), "the rollout's metadata names the run");
    assert!(!has(&data_dir.to_string_lossy()), "the rollout's metadata holds the server's path");

    let metrics = data_dir.join(format!("projects/{pid}/runs/run-{run_id}/metrics.jsonl"));
    views_answer(&api, &crowd, pid, run_id, ev_id, v2, &mcap_dir, &metrics).await;
    let mut again = launch(tiny_dtr());
    (again["seed"], again["name"]) = (2.into(), "seed two".into());
    let second = api.post(&format!("/api/v1/projects/{pid}/runs"), again).await;
    api.wait_done(second["job_id"].as_i64().unwrap(), Duration::from_secs(300)).await;
    workspace_pages(&api, pid, empty, run_id, second["id"].as_i64().unwrap(), ev_id, relabel_id, v2).await;

    let (_, reward_tar) = api.bytes(&format!("/api/v1/reward-versions/{}/download", v2["id"])).await;
    untar(&reward_tar, out.path());
    let labels_file = out.path().join("reward-v2/labels.jsonl");
    assert_eq!(preflab::data::sha256_file(&labels_file).unwrap(), v2["labels_sha256"].as_str().unwrap());
    assert!(out.path().join("reward-v2/model/members.safetensors").exists());

    let (_, hdf5) = api.bytes(&format!("/api/v1/relabels/{relabel_id}/download")).await;
    let hdf5_path = out.path().join("relabeled.hdf5");
    std::fs::write(&hdf5_path, &hdf5).unwrap();
    // The policy learned from this very file.
    let relabeled_sha = preflab::data::sha256_file(&hdf5_path).unwrap();
    assert_eq!(policy["lineage"]["dataset_sha256"], relabeled_sha.as_str());
    let relabeled = preflab::data::load(&hdf5_path).unwrap();
    assert_eq!(relabeled.len(), crowd.ds.len());

    let (_, jsonl) = api.bytes(&format!("/projects/{pid}/export/labels.jsonl")).await;
    assert_eq!(String::from_utf8(jsonl).unwrap().lines().count(), crowd.labeled);

    if peers {
        let line = common::run_script(
            "bundle_forward.py",
            &[
                "--bundle",
                bundle_dir.to_str().unwrap(),
                "--mcap",
                mcap_dir.join("episode-0000.mcap").to_str().unwrap(),
            ],
        );
        let r: Value = serde_json::from_str(line.trim()).unwrap();
        assert!(r["max_abs_diff"].as_f64().unwrap() < 1e-5, "NumPy and preflab disagree: {r}");
        let got = python(&format!(
            r#"
import json, h5py
from mcap.reader import make_reader
with open({m:?}, "rb") as f:
    steps = sum(1 for _ in make_reader(f).iter_messages(topics=["/rollout/step"]))
with h5py.File({h:?}, "r") as f:
    lineage = f["metadata"].attrs.get("preflab_lineage")
    if lineage is None:
        lineage = f["metadata/preflab_lineage"][()]
    if isinstance(lineage, bytes):
        lineage = lineage.decode()
    out = dict(steps=steps, rows=int(f["rewards"].shape[0]), gt=list(f["infos/ground_truth_rewards"].shape),
               lineage=json.loads(lineage))
print(json.dumps(out))
"#,
            m = mcap_dir.join("episode-0000.mcap").display().to_string(),
            h = hdf5_path.display().to_string()
        ));
        assert!(got["steps"].as_u64().unwrap() > 0, "{got}");
        assert_eq!(got["rows"].as_u64().unwrap() as usize, crowd.ds.len());
        // The environment's reward beside the learned one, shaped as `rewards` is: (N,).
        assert_eq!(got["gt"], serde_json::json!([crowd.ds.len()]), "{got}");
        assert_eq!(got["lineage"]["reward_version"]["version"], 2);
    }
}

/// The researcher's views over the API: an episode's MCAP in ranges (206, the file's own
/// bytes; 404 to an annotator and for a name the index does not list), the live stream's
/// snapshot and its resumption, the bias map, "label here" and the stitching paths.
#[allow(clippy::too_many_arguments)]
async fn views_answer(
    api: &Api,
    crowd: &Crowd,
    pid: i64,
    run_id: i64,
    ev_id: i64,
    v2: &Value,
    mcap_dir: &Path,
    metrics: &Path,
) {
    let file = std::fs::read(mcap_dir.join("episode-0001.mcap")).unwrap();
    let url = format!("{}/evaluations/{ev_id}/episodes/episode-0001.mcap", api.url);
    let r = api.http.get(&url).bearer_auth(&api.token).header("range", "bytes=8-99").send().await.unwrap();
    assert_eq!(r.status(), 206);
    assert_eq!(r.headers()["content-range"], format!("bytes 8-99/{}", file.len()).as_str());
    assert_eq!(r.bytes().await.unwrap().as_ref(), &file[8..100], "the range is the file's own bytes");
    let tail = api.http.get(&url).bearer_auth(&api.token).header("range", "bytes=-16").send().await.unwrap();
    assert_eq!(tail.status(), 206);
    assert_eq!(
        tail.bytes().await.unwrap().as_ref(),
        &file[file.len() - 16..],
        "the footer, as readers ask for it"
    );
    let (cookie, _) = &crowd.people[0];
    // An annotator is refused for the role, before anything is looked up: the answer is the
    // same for an evaluation that does not exist.
    let annotator = api.http.get(&url).header("cookie", cookie).send().await.unwrap();
    assert_eq!(annotator.status(), 403);
    let said = annotator.text().await.unwrap();
    let none = api
        .http
        .get(format!("{}/evaluations/999999/episodes/x.mcap", api.url))
        .header("cookie", cookie)
        .send()
        .await
        .unwrap();
    assert_eq!(
        (none.status().as_u16(), none.text().await.unwrap()),
        (403, said),
        "an annotator learns nothing of evaluations"
    );
    for bad in ["..%2Fpreflab.db", "index.json", "episode-9999.mcap"] {
        let (s, e) =
            api.call(reqwest::Method::GET, &format!("/evaluations/{ev_id}/episodes/{bad}"), None).await;
        assert_eq!(s, 404, "{bad}: {e}");
    }

    // The live stream: a snapshot with the run's whole log, then (resumed with its id) nothing
    // already seen.
    let events = format!("{}/api/v1/projects/{pid}/events?run={run_id}", api.url);
    let mut r = api.http.get(&events).bearer_auth(&api.token).send().await.unwrap();
    assert_eq!(r.headers()["content-type"], "text/event-stream");
    let mut text = String::new();
    while !text.contains("\n\n") {
        let chunk = tokio::time::timeout(Duration::from_secs(10), r.chunk()).await.unwrap().unwrap().unwrap();
        text += &String::from_utf8_lossy(&chunk);
    }
    let field = |name: &str| {
        text.lines().find_map(|l| l.strip_prefix(&format!("{name}:"))).map(|v| v.trim().to_string()).unwrap()
    };
    assert_eq!(field("event"), "snapshot");
    let snap: Value = serde_json::from_str(&field("data")).unwrap();
    let log = std::fs::read_to_string(metrics).unwrap();
    let records = snap["metrics"]["records"].as_array().unwrap();
    assert_eq!(records.len(), log.lines().count(), "the whole metrics log");
    let run = snap["runs"].as_array().unwrap().iter().find(|x| x["id"] == run_id).unwrap();
    assert_eq!(run["status"], "done");
    assert_eq!(run["evals"].as_array().unwrap().len(), 2, "evaluations at steps 20 and 40: {run}");
    assert!(snap["reward_versions"].as_array().unwrap().len() >= 2);
    let mut again = api
        .http
        .get(&events)
        .bearer_auth(&api.token)
        .header("last-event-id", field("id"))
        .send()
        .await
        .unwrap();
    let quiet = tokio::time::timeout(Duration::from_millis(1500), again.chunk()).await;
    assert!(quiet.is_err(), "a resumed stream repeats nothing: {quiet:?}");
    let stale =
        api.http.get(&events).bearer_auth(&api.token).header("last-event-id", "1.999").send().await.unwrap();
    let mut text = String::new();
    let mut stale = stale;
    while !text.contains("\n\n") {
        let chunk =
            tokio::time::timeout(Duration::from_secs(10), stale.chunk()).await.unwrap().unwrap().unwrap();
        text += &String::from_utf8_lossy(&chunk);
    }
    assert!(
        text.contains("event: snapshot") || text.contains("event:snapshot"),
        "an unknown id gets a snapshot: {text}"
    );

    // The bias map of v2 on the maze, and "label here".
    let map = api.get(&format!("/api/v1/reward-versions/{}/map", v2["id"])).await;
    let grid = map["grid"].as_u64().unwrap() as usize;
    assert_eq!(map["count"].as_array().unwrap().len(), grid * grid);
    let rows: u64 = map["count"].as_array().unwrap().iter().map(|c| c.as_u64().unwrap()).sum();
    assert_eq!(rows as usize, crowd.ds.len(), "every maze state falls on the floor");
    assert_eq!(map["layers"].as_array().unwrap().len(), 3);
    assert!(map["truth"].is_array(), "a generated dataset has its true reward");
    let (s, e) = api
        .call(reqwest::Method::GET, &format!("/api/v1/reward-versions/{}/map?grid=100000", v2["id"]), None)
        .await;
    assert_eq!(s, 422, "{e}");
    // Issue 23: a crowd asking for one new grid at once gets one computation, every answer
    // whole and the same (they raced on one temp file and each computed the map before).
    let url = format!("/api/v1/reward-versions/{}/map?grid=9", v2["id"]);
    let answers = futures_util::future::join_all((0..16).map(|_| api.get(&url))).await;
    assert!(answers.iter().all(|a| a == &answers[0] && a["grid"] == 9), "{:?}", answers[0]);
    let here = api
        .post(&format!("/api/v1/reward-versions/{}/label-here", v2["id"]), json!({"cells": 5, "pairs": 7}))
        .await;
    assert_eq!(here["pairs_added"], 7, "{here}");
    assert_eq!(here["cells"].as_array().unwrap().len(), 5);
    let (s, e) = api
        .call(
            reqwest::Method::POST,
            &format!("/api/v1/reward-versions/{}/label-here", v2["id"]),
            Some(json!({"pairs": 0})),
        )
        .await;
    assert_eq!(s, 422, "{e}");

    // The stitching inspector's paths.
    let pic = api.get(&format!("/api/v1/projects/{pid}/stitching?evaluations={ev_id}")).await;
    let eps = pic["runs"][0]["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), 2);
    assert!(eps.iter().all(|e| e["points"].as_array().unwrap().len() > 1), "{pic}");
    assert!(!pic["dataset"].as_array().unwrap().is_empty());
    let (s, e) = api
        .call(reqwest::Method::GET, &format!("/api/v1/projects/{pid}/stitching?evaluations=x"), None)
        .await;
    assert_eq!(s, 400, "{e}");
}

/// The researcher's workspace pages (issue 25): the run's home, the comparison of two runs by
/// what differs, and the label browser with its filters and player.
#[allow(clippy::too_many_arguments)]
async fn workspace_pages(
    api: &Api,
    pid: i64,
    other: i64,
    run_id: i64,
    second: i64,
    ev_id: i64,
    relabel_id: i64,
    v2: &Value,
) {
    let page = |path: String| async move {
        let (s, v) = api.call(reqwest::Method::GET, &path, None).await;
        (s, v.as_str().map(str::to_string).unwrap_or_else(|| v.to_string()))
    };
    // The run's home: lineage, settings, the learner's config, every evaluation with its seed,
    // episodes and standard error, Evaluate and the downloads.
    let (s, html) = page(format!("/runs/{run_id}")).await;
    assert_eq!(s, 200, "{html}");
    for want in [
        format!("relabel {relabel_id} (ensemble normalization"),
        format!("v{}: {} labels", v2["version"], v2["label_count"]),
        "<th>eval_seed</th><td><code>1000000</code>".to_string(),
        "<th><code>embed_dim</code></th><td><code>16</code>".to_string(),
        format!("action=\"/runs/{run_id}/evaluations\""),
        format!("/api/v1/runs/{run_id}/bundle?best=1"),
        format!("/evaluations/{ev_id}/replay"),
    ] {
        assert!(html.contains(&want), "the run page shows {want:?}");
    }
    // Two in-training evaluations (steps 20, 40, one episode on the run's seed) and the one
    // asked for (2 episodes from seed 5), each a row with its score ± standard error.
    let rows: Vec<&str> = html.split("<tr").filter(|r| r.contains("<td>in training</td>")).collect();
    assert_eq!(rows.len(), 2, "{html}");
    assert!(rows[0].contains("<td>20</td>") && rows[0].contains("<td>1000000</td>"), "{}", rows[0]);
    let asked = html.split("<tr").find(|r| r.contains(&format!("data-evaluation=\"{ev_id}\""))).unwrap();
    assert!(asked.contains("<td>on demand</td>") && asked.contains("<td>2</td><td>5</td>"), "{asked}");
    assert!(asked.contains(" ± "), "its standard error: {asked}");
    // Evaluate from the run page comes back to the run page.
    let r = api
        .http
        .post(format!("{}/runs/{run_id}/evaluations", api.url))
        .bearer_auth(&api.token)
        .form(&[("episodes", "1"), ("seed", "3"), ("best", "1"), ("next", "run")])
        .send()
        .await
        .unwrap();
    assert_eq!(r.url().path(), format!("/runs/{run_id}"), "back on the run's page");
    let (s, html) = page("/runs/999999".into()).await;
    assert_eq!(s, 404, "{html}");

    // Two runs compared: only what differs (the seed), and both runs' scores.
    let (s, html) = page(format!("/projects/{pid}/compare?run={run_id}&run={second}")).await;
    assert_eq!(s, 200, "{html}");
    assert!(html.contains("data-field=\"seed\""), "the seeds differ: {html}");
    assert!(
        !html.contains("data-field=\"algo\"") && !html.contains("data-field=\"config.embed_dim\""),
        "{html}"
    );
    assert!(html.contains(&format!("/runs/{second}")) && html.contains("last (in training)"), "{html}");
    for (q, code, says) in [
        (format!("run={run_id}"), 422, "at least two runs"),
        (format!("run={run_id}&run=x"), 400, "is not a run id"),
        (format!("run={run_id}&seed=1"), 400, "unknown query field"),
    ] {
        let (s, html) = page(format!("/projects/{pid}/compare?{q}")).await;
        assert_eq!(s, code, "{q}: {html}");
        assert!(html.contains(says), "{q}: {html}");
    }
    let (s, _) = page(format!("/projects/{other}/compare?run={run_id}&run={second}")).await;
    assert_eq!(s, 404, "runs of another project");

    // The label browser: every labeled pair with its answers and the newest model's view.
    let all = api.get(&format!("/api/v1/projects/{pid}/label-browser")).await;
    let labeled = all["labeled"].as_u64().unwrap();
    assert!(labeled >= 60, "{}", all["labeled"]);
    assert_eq!(all["matched"], all["labeled"]);
    assert!(
        all["version"]["version"].as_i64() > v2["version"].as_i64(),
        "the newest version scores: {}",
        all["version"]
    );
    let pairs = all["pairs"].as_array().unwrap();
    assert_eq!(pairs.len(), 50, "a page of 50");
    assert!(pairs.iter().all(|p| p["model"].is_array() && !p["answers"].as_array().unwrap().is_empty()));
    // One annotator's pairs: each has an answer of theirs, and they are fewer than all.
    let who = pairs[0]["answers"][0]["annotator_id"].as_i64().unwrap();
    let theirs = api.get(&format!("/api/v1/projects/{pid}/label-browser?annotator={who}")).await;
    assert!(theirs["matched"].as_u64().unwrap() < labeled, "{}", theirs["matched"]);
    for p in theirs["pairs"].as_array().unwrap() {
        assert!(p["answers"].as_array().unwrap().iter().any(|a| a["annotator_id"] == who), "{p}");
    }
    // The oracle crowd agrees with itself; the model's disagreements are exactly those rows.
    let split = api.get(&format!("/api/v1/projects/{pid}/label-browser?agreement=split")).await;
    assert_eq!(split["matched"], 0, "{split}");
    let against = api.get(&format!("/api/v1/projects/{pid}/label-browser?model=disagrees")).await;
    for p in against["pairs"].as_array().unwrap() {
        let (y, m) = (p["crowd_y"].as_f64().unwrap(), p["model"][0].as_f64().unwrap());
        assert!(y != 0.5 && (y > 0.5) != (m > 0.5), "{p}");
    }
    assert!(
        against["matched"].as_u64().unwrap() < labeled / 2,
        "v2 agrees with most: {}",
        against["matched"]
    );
    // Issue 38: "members disagree (most first)" is every scored pair, the largest spread first
    // (it kept only spreads of 0.15 and more, and answered 0 of 72 pairs).
    let spread = api.get(&format!("/api/v1/projects/{pid}/label-browser?model=uncertain")).await;
    assert!(spread["matched"].as_u64().unwrap() >= 50, "{}", spread["matched"]);
    let sds: Vec<f64> =
        spread["pairs"].as_array().unwrap().iter().map(|p| p["model"][1].as_f64().unwrap()).collect();
    assert!(sds.windows(2).all(|w| w[0] >= w[1]), "most first: {sds:?}");
    // A page past the last is the last ("page 99 of 4" was answered).
    let past = api.get(&format!("/api/v1/projects/{pid}/label-browser?page=99")).await;
    assert_eq!(past["page"], past["pages"], "{}", past["page"]);
    assert!(!past["pairs"].as_array().unwrap().is_empty());
    let (s, e) = api
        .call(reqwest::Method::GET, &format!("/api/v1/projects/{pid}/label-browser?kind=bogus"), None)
        .await;
    assert_eq!(s, 422, "{e}");
    assert!(e["error"].as_str().unwrap().contains("kind = \"bogus\""), "{e}");
    // Issue 39: the Overview says whether more labels still pay, from the versions' held-out
    // accuracies (the newest against one at least 50 labels before it).
    let (s, overview) = page(format!("/projects/{pid}")).await;
    assert_eq!(s, 200);
    let said = overview.split(r#"id="label-slope" data-part="label-slope">"#).nth(1).unwrap_or("");
    assert!(
        said.starts_with("The last ") && said.contains("points per 100 labels: "),
        "{}",
        &said[..said.len().min(300)]
    );
    let (s, html) = page(format!("/projects/{pid}/labels?agreement=unanimous")).await;
    assert_eq!(s, 200, "{html}");
    assert!(
        html.contains("option value=\"unanimous\" selected") && html.contains("class=\"link play\""),
        "{html}"
    );
    // The player's frames: A and B in stored order, one frame a row.
    let pair = &pairs[0]["pair"];
    let frames = api.get(&format!("/api/v1/projects/{pid}/pairs/{}/frames", pair["id"])).await;
    assert_eq!(frames["a"]["frames"].as_array().unwrap().len() as i64, pair["a"][1].as_i64().unwrap());
    assert_eq!(frames["b"]["frames"].as_array().unwrap().len() as i64, pair["b"][1].as_i64().unwrap());
    let (s, _) = api
        .call(reqwest::Method::GET, &format!("/api/v1/projects/{other}/pairs/{}/frames", pair["id"]), None)
        .await;
    assert_eq!(s, 404, "a pair of another project");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_loop_runs_end_to_end_in_the_app_on_sqlite() {
    whole_loop(TestDb::sqlite(), false).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_loop_runs_with_a_separate_worker_on_postgres() {
    if let Some(db) = TestDb::postgres().await {
        whole_loop(db, true).await;
    }
}

/// Oracle labels for `n` uniform pairs of `ds`, as a preflab JSON Lines body.
fn oracle_labels(ds: &Dataset, n: usize) -> String {
    use preflab::learn::samplers::{SamplerConfig, sample_pairs};
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let rewards = ds.rewards.as_ref().unwrap();
    let ret = |s: preflab::data::labels::Segment| {
        rewards[s.start..s.end()].iter().map(|r| f64::from(*r)).sum::<f64>()
    };
    sample_pairs(ds, n, &SamplerConfig::uniform(20), None, &mut rng)
        .unwrap()
        .into_iter()
        .map(|(a, b)| {
            let y = if ret(b) > ret(a) {
                1.0
            } else if ret(b) < ret(a) {
                0.0
            } else {
                0.5
            };
            let l = preflab::data::labels::Label {
                annotator: Some("oracle".into()),
                ..preflab::data::labels::Label::by_teacher(a, b, Some(y), "oracle")
            };
            serde_json::to_string(&l).unwrap() + "\n"
        })
        .collect()
}

fn train_losses(run_dir: &Path) -> Vec<Value> {
    std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap())
        .filter(|v| v["kind"] == "train")
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_killed_with_the_server_resumes_on_the_same_losses_and_cancel_stops_one() {
    let db = TestDb::sqlite();
    let store = Store::connect(&db.url).await.unwrap();
    let (server, url) = serve(&db, true);
    let http = reqwest::Client::builder().timeout(Duration::from_secs(60)).build().unwrap();
    let api = researcher(&store, &http, &url).await;
    let data_dir = db.dir.path().canonicalize().unwrap();
    let (pid, ds_path) = new_project(&api, &store, &data_dir, project_request("resume", 0)).await;
    let ds = preflab::data::load(&ds_path).unwrap();
    let body = oracle_labels(&ds, 200);
    let r = http
        .post(format!("{url}/api/v1/projects/{pid}/labels/import"))
        .bearer_auth(&api.token)
        .body(body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let import: Value = r.json().await.unwrap();
    api.wait_done(import["job"]["id"].as_i64().unwrap(), Duration::from_secs(60)).await;
    let job = api.post(&format!("/api/v1/projects/{pid}/reward-versions"), json!({})).await;
    let v = api.wait_done(job["id"].as_i64().unwrap(), Duration::from_secs(300)).await;
    let job = api
        .post(
            &format!("/api/v1/projects/{pid}/relabels"),
            json!({"reward_version_id": v["result"]["reward_version_id"]}),
        )
        .await;
    let relabel_id =
        api.wait_done(job["id"].as_i64().unwrap(), Duration::from_secs(120)).await["result"]["relabel_id"]
            .clone();
    let launch = |steps: usize| {
        json!({"algo": "dtr", "relabel_id": relabel_id, "steps": steps, "seed": 3, "eval_every": 0,
            "checkpoint_every": 100, "config": tiny_dtr()})
    };

    // Kill -9 the server while the run trains, past its third checkpoint.
    let cut = api.post(&format!("/api/v1/projects/{pid}/runs"), launch(1500)).await;
    let cut_dir = data_dir.join(cut["path"].as_str().unwrap());
    let state = cut_dir.join("checkpoint/state.json");
    let t0 = Instant::now();
    let killed_at = loop {
        let step = std::fs::read_to_string(&state)
            .ok()
            .and_then(|t| serde_json::from_str::<Value>(&t).ok())
            .and_then(|v| v["step"].as_u64());
        if let Some(s) = step.filter(|s| *s >= 300) {
            drop(server); // SIGKILL
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(300), "the run never reached step 300");
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert!(killed_at < 1500, "the run finished before the kill");
    let (server, url) = serve(&db, true);
    let api = Api { url, ..api };
    let j = api.wait_done(cut["job_id"].as_i64().unwrap(), Duration::from_secs(300)).await;
    assert_eq!(j["attempts"], 2, "claimed again after the crash: {j}");
    assert!(j["result"]["resumed_from"].as_u64().unwrap() >= killed_at, "{j}");

    // The same spec uninterrupted: the same losses, step for step.
    let whole = api.post(&format!("/api/v1/projects/{pid}/runs"), launch(1500)).await;
    api.wait_done(whole["job_id"].as_i64().unwrap(), Duration::from_secs(300)).await;
    let a = train_losses(&cut_dir);
    let b = train_losses(&data_dir.join(whole["path"].as_str().unwrap()));
    assert_eq!(a.len(), b.len());
    assert_eq!(a, b, "the resumed run left the uninterrupted run's loss curve");

    // Cancel: the run stops at its next step, checkpoints, and says so.
    let long = api.post(&format!("/api/v1/projects/{pid}/runs"), launch(1_000_000)).await;
    let long_job = long["job_id"].as_i64().unwrap();
    let t0 = Instant::now();
    loop {
        let j = api.get(&format!("/api/v1/jobs/{long_job}")).await;
        if j["progress"]["done"].as_u64().is_some_and(|d| d >= 50) {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(120), "the long run never started: {j}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // Issue 23: a long run holds back no other project: a new one is prepared while it trains.
    let t1 = Instant::now();
    let (other, _) = new_project(&api, &store, &data_dir, project_request("meanwhile", 0)).await;
    assert_eq!(store.project(other).await.unwrap().status, "ready");
    assert_eq!(api.get(&format!("/api/v1/jobs/{long_job}")).await["status"], "running");
    eprintln!("a project prepared in {:?} while a 1M-step run trained", t1.elapsed());
    // A second run waits behind it and says where it stands.
    let second = api.post(&format!("/api/v1/projects/{pid}/runs"), launch(100)).await;
    let waiting = api.get(&format!("/api/v1/jobs/{}", second["job_id"])).await;
    assert_eq!(waiting["status"], "queued", "{waiting}");
    assert_eq!(waiting["queue"]["ahead"], 1, "{waiting}");
    assert!(waiting["queue"]["running_eta_s"].as_f64().is_some_and(|s| s > 0.0), "{waiting}");
    api.post(&format!("/api/v1/runs/{}/cancel", second["id"]), json!({})).await;
    // And the server's most steps per run holds.
    let (s, e) = api
        .call(reqwest::Method::POST, &format!("/api/v1/projects/{pid}/runs"), Some(launch(5_000_000)))
        .await;
    assert_eq!(s, 422, "{e}");
    assert!(e["error"].as_str().unwrap().contains("most steps per run"), "{e}");
    // Annotators are not held up by the training run: one labels every pair there is (the 30
    // made at the start and the 200 imported), and the refill after them, sampled from the
    // reward version, answers while the run trains.
    let mut crowd = Crowd::join(&store, pid, 1, preflab::data::load(&ds_path).unwrap()).await;
    let t1 = Instant::now();
    crowd.label_until(&api, &store, pid, 235).await;
    assert_eq!(crowd.labeled, 235, "the refill gave the annotator more pairs");
    assert!(
        t1.elapsed() < Duration::from_secs(120),
        "235 labels took {:?} while a run trained",
        t1.elapsed()
    );
    let pairs = api.get(&format!("/api/v1/projects/{pid}/pairs")).await;
    assert!(pairs.as_array().unwrap().iter().any(|p| p["sampler"] == "disagreement@v1"), "no refill from v1");
    assert_eq!(api.get(&format!("/api/v1/jobs/{long_job}")).await["status"], "running");
    let asked = Instant::now();
    api.post(&format!("/api/v1/runs/{}/cancel", long["id"]), json!({})).await;
    let j = api.wait_job(long_job, Duration::from_secs(60)).await;
    assert_eq!(j["status"], "cancelled", "{j}");
    assert!(asked.elapsed() < Duration::from_secs(10), "cancel took {:?}", asked.elapsed());
    let err = j["error"].as_str().unwrap();
    assert!(err.starts_with("cancelled at step"), "{err}");
    let saved: Value = serde_json::from_str(
        &std::fs::read_to_string(data_dir.join(long["path"].as_str().unwrap()).join("checkpoint/state.json"))
            .unwrap(),
    )
    .unwrap();
    assert!(
        saved["step"].as_u64().unwrap() >= 50,
        "the cancelled run checkpointed where it stopped: {saved}"
    );
    // A finished job cannot be cancelled.
    let (s, e) =
        api.call(reqwest::Method::POST, &format!("/api/v1/runs/{}/cancel", cut["id"]), Some(json!({}))).await;
    assert_eq!(s, 409, "{e}");

    // SIGTERM: the server stops the run at its next step, checkpoints, hands the job back
    // (queued, its claim not counted) and exits; the next server finishes it.
    let term = api.post(&format!("/api/v1/projects/{pid}/runs"), launch(1500)).await;
    let term_job = term["job_id"].as_i64().unwrap();
    let t0 = Instant::now();
    while api.get(&format!("/api/v1/jobs/{term_job}")).await["progress"]["done"].as_u64().unwrap_or(0) < 100 {
        assert!(t0.elapsed() < Duration::from_secs(120), "the run never started");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let mut server = server;
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(server.0.id() as libc::pid_t, libc::SIGTERM) };
    let t0 = Instant::now();
    while server.0.try_wait().unwrap().is_none() {
        assert!(t0.elapsed() < Duration::from_secs(40), "the server did not stop on SIGTERM");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let j = store.job(term_job).await.unwrap();
    assert_eq!((j.status, j.attempts), (preflab::store::JobStatus::Queued, 0), "{j:?}");
    let (_server, url) = serve(&db, true);
    let api = Api { url, ..api };
    let j = api.wait_done(term_job, Duration::from_secs(300)).await;
    assert_eq!(j["attempts"], 1, "the hand-back did not count as an attempt: {j}");
    assert!(j["result"]["resumed_from"].as_u64().unwrap() >= 100, "{j}");
}
