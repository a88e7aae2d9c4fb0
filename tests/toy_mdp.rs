//! The paper's toy MDP (§"Rethinking Stitching in PbRL: A Toy Example"), run through
//! preflab's real TD3+BC and Decision Transformer code with tiny networks.
//!
//! States s1..s6 (one-hot). From s1 or s2 the action picks s3 (a = −0.9, "up") or s4
//! (a = +0.9, "down"); from s3 or s4 it picks s5 (up) or s6 (down), which ends the episode.
//! The dataset holds the four labeled trajectories red (s1,s3,s5), yellow (s1,s4,s6), green
//! (s2,s4,s5) and purple (s2,s4,s6). The learned reward is biased on s4→s5 (r̂45 = 3 > r45), so
//! the stitched (s1,s4,s5) has the highest estimated return from s1 (4 vs red's 3) although
//! red is the best trajectory under the true reward. A TD learner stitches (goes down at s1);
//! a policy conditioned on the best in-dataset return from s1 (red's 3) goes up.

use preflab::data::{Dataset, Matrix};
use preflab::learn::dtr::{DtrConfig, DtrTrainer};
use preflab::learn::evaluate::Policy;
use preflab::learn::run::trainer_policy;
use preflab::learn::td3bc::{Td3Bc, Td3BcConfig};
use preflab::learn::trajectories::{Segmentation, Trajectories};
use preflab::learn::transitions::Transitions;

const UP: f32 = -0.9;
const DOWN: f32 = 0.9;

fn one_hot(s: usize) -> Vec<f32> {
    let mut v = vec![0.0; 6];
    v[s - 1] = 1.0;
    v
}

/// (first state, middle state, last state, r̂ of step 1, r̂ of step 2).
const TRAJECTORIES: [(usize, usize, usize, f32, f32); 4] = [
    (1, 3, 5, 1.0, 2.0), // red: r̂ return 3 (the best true return)
    (1, 4, 6, 1.0, 0.0), // yellow: 1
    (2, 4, 5, 1.0, 3.0), // green: 4, with the biased r̂45 = 3 (true r45 = 2)
    (2, 4, 6, 1.0, 0.0), // purple: 1
];

fn dataset(copies: usize) -> Dataset {
    let (mut obs, mut act, mut next, mut rew, mut term) = (vec![], vec![], vec![], vec![], vec![]);
    for _ in 0..copies {
        for (a, b, c, r1, r2) in TRAJECTORIES {
            let first = if b == 3 { UP } else { DOWN };
            let second = if c == 5 { UP } else { DOWN };
            for (s, x, s2, r, t) in [(a, first, b, r1, false), (b, second, c, r2, true)] {
                obs.extend(one_hot(s));
                act.push(x);
                next.extend(one_hot(s2));
                rew.push(r);
                term.push(t);
            }
        }
    }
    // One closing row: the q-learning view always drops a dataset's last raw row.
    obs.extend(one_hot(6));
    act.push(0.0);
    next.extend(one_hot(6));
    rew.push(0.0);
    term.push(true);
    let mut ds = Dataset::from_rows(Matrix::new(6, obs), Matrix::new(1, act));
    ds.next_observations = Some(Matrix::new(6, next));
    ds.rewards = Some(rew);
    ds.terminals = term;
    ds
}

#[test]
fn the_paper_labels_agree_with_the_biased_reward() {
    // The paper's prose writes y = 1 for "first preferred"; in preflab (and the paper's
    // Eq. 2) y is P(second ≻ first), so each of its rows is y = 0 here: the first trajectory
    // of each pair must have the higher estimated return.
    let ret = |i: usize| TRAJECTORIES[i].3 + TRAJECTORIES[i].4;
    let (red, yellow, green, purple) = (0, 1, 2, 3);
    for (first, second) in [(red, yellow), (green, yellow), (green, red), (red, purple)] {
        let y = 0.0; // preflab's label for "first preferred"
        let p_second = 1.0 / (1.0 + (ret(first) - ret(second)).exp());
        assert!((p_second - y).abs() < 0.5, "pair ({first}, {second}) contradicts its label");
    }
    // The bias: the stitched path (yellow's first step s1→s4, green's second step s4→s5)
    // beats red under r̂.
    let stitched = TRAJECTORIES[yellow].3 + TRAJECTORIES[green].4;
    assert!(stitched > ret(red), "stitched {stitched} vs red {}", ret(red));
}

