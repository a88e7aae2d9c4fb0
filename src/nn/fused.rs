//! Fused CPU kernels for the two activations that dominate DTR's elementwise time: the
//! attention softmax and the critics' Mish. burn's versions are chains of elementwise ops, each
//! a pass over memory with libm's scalar `expf` (about 10 ns an element here; a small DTR step
//! spends more time in the attention softmax than in its score product). On a CPU device these
//! compute the value in one host pass with a vectorizable exp, and, when the input is on the
//! autodiff graph, attach the exact derivative by linearization:
//!
//! `y = f(x)₀ + J(x)₀ · (x − detach(x))`
//!
//! The second term is zero in value, so `y` equals `f(x)`, and its gradient is `J(x)ᵀ g`, the
//! function's own backward pass, with a handful of cheap tracked ops instead of the chain's
//! (burn 0.22 picks the backend at run time and offers no custom autodiff op to user code).
//! Other devices (wgpu, CUDA) keep burn's ops.

use burn::prelude::*;
use burn::tensor::TensorData;

/// The value above which Mish is the identity to f32 precision (burn and the authors' torch
/// clamp the exponent there too).
const MISH_LINEAR_FROM: f32 = 20.0;

/// softmax over the last axis (the attention weights).
pub fn softmax_last<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let device = x.device();
    if !on_cpu(&device) {
        return burn::tensor::activation::softmax(x, D - 1);
    }
    let dims = x.dims();
    let n = dims[D - 1];
    let mut v = values(&x);
    host::softmax_rows(&mut v, n);
    let p = Tensor::<D>::from_data(TensorData::new(v, dims), &device);
    if !tracked(&x) {
        return p;
    }
    // J δ = p ⊙ (δ − Σ p ⊙ δ): the softmax Jacobian-vector product, δ = 0 in value.
    let delta = x.clone() - x.detach();
    let pd = p.clone() * delta;
    p.clone() + pd.clone() - p * pd.sum_dim(D - 1)
}

/// Mish, x · tanh(softplus(x)) (the authors' critic activation).
pub fn mish<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let device = x.device();
    if !on_cpu(&device) {
        return super::critic::mish_ops(x);
    }
    let dims = x.dims();
    let v = values(&x);
    let track = tracked(&x);
    let mut slope = if track { vec![0f32; v.len()] } else { Vec::new() };
    let mut y = v;
    host::mish(&mut y, track.then_some(slope.as_mut_slice()));
    let y = Tensor::<D>::from_data(TensorData::new(y, dims), &device);
    if !track {
        return y;
    }
    let slope = Tensor::<D>::from_data(TensorData::new(slope, dims), &device);
    y + slope * (x.clone() - x.detach())
}

fn on_cpu(device: &Device) -> bool {
    super::dropout::is_cpu(device)
}

/// Whether `x` may be on the autodiff graph. burn's `is_require_grad` is true only for leaves
/// (an activation derived from weights says false), so every tensor of an autodiff device is
/// linearized; off the graph the extra ops are a few cheap passes.
fn tracked<const D: usize>(x: &Tensor<D>) -> bool {
    x.device().is_autodiff()
}

fn values<const D: usize>(x: &Tensor<D>) -> Vec<f32> {
    x.clone().into_data().convert::<f32>().try_into_vec::<f32>().expect("an f32 tensor")
}

/// The host kernels, compiled twice on x86-64: for AVX2 + FMA (picked at run time) and for the
/// baseline. Both do the same IEEE operations in the same order, so they give the same bits.
mod host {
    use super::MISH_LINEAR_FROM;

