//! A small multilayer perceptron with a hand-written backward pass and Adam.
//!
//! Why by hand: DESIGN.md measured a hand-written MLP (matrixmultiply GEMMs,
//! a rational tanh) at 5–10× the speed of candle or burn at these sizes
//! (18 → 96 → 64 → n, minibatches of thousands), where framework overhead
//! and `f32::tanh` dominate. The backward pass is checked against finite
//! differences in the tests.
//!
//! Layout: parameters in one flat `Vec<f32>`, per layer the weights
//! `[out][in]` row-major then the bias `[out]`. Hidden layers use tanh, the
//! last layer is linear. Batches are row-major `[batch][features]`.

use rand::Rng;
use rand_distr::StandardNormal;

/// tanh by the 13/6 rational approximation used by Eigen and XLA for `f32`
/// (error a few ulp, checked < 1e-6 in the tests); 2–3× faster than
/// `f32::tanh`, which was the hot spot of the update.
#[inline]
pub fn fast_tanh(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    const A: [f32; 7] = [
        4.893_524_6e-3,
        6.372_619_3e-4,
        1.485_722_4e-5,
        5.122_297e-8,
        -8.604_672e-11,
        2.000_188e-13,
        -2.760_768_5e-16,
    ];
    const B: [f32; 4] = [4.893_525e-3, 2.268_434_6e-3, 1.185_347_1e-4, 1.198_258_4e-6];
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let mut p = A[6];
    for c in A[..6].iter().rev() {
        p = p * x2 + c;
    }
    let mut q = B[3];
    for c in B[..3].iter().rev() {
        q = q * x2 + c;
    }
    x * p / q
}

/// Network shape and parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    /// Layer widths, input first: e.g. `[18, 96, 64, 4]`.
    pub sizes: Vec<usize>,
    /// All parameters, see the module doc.
    pub params: Vec<f32>,
}

/// Activations kept by the forward pass for the backward pass.
#[derive(Debug, Clone, Default)]
pub struct Cache {
    /// Per layer input to that layer (layer 0: the batch input), then the output.
    acts: Vec<Vec<f32>>,
    batch: usize,
}

impl Cache {
    /// The network's output for the batch, `[batch][out]`.
    pub fn output(&self) -> &[f32] {
        self.acts.last().map_or(&[], |v| v.as_slice())
    }
}