#[test]
fn td3bc_stitches_and_the_return_conditioned_policy_stays_in_the_dataset() {
    let ds = dataset(64);

    // α = 10 instead of CORL's 2.5: every state here has two dataset actions at ±0.9, so the
    // BC term alone pulls π to their mean (0) and with α = 2.5 the Q term only tilts it
    // (a(s1) ≈ 0.06 after 6000 steps); a stronger Q term shows what the TD part learns.
    let cfg =
        Td3BcConfig { steps: 3000, batch_size: 64, hidden: 32, alpha: 10.0, seed: 1, ..Default::default() };
    let data = Transitions::build(&ds, None, 1e-3, 1.0).unwrap();
    let mut td3 = Td3Bc::new(cfg, data, &[]).unwrap();
    for _ in 0..3000 {
        td3.train_step();
    }
    let mut pi = td3.policy();
    let at = |p: &mut dyn Policy, s: usize| p.act(&one_hot(s)).action[0];
    let a1 = at(&mut pi, 1);
    assert!(a1 > 0.3, "TD3+BC should stitch: down at s1 towards s4, got {a1}");
    assert!(at(&mut pi, 4) < -0.3, "and up at s4 towards s5");

    // Pb-DT on the same data, conditioned on red's return (0.75 × the best path return 4).
    let mut c = DtrConfig::preset("episodes", 400, 2).unwrap().as_plain_dt();
    c.embed_dim = 32;
    c.n_layer = 1;
    c.n_head = 2;
    c.n_inner = 64;
    c.context_len = 2;
    c.batch_size = 64;
    c.dropout = 0.0;
    c.rtg_scale = 1.0;
    c.seed = 1;
    c.rtg_multipliers = vec![0.75];
    let data = Trajectories::build(&ds, Segmentation::Episodes, 0, 0.999, None).unwrap();
    assert_eq!(data.max_return(), 4.0);
    let mut dt = DtrTrainer::new(c, data).unwrap();
    let first = dt.train_step().bc;
    let mut last = first;
    for _ in 1..400 {
        last = dt.train_step().bc;
    }
    assert!(last < first * 0.2, "behaviour cloning should fit: {first} → {last}");
    let mut policy = trainer_policy(&dt);
    policy.reset(0);
    let a1 = policy.act(&one_hot(1)).action[0];
    assert!(a1 < -0.3, "conditioned on red's return the DT goes up at s1 (in-dataset), got {a1}");
    let a3 = policy.act(&one_hot(3)).action[0];
    assert!(a3 < -0.3, "and up again at s3 towards s5, got {a3}");
}

#[test]
fn pb_dt_trains_the_same_network_whatever_the_settings_it_does_not_read() {
    // The bench leaves these settings out of a Pb-DT record's identity
    // (`DtrConfig::unread_settings`), so they must not change a bit of its training.
    let ds = dataset(8);
    let mut c = DtrConfig::preset("episodes", 40, 2).unwrap().as_plain_dt();
    (c.embed_dim, c.n_layer, c.n_head, c.n_inner, c.context_len, c.batch_size) = (16, 1, 2, 32, 2, 16);
    let unread = c.unread_settings();
    let serialized = serde_json::to_value(&c).unwrap();
    for key in unread {
        assert!(serialized.get(*key).is_some(), "{key} is not a setting");
    }
    assert!(!DtrConfig::default().unread_settings().contains(&"tau"), "DTR reads its targets");
    let changed = serde_json::json!({
        "actor_target": "polyak", "copies_per_target": 3, "critic_activation": "relu",
        "critic_depth": 2, "critic_hidden": 8, "critic_lr": 0.1, "critic_weight_decay": 0.5,
        "discount": 0.5, "drop_last_reward_on_terminal": false, "ema_decay": 0.5,
        "ema_dropout": false, "ema_every": 2, "ema_start": 3, "eta_max": 9.0,
        "eta_schedule": "constant", "q_normalization": "dataset-actions", "rtg_noise": 0.9,
        "selection": "softmax", "tau": 0.9,
    });
    let train = |c: DtrConfig| {
        let data = Trajectories::build(&ds, Segmentation::Episodes, 0, 0.999, None).unwrap();
        let mut dt = DtrTrainer::new(c, data).unwrap();
        let losses: Vec<f64> = (0..40).map(|_| dt.train_step().bc).collect();
        let mut policy = trainer_policy(&dt);
        policy.reset(0);
        let actions: Vec<f32> = (1..=4).map(|s| policy.act(&one_hot(s)).action[0]).collect();
        (losses, actions)
    };
    let base = train(c.clone());
    let with = |keys: &[&str]| {
        let mut other = serde_json::to_value(&c).unwrap();
        for key in keys {
            other[*key] = changed.get(*key).unwrap_or_else(|| panic!("the test changes {key}")).clone();
        }
        serde_json::from_value::<DtrConfig>(other).unwrap()
    };
    let read: Vec<&str> = unread.iter().copied().filter(|k| train(with(&[k])) != base).collect();
    assert!(read.is_empty(), "Pb-DT's training changes with {read:?}");
    assert_eq!(base, train(with(unread)), "the unread settings together changed Pb-DT's training");
    // The check can fail: a setting Pb-DT reads changes the losses.
    assert_ne!(base.0, train(DtrConfig { lr: c.lr * 2.0, ..c }).0);
}
