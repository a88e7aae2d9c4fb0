//! NumPy's default generator (`SeedSequence` + `PCG64`), ported bit for bit so that
//! `reset(seed)` of the classic-control ports draws the same initial state as Gymnasium's
//! `env.reset(seed=s)`, which builds `np.random.Generator(PCG64(SeedSequence(s)))`.
//!
//! Source: numpy `random/bit_generator.pyx` (SeedSequence), `random/src/pcg64/pcg64.h`
//! (PCG64 XSL-RR 128/64) and `random/src/distributions` (`next_double`, `random_uniform`).

/// A NumPy-compatible PCG64 stream.
#[derive(Debug, Clone)]
pub struct NpRandom {
    state: u128,
    inc: u128,
}

const PCG_MULT: u128 = 0x2360_ED05_1FC6_5DA4_4385_DF64_9FCC_F645;

/// SeedSequence constants (numpy `bit_generator.pyx`).
const INIT_A: u32 = 0x43b0_d7e5;
const MULT_A: u32 = 0x931e_8875;
const INIT_B: u32 = 0x8b51_f9dd;
const MULT_B: u32 = 0x58f3_8ded;
const MIX_MULT_L: u32 = 0xca01_f9dd;
const MIX_MULT_R: u32 = 0x4973_f715;
const XSHIFT: u32 = 16;
const POOL_SIZE: usize = 4;

fn hashmix(value: u32, hash_const: &mut u32) -> u32 {
    let mut value = value ^ *hash_const;
    *hash_const = hash_const.wrapping_mul(MULT_A);
    value = value.wrapping_mul(*hash_const);
    value ^ (value >> XSHIFT)
}

fn mix(x: u32, y: u32) -> u32 {
    let r = MIX_MULT_L.wrapping_mul(x).wrapping_sub(MIX_MULT_R.wrapping_mul(y));
    r ^ (r >> XSHIFT)
}

/// `SeedSequence(seed).generate_state(n_words, np.uint32)`.
fn seed_sequence_state(seed: u64, n_words: usize) -> Vec<u32> {
    // `_coerce_to_uint32_array`: little-endian 32-bit words, at least one.
    let mut entropy = vec![seed as u32];
    if seed >> 32 != 0 {
        entropy.push((seed >> 32) as u32);
    }
    let mut pool = [0u32; POOL_SIZE];
    let mut hash_const = INIT_A;
    for (i, slot) in pool.iter_mut().enumerate() {
        *slot = hashmix(entropy.get(i).copied().unwrap_or(0), &mut hash_const);
    }
    for i_src in 0..POOL_SIZE {
        for i_dst in 0..POOL_SIZE {
            if i_src != i_dst {
                let h = hashmix(pool[i_src], &mut hash_const);
                pool[i_dst] = mix(pool[i_dst], h);
            }
        }
    }
    for &e in entropy.iter().skip(POOL_SIZE) {
        for slot in pool.iter_mut() {
            let h = hashmix(e, &mut hash_const);
            *slot = mix(*slot, h);
        }
    }
    let mut hash_const = INIT_B;
    (0..n_words)
        .map(|i| {
            let mut v = pool[i % POOL_SIZE] ^ hash_const;
            hash_const = hash_const.wrapping_mul(MULT_B);
            v = v.wrapping_mul(hash_const);
            v ^ (v >> XSHIFT)
        })
        .collect()
}

impl NpRandom {
    /// The generator Gymnasium's `reset(seed=seed)` creates.
    pub fn from_seed(seed: u64) -> Self {
        let w = seed_sequence_state(seed, 8);
        // generate_state(4, uint64) views pairs of u32 words as little-endian u64s.
        let u = |i: usize| u64::from(w[2 * i]) | (u64::from(w[2 * i + 1]) << 32);
        let initstate = (u128::from(u(0)) << 64) | u128::from(u(1));
        let initseq = (u128::from(u(2)) << 64) | u128::from(u(3));
        // pcg_setseq_128_srandom_r
        let mut rng = NpRandom { state: 0, inc: (initseq << 1) | 1 };
        rng.step();
        rng.state = rng.state.wrapping_add(initstate);
        rng.step();
        rng
    }

    fn step(&mut self) {
        self.state = self.state.wrapping_mul(PCG_MULT).wrapping_add(self.inc);
    }

    /// Next 64 random bits (XSL-RR output of the advanced state).
    pub fn next_u64(&mut self) -> u64 {
        self.step();
        let s = self.state;
        let x = ((s >> 64) as u64) ^ (s as u64);
        x.rotate_right((s >> 122) as u32)
    }

    /// A double in [0, 1) with 53 random bits (numpy `next_double`).
    pub fn next_double(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / 9_007_199_254_740_992.0)
    }

    /// `Generator.uniform(low, high)`: `low + (high - low) * next_double()`.
    pub fn uniform(&mut self, low: f64, high: f64) -> f64 {
        low + (high - low) * self.next_double()
    }

    /// A standard normal draw by the polar Box-Muller method. This is *not* NumPy's ziggurat:
    /// only the uniform draws of this type match NumPy.
    pub fn normal(&mut self) -> f64 {
        loop {
            let x = 2.0 * self.next_double() - 1.0;
            let y = 2.0 * self.next_double() - 1.0;
            let r2 = x * x + y * y;
            if r2 > 0.0 && r2 < 1.0 {
                return x * (-2.0 * r2.ln() / r2).sqrt();
            }
        }
    }

    /// A uniform index in `0..n` (by multiply-shift; not NumPy's `integers`).
    pub fn below(&mut self, n: usize) -> usize {
        ((u128::from(self.next_u64()) * n as u128) >> 64) as usize
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Printed by numpy 2.4.6:
    /// `np.random.Generator(np.random.PCG64(np.random.SeedSequence(s))).random(3)`.
    #[test]
    fn matches_numpy_default_rng() {
        let cases: [(u64, [f64; 3]); 3] = [
            (0, [0.6369616873214543, 0.2697867137638703, 0.04097352393619469]),
            (42, [0.7739560485559633, 0.4388784397520523, 0.8585979199113825]),
            (12345678901, [0.8361377783790088, 0.3167040550006629, 0.06486628578971165]),
        ];
        for (seed, want) in cases {
            let mut r = NpRandom::from_seed(seed);
            for w in want {
                assert_eq!(r.next_double(), w, "seed {seed}");
            }
        }
    }
}
