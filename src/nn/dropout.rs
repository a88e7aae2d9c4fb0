//! Dropout with masks drawn from a seeded, counter-based generator instead of burn's tensor RNG.
//!
//! Why: burn 0.22's `Dropout` draws a Bernoulli tensor through the backend's global RNG; on
//! flex that took about half of a Decision Transformer's training forward pass
//! (rust-stack.md §1.10), and the global RNG cannot be saved, so a resumed run could not draw
//! the same masks. Here a mask is 16-bit uniform words from SplitMix64 compared against
//! round(p·65536) (p = 0.1 drops with probability 0.100006), filled on the host in parallel
//! chunks whose streams depend only on (seed, call index, chunk), then scaled by 1/(1 − p) as
//! PyTorch does. The same (seed, step) therefore gives the same masks on any thread count,
//! before and after a resume. On a GPU device the mask would cross the bus each call, so there
//! the tensor RNG is used instead.

use burn::prelude::*;
use burn::tensor::{Distribution, TensorData};
use rayon::prelude::*;

/// Elements per parallel chunk of a mask.
const CHUNK: usize = 1 << 16;

/// A dropout source: off (evaluation) or on with probability `p` and a seed.
#[derive(Debug, Clone)]
pub struct Dropout {
    p: f64,
    seed: u64,
    calls: u64,
}

impl Dropout {
    /// No dropout: `apply` returns its input.
    pub fn off() -> Dropout {
        Dropout { p: 0.0, seed: 0, calls: 0 }
    }

    /// Dropout with probability `p`, masks derived from `seed` (callers pass a per-step seed).
    pub fn new(p: f64, seed: u64) -> Dropout {
        Dropout { p, seed, calls: 0 }
    }

    /// Whether this source drops anything.
    pub fn is_on(&self) -> bool {
        self.p > 0.0
    }

    /// Zeroes each element with probability p and scales the rest by 1/(1 − p).
    pub fn apply<const D: usize>(&mut self, x: Tensor<D>) -> Tensor<D> {
        let dims = x.dims();
        self.masked(x, dims, None)
    }

    /// [`apply`](Self::apply) to the slice at `index` along `axis` of a tensor of shape `full`
    /// (`x` has that shape with `axis` of length 1): the mask is the one `apply` would draw for
    /// the whole tensor at this call, restricted to the slice, so a network that computes only
    /// some positions drops exactly what the full computation would there.
    pub fn apply_at<const D: usize>(
        &mut self,
        x: Tensor<D>,
        full: [usize; D],
        axis: usize,
        index: usize,
    ) -> Tensor<D> {
        self.masked(x, full, Some((axis, index)))
    }

    /// `x` times this call's mask for a tensor of shape `full`, or for its `(axis, index)` slice.
    fn masked<const D: usize>(
        &mut self,
        x: Tensor<D>,
        full: [usize; D],
        slice: Option<(usize, usize)>,
    ) -> Tensor<D> {
        if !self.is_on() {
            return x;
        }
        let call = self.calls;
        self.calls += 1;
        let device = x.device();
        let dims = x.dims();
        if !is_cpu(&device) {
            let keep = Tensor::<D>::random(dims, Distribution::Bernoulli(1.0 - self.p), &device);
            return x * keep.mul_scalar(1.0 / (1.0 - self.p));
        }
        let mut mask = mask_values(full.iter().product(), self.p, self.seed, call);
        if let Some((axis, index)) = slice {
            let inner: usize = full[axis + 1..].iter().product();
            let outer: usize = full[..axis].iter().product();
            mask = (0..outer)
                .flat_map(|o| {
                    let start = (o * full[axis] + index) * inner;
                    mask[start..start + inner].to_vec()
                })
                .collect();
        }
        x * Tensor::<D>::from_data(TensorData::new(mask, dims), &device)
    }
}

/// Whether `device` computes on this machine's CPU (where host-side kernels pay off).
pub(crate) fn is_cpu(device: &Device) -> bool {
    let name = format!("{device:?}").to_lowercase();
    name.contains("flex") || name.contains("ndarray") || name.contains("cpu")
}

/// SplitMix64: a full-period 64-bit generator whose output passes BigCrush; one multiply-xorshift
/// chain per word, so a 16-element chunk stream costs four words.
#[inline]
pub fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The mask values {0, 1/(1 − p)} for `n` elements of call `call` under `seed`.
pub fn mask_values(n: usize, p: f64, seed: u64, call: u64) -> Vec<f32> {
    let threshold = (p * 65536.0).round() as u32;
    let scale = (1.0 / (1.0 - p)) as f32;
    let mut out = vec![0f32; n];
    out.par_chunks_mut(CHUNK).enumerate().for_each(|(c, chunk)| {
        let mut state =
            seed ^ call.wrapping_mul(0xD1B5_4A32_D192_ED03) ^ (c as u64).wrapping_mul(0x8CB9_2BA7_2F3D_8DD7);
        // Warm the stream so that nearby (call, chunk) pairs do not start correlated.
        splitmix64(&mut state);
        for quad in chunk.chunks_mut(4) {
            let word = splitmix64(&mut state);
            for (k, v) in quad.iter_mut().enumerate() {
                let u = ((word >> (16 * k)) & 0xFFFF) as u32;
                *v = if u < threshold { 0.0 } else { scale };
            }
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mask_rate_scale_and_determinism() {
        let m = mask_values(1_000_000, 0.1, 7, 3);
        let dropped = m.iter().filter(|v| **v == 0.0).count() as f64 / m.len() as f64;
        assert!((dropped - 0.1).abs() < 0.002, "drop rate {dropped}");
        assert!(m.iter().all(|v| *v == 0.0 || (*v - 1.0 / 0.9).abs() < 1e-6));
        assert_eq!(m, mask_values(1_000_000, 0.1, 7, 3));
        assert_ne!(m, mask_values(1_000_000, 0.1, 7, 4));
        assert_ne!(m, mask_values(1_000_000, 0.1, 8, 3));
        // The mean of the scaled mask is 1, so dropout keeps the expected activation.
        let mean = m.iter().map(|v| f64::from(*v)).sum::<f64>() / m.len() as f64;
        assert!((mean - 1.0).abs() < 0.003, "mean {mean}");
    }
}