/// `c[m][n] = a[m][k]·b[k][n] + beta·c` with arbitrary strides of `a` and `b`
/// (element strides: row `rs*`, column `cs*`); `c` is dense row-major.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    rsa: isize,
    csa: isize,
    b: &[f32],
    rsb: isize,
    csb: isize,
    beta: f32,
    c: &mut [f32],
) {
    // Every caller passes dense matrices (one stride 1, the other the row
    // length), so these length checks bound every element the GEMM touches.
    assert!(
        a.len() >= m * k && b.len() >= k * n && c.len() >= m * n,
        "gemm shapes"
    );
    // SAFETY: the pointers come from live slices whose lengths were checked
    // above against the extents the strides address; `c` does not alias `a`/`b`
    // (it is a distinct `&mut`).
    #[allow(unsafe_code)]
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            rsa,
            csa,
            b.as_ptr(),
            rsb,
            csb,
            beta,
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

impl Mlp {
    /// A network with orthogonal-like scaled Gaussian init (std `gain/√fan_in`);
    /// the last layer's gain is `out_gain` (small for a policy's mean).
    pub fn new(sizes: &[usize], out_gain: f32, rng: &mut impl Rng) -> Mlp {
        assert!(sizes.len() >= 2, "an MLP has an input and an output");
        let mut params = Vec::new();
        let layers = sizes.len() - 1;
        for l in 0..layers {
            let (fan_in, fan_out) = (sizes[l], sizes[l + 1]);
            let gain = if l + 1 == layers { out_gain } else { 1.0 };
            let std = gain / (fan_in as f32).sqrt();
            params.extend((0..fan_in * fan_out).map(|_| std * rng.sample::<f32, _>(StandardNormal)));
            params.extend(std::iter::repeat_n(0.0, fan_out));
        }
        Mlp {
            sizes: sizes.to_vec(),
            params,
        }
    }

    /// Number of inputs.
    pub fn inputs(&self) -> usize {
        self.sizes[0]
    }

    /// Number of outputs.
    pub fn outputs(&self) -> usize {
        self.sizes[self.sizes.len() - 1]
    }

    /// Offsets of layer `l`'s weights and bias in `params`.
    pub fn layer_offsets(&self, l: usize) -> (usize, usize) {
        let mut off = 0;
        for i in 0..l {
            off += self.sizes[i] * self.sizes[i + 1] + self.sizes[i + 1];
        }
        (off, off + self.sizes[l] * self.sizes[l + 1])
    }

    /// Forward pass over a batch `[batch][inputs]`, keeping what backward needs.
    pub fn forward(&self, input: &[f32], cache: &mut Cache) {
        let batch = input.len() / self.inputs();
        cache.batch = batch;
        cache.acts.resize(self.sizes.len(), Vec::new());
        cache.acts[0].clear();
        cache.acts[0].extend_from_slice(input);
        let layers = self.sizes.len() - 1;
        for l in 0..layers {
            let (fan_in, fan_out) = (self.sizes[l], self.sizes[l + 1]);
            let (w_off, b_off) = self.layer_offsets(l);
            let (w, b) = (&self.params[w_off..b_off], &self.params[b_off..b_off + fan_out]);
            let (prev, rest) = cache.acts.split_at_mut(l + 1);
            let x = &prev[l];
            let y = &mut rest[0];
            y.clear();
            for _ in 0..batch {
                y.extend_from_slice(b);
            }
            // y[batch][out] += x[batch][in] · wᵀ
            gemm(
                batch,
                fan_in,
                fan_out,
                x,
                fan_in as isize,
                1,
                w,
                1,
                fan_in as isize,
                1.0,
                y,
            );
            if l + 1 < layers {
                y.iter_mut().for_each(|v| *v = fast_tanh(*v));
            }
        }
    }

    /// Forward without keeping a cache (inference).
    pub fn predict(&self, input: &[f32]) -> Vec<f32> {
        let mut cache = Cache::default();
        self.forward(input, &mut cache);
        cache.acts.pop().unwrap_or_default()
    }

    /// Backward pass: given dLoss/dOutput `[batch][out]`, add dLoss/dParams into `grad`.
    pub fn backward(&self, cache: &Cache, d_output: &[f32], grad: &mut [f32]) {
        let batch = cache.batch;
        let layers = self.sizes.len() - 1;
        let mut delta = d_output.to_vec();
        let mut next = Vec::new();
        for l in (0..layers).rev() {
            let (fan_in, fan_out) = (self.sizes[l], self.sizes[l + 1]);
            let (w_off, b_off) = self.layer_offsets(l);
            let x = &cache.acts[l];
            // dW[out][in] += deltaᵀ[out][batch] · x[batch][in]
            gemm(
                fan_out,
                batch,
                fan_in,
                &delta,
                1,
                fan_out as isize,
                x,
                fan_in as isize,
                1,
                1.0,
                &mut grad[w_off..b_off],
            );
            let gb = &mut grad[b_off..b_off + fan_out];
            for row in delta.chunks_exact(fan_out) {
                for (g, d) in gb.iter_mut().zip(row) {
                    *g += d;
                }
            }
            if l > 0 {
                // dx[batch][in] = delta[batch][out] · w[out][in], then through tanh.
                next.clear();
                next.resize(batch * fan_in, 0.0);
                let w = &self.params[w_off..b_off];
                gemm(
                    batch,
                    fan_out,
                    fan_in,
                    &delta,
                    fan_out as isize,
                    1,
                    w,
                    fan_in as isize,
                    1,
                    0.0,
                    &mut next,
                );
                for (d, a) in next.iter_mut().zip(x) {
                    *d *= 1.0 - a * a;
                }
                std::mem::swap(&mut delta, &mut next);
            }
        }
    }
}

/// Adam (Kingma & Ba) with bias correction.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
    t: i32,
    /// Step size.
    pub lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
}