    /// Row-wise softmax of `v` in rows of `n`.
    pub fn softmax_rows(v: &mut [f32], n: usize) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has the features the function is compiled for.
            unsafe { softmax_rows_avx2(v, n) };
            return;
        }
        softmax_rows_body(v, n);
    }

    /// Mish of `v` in place; with `slope`, also its derivative there.
    pub fn mish(v: &mut [f32], slope: Option<&mut [f32]>) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: as above.
            unsafe { mish_avx2(v, slope) };
            return;
        }
        mish_body(v, slope);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn softmax_rows_avx2(v: &mut [f32], n: usize) {
        softmax_rows_body(v, n);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn mish_avx2(v: &mut [f32], slope: Option<&mut [f32]>) {
        mish_body(v, slope);
    }

    #[inline(always)]
    fn softmax_rows_body(v: &mut [f32], n: usize) {
        for row in v.chunks_exact_mut(n.max(1)) {
            let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            for e in row.iter_mut() {
                *e = exp(*e - max);
            }
            let sum: f32 = row.iter().sum();
            for e in row.iter_mut() {
                *e /= sum;
            }
        }
    }

    #[inline(always)]
    fn mish_body(v: &mut [f32], slope: Option<&mut [f32]>) {
        // With n = eˣ: tanh(softplus x) = t = p / (p + 2), p = n² + 2n; the derivative is
        // t + x (1 − t²) σ(x), σ = n / (1 + n).
        match slope {
            Some(d) => {
                for (x, d) in v.iter_mut().zip(d.iter_mut()) {
                    let n = exp(x.min(MISH_LINEAR_FROM));
                    let p = n * (n + 2.0);
                    let t = p / (p + 2.0);
                    *d = t + *x * (1.0 - t * t) * (n / (1.0 + n));
                    *x *= t;
                }
            }
            None => {
                for x in v.iter_mut() {
                    let n = exp(x.min(MISH_LINEAR_FROM));
                    let p = n * (n + 2.0);
                    *x *= p / (p + 2.0);
                }
            }
        }
    }

    /// eˣ to about 2 ulp (Cephes' `expf`: x = k ln 2 + r, |r| ≤ ln 2 / 2, a degree-5
    /// polynomial for eʳ, then 2ᵏ by the exponent bits); 0 below −87.3 (where f32 underflows
    /// to subnormals), +∞ above 88.7. Branch-free, so loops of it vectorize.
    #[inline(always)]
    pub fn exp(x: f32) -> f32 {
        const LOG2E: f32 = std::f32::consts::LOG2_E;
        const LN2_HI: f32 = 0.693_359_4;
        const LN2_LO: f32 = -2.121_944_4e-4;
        const ROUND: f32 = 12_582_912.0; // 1.5 · 2²³: adding it rounds to an integer
        let xc = x.clamp(-87.3, 88.7);
        let k = (xc * LOG2E + ROUND) - ROUND;
        let r = xc - k * LN2_HI - k * LN2_LO;
        let mut p = 1.987_569_1e-4;
        p = p * r + 1.398_199_9e-3;
        p = p * r + 8.333_452e-3;
        p = p * r + 4.166_579_6e-2;
        p = p * r + 1.666_666_5e-1;
        p = p * r + 0.5; // Cephes: 5.0000001201e-1, which is 0.5 in f32
        let er = p * (r * r) + r + 1.0;
        let scale = f32::from_bits(((k as i32 + 127) << 23) as u32);
        let y = er * scale;
        if x < -87.3 {
            0.0
        } else if x > 88.7 {
            f32::INFINITY
        } else {
            y
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_within_two_ulp_of_libm_and_exact_at_the_ends() {
        let mut worst = 0f64;
        for i in -87_000..88_000 {
            let x = i as f32 * 1e-3 + 0.000_37;
            let want = f64::from(x).exp();
            let got = f64::from(host::exp(x));
            worst = worst.max(((got - want) / want).abs());
        }
        assert!(worst < 2.5e-7, "relative error {worst}");
        assert_eq!(host::exp(0.0), 1.0);
        assert_eq!(host::exp(-1e4), 0.0);
        assert_eq!(host::exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(host::exp(100.0), f32::INFINITY);
    }

    fn grads_of(
        f: impl Fn(Tensor<2>) -> Tensor<2>,
        x: &[f32],
        shape: [usize; 2],
        weights: &[f32],
    ) -> (Vec<f32>, Vec<f32>) {
        let device = Device::flex().autodiff();
        let x = Tensor::<2>::from_data(TensorData::new(x.to_vec(), shape), &device).require_grad();
        let w = Tensor::<2>::from_data(TensorData::new(weights.to_vec(), shape), &device);
        // Through an op first: inside a network the input is an activation, not a leaf.
        let y = f(x.clone().mul_scalar(2.0)).mul_scalar(0.5);
        let value = y.clone().into_data().try_into_vec::<f32>().unwrap();
        let grads = (y * w).sum().backward();
        let g = x.grad(&grads).expect("x has a gradient").into_data().try_into_vec::<f32>().unwrap();
        (value, g)
    }

    fn close(a: &[f32], b: &[f32], tol: f32) {
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() <= tol * (1.0 + y.abs()), "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn fused_softmax_and_its_gradient_equal_burns() {
        // Rows with a masked entry (−1e4, as the attention bias), a large spread, and ties.
        let x = [0.3, -1.2, 2.0, -1e4, 5.0, 5.0, -3.0, 0.0, 1.0, 2.0, 3.0, 4.0];
        let w = [0.5, -1.0, 2.0, 0.7, 0.1, -0.3, 1.5, 0.2, -2.0, 1.0, 0.0, 3.0];
        let (v, g) = grads_of(softmax_last, &x, [3, 4], &w);
        let (v0, g0) = grads_of(|t| burn::tensor::activation::softmax(t, 1), &x, [3, 4], &w);
        close(&v, &v0, 1e-6);
        close(&g, &g0, 1e-6);
        assert_eq!(v[3], 0.0);
    }

    #[test]
    fn fused_mish_and_its_gradient_equal_the_op_chain() {
        let x = [-30.0, -5.0, -1.0, -0.1, 0.0, 0.2, 1.0, 3.0, 19.0, 25.0];
        let w = [1.0, 2.0, -1.0, 0.5, 1.5, -2.0, 1.0, 0.3, 1.0, -1.0];
        let (v, g) = grads_of(mish, &x, [2, 5], &w);
        let (v0, g0) = grads_of(crate::nn::critic::mish_ops, &x, [2, 5], &w);
        close(&v, &v0, 1e-6);
        close(&g, &g0, 1e-5);
        // And without the graph.
        let plain = |f: fn(Tensor<2>) -> Tensor<2>| {
            f(Tensor::<2>::from_data(TensorData::new(x.to_vec(), [2, 5]), &Device::flex()))
                .into_data()
                .try_into_vec::<f32>()
                .unwrap()
        };
        close(&plain(mish), &plain(crate::nn::critic::mish_ops), 1e-6);
    }
}
