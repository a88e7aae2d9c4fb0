//! DTR's Phases II and III: paper §"In-dataset Regularization: Training and Inference",
//! Algorithm 1 and Appendix D3; the authors' `ql_trainer.py::Trainer.train_step` and
//! `ql_DT.py::get_action` (dtr-spec.md §§7-11, paper-vs-code differences §14). Also Pb-DT, the
//! same network trained on behaviour cloning alone (`critic = false`).
//!
//! One step on a batch of K-step windows (positions i = 0..T−1, T = K):
//! - Critic, Eq. (7): the n-step target over the window, bootstrapped at its last position with
//!   the target actor's action (§14.7),
//!   y_i = Σ_{j=i}^{T−2} γ^{j−i} r̂_j + (1 − d_{T−1}) γ^{T−1−i} min_{k=1,2} Q'_k(s_{T−1}, â'_{T−1}),
//!   L_Q = Σ_k mean_{i<T−1, real} (Q_k(s_i, a_i) − y_i)².
//! - Actor, Eq. (8)-(9): behaviour cloning on in-dataset returns-to-go, plus the Q term under a
//!   dynamic coefficient λ = η_max · step/max_step / E|Q|,
//!   L_π = η₂ · mean_real ‖â_i − a_i‖² − η_max · (step/max_step) · mean Q_x(s, â) / mean |Q_y(s, â)|,
//!   with (x, y) = (1, 2) or (2, 1) at random each step (§14.11).
//! - Targets: Polyak critics (τ = 0.005 each step), the actor's EMA (0.995 every 5 steps after
//!   step 1000, §14.6), Adam with coupled L2 on the actor, global-norm clipping, cosine LR.
//! - Inference, Eq. (11): several return-to-go targets c·R_max (ordered by c also when R_max
//!   is negative, [`RtgRule`]), each decremented by
//!   R0/max_timestep per step; the candidates' actions are scored by the target critic and the
//!   best taken (argmax, the paper) or sampled from softmax(Q) over 50 noisy copies (the code).

/// Revision of DTR and Pb-DT, for the results' records: raise it when a change alters what a
/// run learns (the parity checks moving beyond their tolerances, a new default, a fixed bug).
/// A change within float rounding (a faster kernel that keeps every parity check) keeps it.
pub const REVISION: u32 = 1;

mod config;
mod policy;
mod trainer;

pub use config::*;
pub use policy::*;
pub use trainer::*;

#[cfg(test)]
mod tests {
    use super::trainer::*;
    use super::*;
    use crate::learn::trajectories::Batch;

    #[test]
    fn nstep_targets_by_hand() {
        // K = 3, γ = 0.5, rewards [1, 2, 4], Q' = 8, not terminal:
        // y_2 = 8; y_1 = 2 + 0.5·8 = 6; y_0 = 1 + 0.5·6 = 4 (r_2 is dropped, §14.7).
        let b = Batch {
            batch: 1,
            k: 3,
            obs_dim: 1,
            act_dim: 1,
            states: vec![0.0; 3],
            actions: vec![0.0; 3],
            rewards: vec![1.0, 2.0, 4.0],
            dones: vec![0.0, 0.0, 0.0],
            returns_to_go: vec![0.0; 4],
            timesteps: vec![0, 1, 2],
            mask: vec![1.0; 3],
        };
        assert_eq!(nstep_values(&b, &[8.0], 0.5, true), vec![4.0, 6.0, 8.0]);
        let done = Batch { dones: vec![0.0, 0.0, 1.0], ..b };
        // Terminal: no bootstrap; the code also drops r_2 → [2, 2, 0]; the fix keeps it.
        assert_eq!(nstep_values(&done, &[8.0], 0.5, true), vec![2.0, 2.0, 0.0]);
        assert_eq!(nstep_values(&done, &[8.0], 0.5, false), vec![3.0, 4.0, 4.0]);
    }

