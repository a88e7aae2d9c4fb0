//! The Hopper controller: a linear policy on normalized observations, found by Augmented
//! Random Search (`scripts/ars_linear.py` prints these weights): a = clip(M (s − μ) / σ, ±1).

/// `a = clip(M (s − μ) / σ, −1, 1)`: ARS's linear policy (Mania et al. 2018, V2-t).
pub struct LinearPolicy {
    pub(super) mu: &'static [f64],
    pub(super) sd: &'static [f64],
    pub(super) m: &'static [&'static [f64]],
}

impl LinearPolicy {
    pub(super) fn act(&self, obs: &[f64]) -> Vec<f64> {
        self.m
            .iter()
            .map(|row| {
                let z: f64 = row
                    .iter()
                    .zip(obs)
                    .zip(self.mu.iter().zip(self.sd))
                    .map(|((w, s), (m, d))| w * (s - m) / d)
                    .sum();
                z.clamp(-1.0, 1.0)
            })
            .collect()
    }
}

/// Hopper-v4, ARS V2-t (`python scripts/ars_linear.py --env Hopper-v4 --iters 150 --seed 0`).
pub(super) static HOPPER_LINEAR: LinearPolicy =
    LinearPolicy { mu: &HOPPER_MU, sd: &HOPPER_SD, m: &[&HOPPER_M[0], &HOPPER_M[1], &HOPPER_M[2]] };
pub(super) const HOPPER_MU: [f64; 11] = [
    1.277298e+00,
    -7.272987e-02,
    -3.833353e-01,
    -3.165545e-01,
    2.236748e-01,
    1.875132e+00,
    -1.092455e-01,
    -1.112792e-02,
    -2.727759e-01,
    -1.386232e-01,
    -5.224773e-01,
];
pub(super) const HOPPER_SD: [f64; 11] = [
    1.734136e-01,
    5.690622e-02,
    2.725558e-01,
    2.426674e-01,
    6.241391e-01,
    7.780718e-01,
    1.343813e+00,
    7.363790e-01,
    1.693879e+00,
    2.241313e+00,
    5.510256e+00,
];
pub(super) const HOPPER_M: [[f64; 11]; 3] = [
    [
        -5.480124e-02,
        -3.332197e-01,
        -7.423314e-03,
        -1.846081e-02,
        -2.561772e-01,
        -1.566719e-02,
        8.927163e-02,
        -1.955131e-01,
        -4.307128e-02,
        -1.137435e-01,
        7.200848e-02,
    ],
    [
        -1.372698e-01,
        1.239161e-02,
        1.920641e-01,
        -1.352200e-01,
        -1.203468e-01,
        -1.551462e-01,
        -1.109224e-01,
        1.232480e-01,
        1.491238e-01,
        -1.751164e-01,
        -1.624469e-01,
    ],
    [
        3.587330e-01,
        3.757134e-02,
        2.926613e-01,
        4.865790e-02,
        1.261747e-02,
        -3.294799e-01,
        -1.781082e-02,
        -3.251505e-02,
        4.740446e-02,
        -1.630024e-01,
        3.005989e-01,
    ],
];
