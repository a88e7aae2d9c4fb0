//! Numerical parity of preflab's DTR step with a PyTorch port of the authors' step
//! (`scripts/dtr_torch.py`, written from dtr-spec.md §§8-10): from the same weights and batches
//! (committed fixtures), the n-step targets, the losses, the gradients and the updated weights
//! of two consecutive steps (EMA, Polyak, coupled L2, global clipping, cosine LR, Adam moments)
//! agree to 1e-4. PyTorch is not needed to run this; it was needed to write the fixtures.

use preflab::data::{Dataset, Matrix};
use preflab::learn::checkpoint::save_module;
use preflab::learn::dtr::{DtrConfig, DtrTrainer, dt_input, q_head_first};
use preflab::learn::optim::read_safetensors;
use preflab::learn::trajectories::{Batch, Segmentation, Trajectories};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/dtr_parity")
}

fn read_json(name: &str) -> Value {
    serde_json::from_str(&std::fs::read_to_string(fixture().join(name)).unwrap()).unwrap()
}

/// |a − b| ≤ 1e-4 · (1 + |b|): absolute for small values, relative for large ones.
fn close(what: &str, got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let mut worst = (0.0f32, 0usize);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let err = (g - w).abs() / (1.0 + w.abs());
        if err > worst.0 {
            worst = (err, i);
        }
    }
    assert!(
        worst.0 <= 1e-4,
        "{what}: element {} is {} vs {} (scaled error {})",
        worst.1,
        got[worst.1],
        want[worst.1],
        worst.0
    );
}

fn close_maps(what: &str, got: &BTreeMap<String, Vec<f32>>, want: &BTreeMap<String, Vec<f32>>) {
    let (g, w): (Vec<_>, Vec<_>) = (got.keys().collect(), want.keys().collect());
    assert_eq!(g, w, "{what}: tensor names");
    for (name, values) in want {
        close(&format!("{what} {name}"), &got[name], values);
    }
}

fn saved<M: burn::module::Module>(m: &M, dir: &Path, name: &str) -> BTreeMap<String, Vec<f32>> {
    let p = dir.join(name);
    save_module(m, &p).unwrap();
    read_safetensors(&p).unwrap().0
}

fn expected(name: &str) -> BTreeMap<String, Vec<f32>> {
    read_safetensors(&fixture().join("expected").join(name)).unwrap().0
}

#[test]
fn one_dtr_step_matches_the_pytorch_port() {
    let cfg_file = read_json("config.json");
    let mut cfg = serde_json::to_value(DtrConfig::default()).unwrap();
    for (k, v) in cfg_file["config"].as_object().unwrap() {
        cfg[k] = v.clone();
    }
    let cfg: DtrConfig = serde_json::from_value(cfg).unwrap();
    let start = cfg_file["start_step"].as_u64().unwrap() as usize;
    let batches: Vec<Batch> = serde_json::from_value(read_json("batches.json")).unwrap();
    let expect = read_json("expected.json");
    // Training data are not used (the batches are given) but a trainer needs some.
    let (o, a) = (batches[0].obs_dim, batches[0].act_dim);
    let mut ds = Dataset::from_rows(Matrix::new(o, vec![0.5; 10 * o]), Matrix::new(a, vec![0.1; 10 * a]));
    ds.rewards = Some(vec![1.0; 10]);
    let data = Trajectories::build(&ds, Segmentation::Episodes, 0, 0.999, None).unwrap();
    let mut t = DtrTrainer::new(cfg.clone(), data).unwrap();
    t.load_weights(&fixture().join("weights")).unwrap();
    t.step = start;
    t.actor_optim.record_gradients();
    t.critic_optim.record_gradients();
    let tmp = std::env::temp_dir().join(format!("preflab-parity-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let base = t.device().clone().inner();
    for (n, batch) in batches.iter().enumerate() {
        let e = &expect[n];
        let step = start + n;
        assert_eq!(q_head_first(cfg.seed, step), e["head_first"].as_bool().unwrap());
        assert!((cfg.lr_at(cfg.lr, step) - e["lr"].as_f64().unwrap()).abs() < 1e-12);
        let y = t.nstep_targets(batch, &dt_input(batch, &base), t.critic_target.as_ref().unwrap());
        let want_y: Vec<f32> =
            e["y"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
        close(&format!("step {step} n-step targets"), &y, &want_y);
        let losses = t.train_step_on(batch);
        for (what, got) in [
            ("critic", losses.critic),
            ("bc", losses.bc),
            ("q", losses.q),
            ("actor", losses.actor),
            ("eta", losses.eta),
        ] {
            close(&format!("step {step} {what} loss"), &[got as f32], &[e[what].as_f64().unwrap() as f32]);
        }
        if n == 0 {
            close_maps(
                "actor gradients",
                t.actor_optim.recorded_gradients().unwrap(),
                &expected("actor_grads.safetensors"),
            );
            close_maps(
                "critic gradients",
                t.critic_optim.recorded_gradients().unwrap(),
                &expected("critic_grads.safetensors"),
            );
        }
        let tag = format!("step{}", n + 1);
        close_maps(
            &format!("actor after {tag}"),
            &saved(&t.actor, &tmp, "a.safetensors"),
            &expected(&format!("actor_{tag}.safetensors")),
        );
        close_maps(
            &format!("actor target after {tag}"),
            &saved(&t.actor_target, &tmp, "at.safetensors"),
            &expected(&format!("actor_target_{tag}.safetensors")),
        );
        close_maps(
            &format!("critic after {tag}"),
            &saved(t.critic.as_ref().unwrap(), &tmp, "c.safetensors"),
            &expected(&format!("critic_{tag}.safetensors")),
        );
        close_maps(
            &format!("critic target after {tag}"),
            &saved(t.critic_target.as_ref().unwrap(), &tmp, "ct.safetensors"),
            &expected(&format!("critic_target_{tag}.safetensors")),
        );
    }
    std::fs::remove_dir_all(tmp).ok();
}