    #[test]
    fn the_targets_keep_the_authors_constants_unless_too_short_to_forget_their_start() {
        let authors = DtrConfig::default();
        let (ln_a, _) = authors.target_memory_ln();
        assert!((ln_a - 9799.0 * 0.995f64.ln()).abs() < 1e-9, "{ln_a}");
        for steps in [7, 149, 600, 1000, 4000, 4999, 5000, 10_000, 50_000, 123_457] {
            let c = DtrConfig::preset("episodes", steps, 1000).unwrap();
            c.validate().unwrap();
            // Count the updates as the training loop makes them, not by the formula.
            let (mut actor, mut critic) = (0.0f64, 0.0f64);
            for s in 0..steps {
                if s > c.ema_start && s.is_multiple_of(c.ema_every) {
                    actor += c.ema_decay.ln();
                }
                critic += (1.0 - c.tau).ln();
            }
            let floor = super::config::TARGET_MEMORY_FLOOR_LN;
            assert!(actor <= floor + 1e-9, "{steps} steps: the EMA keeps e^{actor} of its start");
            assert!(critic <= floor + 1e-6, "{steps} steps: the critics keep e^{critic}");
            let keeps = |x: f64, y: f64| (x - y).abs() < 1e-12;
            // Where the authors' constants reach the floor they are kept untouched; where not,
            // the floor is reached exactly (no faster than needed).
            let authors_at = DtrConfig { steps, ..DtrConfig::default() }.target_memory_ln();
            if authors_at.0 <= floor {
                assert_eq!((c.ema_every, c.ema_start), (5, 1000), "{steps}");
                assert!(keeps(c.ema_decay, 0.995), "{steps}: {c:?}");
            } else {
                assert!((actor / floor - 1.0).abs() < 1e-6, "{steps} steps: EMA e^{actor}");
                assert_eq!(c.ema_start, steps / 50, "{steps}: {c:?}");
                assert!(steps < 600 || c.ema_decay > 0.99, "{steps}: {c:?}");
            }
            if steps >= 5000 {
                assert!(keeps(c.ema_decay, 0.995) && keeps(c.tau, 0.005), "{steps}: {c:?}");
            }
            if steps >= 800 {
                assert!(keeps(c.tau, 0.005), "{steps}: {c:?}");
            }
        }
    }

    #[test]
    fn the_learning_rate_never_rises_again_at_awkward_lengths() {
        for steps in [3, 7, 49, 51, 149, 999, 1001, 50_001] {
            let c = DtrConfig { steps, ..DtrConfig::default() };
            let lrs: Vec<f64> = (0..steps).map(|s| c.lr_at(3e-4, s)).collect();
            assert!((lrs[0] - 3e-4).abs() < 1e-15);
            assert!(lrs.windows(2).all(|w| w[1] <= w[0]), "{steps} steps: the rate rises");
            let last = *lrs.last().unwrap();
            assert!(last <= 3e-4 * 0.5, "{steps} steps: ends at {last}");
            if steps >= 50 {
                assert!(last < 3e-4 * 0.01, "{steps} steps: ends at {last}");
            }
        }
    }

    #[test]
    fn a_larger_multiplier_is_a_higher_target_whatever_the_sign_of_the_return() {
        let cs = [0.5, 0.75, 1.0, 1.5, 2.0];
        for r_max in [-900.0, -1.0, 0.0, 3.0, 250.0] {
            let t: Vec<f64> = cs.iter().map(|c| RtgRule::Signed.target(*c, r_max)).collect();
            assert!(t.windows(2).all(|w| w[1] >= w[0]), "R_max {r_max}: {t:?}");
            assert_eq!(RtgRule::Signed.target(1.0, r_max), r_max);
            if r_max >= 0.0 {
                for c in cs {
                    assert_eq!(RtgRule::Signed.target(c, r_max), RtgRule::Multiple.target(c, r_max));
                }
            }
        }
        // Pendulum-like: the authors' rule puts 0.5·R_max above 2·R_max.
        assert!(RtgRule::Multiple.target(0.5, -900.0) > RtgRule::Multiple.target(2.0, -900.0));
        assert_eq!(RtgRule::Signed.target(2.0, -900.0), 0.0);
        assert_eq!(RtgRule::Signed.target(0.5, -900.0), -1350.0);
    }

    #[test]
    fn cosine_schedule_matches_the_code() {
        // §10.4: k = 0 → 3e-4, k = 25 → 1.5e-4, k = 49 → 2.96e-7 (stages of 1000 steps).
        let c = DtrConfig::default();
        assert!((c.lr_at(3e-4, 999) - 3e-4).abs() < 1e-12);
        assert!((c.lr_at(3e-4, 25_000) - 1.5e-4).abs() < 1e-12);
        assert!((c.lr_at(3e-4, 49_999) - 2.96e-7).abs() < 1e-9);
        assert!((c.eta_at(25_000) - 0.5).abs() < 1e-12);
    }
}