impl Adam {
    /// Adam for `n` parameters.
    pub fn new(n: usize, lr: f32) -> Adam {
        Adam {
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }

    /// One update of `params` with `grad`.
    pub fn step(&mut self, params: &mut [f32], grad: &[f32]) {
        self.t += 1;
        let c1 = 1.0 - self.beta1.powi(self.t);
        let c2 = 1.0 - self.beta2.powi(self.t);
        let step = self.lr * c2.sqrt() / c1;
        for i in 0..params.len() {
            self.m[i] = self.beta1 * self.m[i] + (1.0 - self.beta1) * grad[i];
            self.v[i] = self.beta2 * self.v[i] + (1.0 - self.beta2) * grad[i] * grad[i];
            params[i] -= step * self.m[i] / (self.v[i].sqrt() + self.eps);
        }
    }
}

/// Scale `grad` so that its L2 norm is at most `max_norm`; returns the norm before.
pub fn clip_grad_norm(grad: &mut [f32], max_norm: f32) -> f32 {
    let norm = grad.iter().map(|g| g * g).sum::<f32>().sqrt();
    if norm > max_norm {
        let s = max_norm / norm;
        grad.iter_mut().for_each(|g| *g *= s);
    }
    norm
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn fast_tanh_is_accurate() {
        let mut worst: f32 = 0.0;
        for i in -20000..=20000 {
            let x = i as f32 * 1e-3;
            worst = worst.max((fast_tanh(x) - x.tanh()).abs());
        }
        assert!(worst < 1e-6, "{worst}");
    }

    #[test]
    fn backward_matches_finite_differences() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let net = Mlp::new(&[5, 7, 6, 3], 1.0, &mut rng);
        let batch = 4;
        let x: Vec<f32> = (0..batch * 5).map(|_| rng.sample(StandardNormal)).collect();
        let target: Vec<f32> = (0..batch * 3).map(|_| rng.sample(StandardNormal)).collect();
        // Loss = ½ Σ (y − t)²; use f64 for the finite differences of an f32 net.
        let loss = |net: &Mlp| -> f64 {
            let y = net.predict(&x);
            y.iter()
                .zip(&target)
                .map(|(a, b)| 0.5 * f64::from(a - b).powi(2))
                .sum()
        };
        let mut cache = Cache::default();
        net.forward(&x, &mut cache);
        let d: Vec<f32> = cache.output().iter().zip(&target).map(|(a, b)| a - b).collect();
        let mut grad = vec![0.0; net.params.len()];
        net.backward(&cache, &d, &mut grad);
        let h = 1e-2f32;
        let mut worst = 0.0f64;
        for i in 0..net.params.len() {
            let mut p = net.clone();
            p.params[i] += h;
            let up = loss(&p);
            p.params[i] -= 2.0 * h;
            let down = loss(&p);
            let numeric = (up - down) / (2.0 * f64::from(h));
            let err = (numeric - f64::from(grad[i])).abs() / (1e-2 + numeric.abs());
            worst = worst.max(err);
        }
        assert!(worst < 2e-2, "worst relative error {worst}");
    }

    #[test]
    fn adam_fits_a_line() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut net = Mlp::new(&[1, 16, 1], 1.0, &mut rng);
        let mut adam = Adam::new(net.params.len(), 1e-2);
        let x: Vec<f32> = (0..64).map(|i| i as f32 / 32.0 - 1.0).collect();
        let t: Vec<f32> = x.iter().map(|v| 0.5 * v + 0.25).collect();
        let mut cache = Cache::default();
        let mut last = f32::MAX;
        for _ in 0..500 {
            net.forward(&x, &mut cache);
            let d: Vec<f32> = cache
                .output()
                .iter()
                .zip(&t)
                .map(|(y, t)| (y - t) / 64.0)
                .collect();
            last = d.iter().map(|v| v * v * 64.0 * 64.0).sum::<f32>() / 64.0;
            let mut g = vec![0.0; net.params.len()];
            net.backward(&cache, &d, &mut g);
            adam.step(&mut net.params, &g);
        }
        assert!(last < 1e-3, "mse {last}");
    }
}
