//! Generated behaviour data has the intended quality: random < medium < expert by mean return,
//! medium lands at 30-50 on the normalized scale, and the pinned reference returns are what
//! the generator measures.

use preflab::data::generate::{self, GenerateConfig, PolicyKind, Skill};
use preflab::data::score::{self, BUILTIN_REFS};
use preflab::envs::ENV_NAMES;

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

#[test]
fn reference_scores_match_measurement() {
    for (env, r) in BUILTIN_REFS {
        let random = mean(&generate::episode_returns(env, Skill::RANDOM, 100, 0).unwrap());
        let expert = mean(&generate::episode_returns(env, Skill::EXPERT, 100, 0).unwrap());
        assert!((random - r.random).abs() < 0.006, "{env}: random {random} vs pinned {}", r.random);
        assert!((expert - r.expert).abs() < 0.006, "{env}: expert {expert} vs pinned {}", r.expert);
    }
}

#[test]
fn medium_scores_between_30_and_50() {
    for env in ENV_NAMES {
        let r = score::reference(env).unwrap();
        let medium = mean(&generate::episode_returns(env, Skill::medium(env), 100, 0).unwrap());
        let s = r.normalize(medium);
        assert!((30.0..=50.0).contains(&s), "{env}: medium normalized score {s:.1}");
    }
}

#[test]
fn generated_datasets_order_random_medium_expert() {
    for env in ENV_NAMES {
        let steps = 20_000;
        let means: Vec<f64> = [PolicyKind::Random, PolicyKind::Medium, PolicyKind::Expert]
            .into_iter()
            .map(|policy| {
                let cfg = GenerateConfig { env: env.to_string(), policy, steps, seed: 7 };
                let ds = generate::generate(&cfg, &mut |_| {}).unwrap();
                assert_eq!(ds.len(), steps);
                ds.info().return_mean.unwrap()
            })
            .collect();
        assert!(means[0] < means[1] && means[1] < means[2], "{env}: {means:?}");
    }
}

#[test]
fn medium_replay_improves_over_time_and_medium_expert_is_both() {
    let env = "pendulum";
    let cfg = GenerateConfig { env: env.into(), policy: PolicyKind::MediumReplay, steps: 40_000, seed: 1 };
    let ds = generate::generate(&cfg, &mut |_| {}).unwrap();
    let r = ds.episode_returns().unwrap();
    let (first, last) = r.split_at(r.len() / 2);
    assert!(mean(first) < mean(last), "replay: first half {} last half {}", mean(first), mean(last));

    let cfg = GenerateConfig { env: env.into(), policy: PolicyKind::MediumExpert, steps: 40_000, seed: 1 };
    let ds = generate::generate(&cfg, &mut |_| {}).unwrap();
    assert_eq!(ds.len(), 40_000);
    let r = ds.episode_returns().unwrap();
    let (medium, expert) = r.split_at(r.len() / 2);
    assert!(mean(medium) + 200.0 < mean(expert), "medium {} expert {}", mean(medium), mean(expert));
}
