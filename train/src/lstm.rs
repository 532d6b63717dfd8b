//! A stacked-LSTM window classifier with a hand-written, batched
//! backpropagation through time (the detectors of issue 5).
//!
//! Why by hand: DESIGN.md measured candle-nn's LSTM at ≈ 150 windows/s for
//! this size (96 → 64, 100 steps, batch 128) — about 9 GFLOP/s, because every
//! time step is a small framework op. Here a layer's input projection for all
//! time steps is one GEMM (`[T·B, I] × [I, 4H]`), each step adds one
//! `[B, H] × [H, 4H]` GEMM and a fused gate loop, and the backward pass needs
//! one GEMM per step plus three large ones per layer. Batches are split over
//! the rayon threads (data parallel, one workspace each). The backward pass is
//! checked against finite differences in the tests.
//!
//! Model: input normalization `(x − mean) / std` → LSTM layers (gates
//! i, f, g, o as PyTorch; cell `c = f·c + i·g`, `h = o·tanh(c)`, zero initial
//! state at the start of every window) → linear head on the last hidden state
//! of the top layer → class logits (softmax in the ONNX export).
//!
//! Parameter layout (one flat `Vec<f32>`): per layer `W [4H][I]`, `R [4H][H]`,
//! `b [4H]` (gate chunks i, f, g, o), then the head `Wh [C][H_top]`, `bh [C]`.
//! Windows are time-major: `x[t][b][i]`.

use rand::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::nn::{fast_tanh, gemm};

#[inline]
fn sigmoid(x: f32) -> f32 {
    0.5 + 0.5 * fast_tanh(0.5 * x)
}

/// Sizes of a classifier.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LstmShape {
    /// Features per time step.
    pub inputs: usize,
    /// Hidden size of each LSTM layer, bottom first.
    pub hidden: Vec<usize>,
    /// Classes of the head.
    pub classes: usize,
}

impl LstmShape {
    /// Input width of layer `l`.
    pub fn layer_input_width(&self, l: usize) -> usize {
        self.layer_input(l)
    }

    fn layer_input(&self, l: usize) -> usize {
        if l == 0 {
            self.inputs
        } else {
            self.hidden[l - 1]
        }
    }

    /// Hidden size of the top layer.
    pub fn top(&self) -> usize {
        *self.hidden.last().unwrap_or(&0)
    }

    /// Number of parameters.
    pub fn param_count(&self) -> usize {
        let layers: usize = (0..self.hidden.len())
            .map(|l| {
                let (i, h) = (self.layer_input(l), self.hidden[l]);
                4 * h * (i + h + 1)
            })
            .sum();
        layers + self.classes * (self.top() + 1)
    }
}

/// Offsets of one layer's parameters.
#[derive(Debug, Clone, Copy)]
pub struct LayerParams {
    /// Start of `W [4H][I]`.
    pub w: usize,
    /// Start of `R [4H][H]`.
    pub r: usize,
    /// Start of `b [4H]`.
    pub b: usize,
    /// `I`.
    pub input: usize,
    /// `H`.
    pub hidden: usize,
}

/// The classifier: shape, parameters and the input normalization.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LstmClassifier {
    /// Sizes.
    pub shape: LstmShape,
    /// Parameters, see the module doc.
    pub params: Vec<f32>,
    /// Per-feature mean subtracted from the raw input.
    pub input_mean: Vec<f32>,
    /// Per-feature scale the centred input is divided by (> 0).
    pub input_std: Vec<f32>,
}

/// One layer's activations over a window batch, kept for the backward pass.
#[derive(Debug, Clone, Default)]
struct LayerCache {
    /// Activated gates i, f, g, o: `[T][B][4H]`.
    gates: Vec<f32>,
    /// Cell state `[T][B][H]`.
    c: Vec<f32>,
    /// Hidden state (the layer's output) `[T][B][H]`.
    h: Vec<f32>,
}

/// Buffers of one forward/backward pass (reused between batches).
#[derive(Debug, Clone, Default)]
pub struct Workspace {
    batch: usize,
    steps: usize,
    x: Vec<f32>,
    layers: Vec<LayerCache>,
    logits: Vec<f32>,
    dz: Vec<f32>,
    dh_above: Vec<f32>,
    dh_below: Vec<f32>,
    dh_next: Vec<f32>,
    dc_next: Vec<f32>,
}

impl Workspace {
    /// Logits of the last forward pass, `[B][C]`.
    pub fn logits(&self) -> &[f32] {
        &self.logits
    }
}

fn resize(v: &mut Vec<f32>, n: usize) {
    v.clear();
    v.resize(n, 0.0);
}

impl LstmClassifier {
    /// A fresh classifier: weights uniform in ±1/√H (PyTorch's default), the
    /// forget-gate bias 1 (remember by default), identity normalization.
    pub fn new(shape: LstmShape, rng: &mut impl Rng) -> LstmClassifier {
        let mut params = vec![0.0f32; shape.param_count()];
        let mut net = LstmClassifier {
            input_mean: vec![0.0; shape.inputs],
            input_std: vec![1.0; shape.inputs],
            shape,
            params: Vec::new(),
        };
        for l in 0..net.shape.hidden.len() {
            let p = net.layer(l);
            let k = 1.0 / (p.hidden as f32).sqrt();
            for v in &mut params[p.w..p.b + 4 * p.hidden] {
                *v = rng.gen_range(-k..k);
            }
            for v in &mut params[p.b + p.hidden..p.b + 2 * p.hidden] {
                *v = 1.0;
            }
        }
        let (wh, bh) = net.head();
        let k = 1.0 / (net.shape.top() as f32).sqrt();
        for v in &mut params[wh..bh] {
            *v = rng.gen_range(-k..k);
        }
        net.params = params;
        net
    }

    /// Offsets of layer `l`.
    pub fn layer(&self, l: usize) -> LayerParams {
        let mut off = 0;
        for j in 0..l {
            let (i, h) = (self.shape.layer_input(j), self.shape.hidden[j]);
            off += 4 * h * (i + h + 1);
        }
        let (input, hidden) = (self.shape.layer_input(l), self.shape.hidden[l]);
        LayerParams {
            w: off,
            r: off + 4 * hidden * input,
            b: off + 4 * hidden * (input + hidden),
            input,
            hidden,
        }
    }

    /// Offsets of the head's `Wh` and `bh`.
    pub fn head(&self) -> (usize, usize) {
        let layers = self.shape.hidden.len();
        let last = self.layer(layers - 1);
        let wh = last.b + 4 * last.hidden;
        (wh, wh + self.shape.classes * self.shape.top())
    }

    /// Forward pass over `batch` windows of `steps` steps, `raw` time-major
    /// `[T][B][I]` in physical units; the logits are in `ws.logits()`.
    pub fn forward(&self, raw: &[f32], batch: usize, steps: usize, ws: &mut Workspace) {
        let ni = self.shape.inputs;
        assert_eq!(raw.len(), steps * batch * ni, "window batch shape");
        ws.batch = batch;
        ws.steps = steps;
        ws.x.clear();
        ws.x.extend(raw.chunks_exact(ni).flat_map(|row| {
            row.iter()
                .zip(&self.input_mean)
                .zip(&self.input_std)
                .map(|((v, m), s)| (v - m) / s)
        }));
        ws.layers
            .resize_with(self.shape.hidden.len(), LayerCache::default);
        let tb = steps * batch;
        for l in 0..self.shape.hidden.len() {
            let p = self.layer(l);
            let h4 = 4 * p.hidden;
            let (below, rest) = ws.layers.split_at_mut(l);
            let cache = &mut rest[0];
            let input: &[f32] = if l == 0 { &ws.x } else { &below[l - 1].h };
            resize(&mut cache.gates, tb * h4);
            resize(&mut cache.c, tb * p.hidden);
            resize(&mut cache.h, tb * p.hidden);
            // Input projection of every step at once: Z = X·Wᵀ.
            let w = &self.params[p.w..p.r];
            gemm(
                tb,
                p.input,
                h4,
                input,
                p.input as isize,
                1,
                w,
                1,
                p.input as isize,
                0.0,
                &mut cache.gates,
            );
            let bias = &self.params[p.b..p.b + h4];
            let r = &self.params[p.r..p.b];
            for t in 0..steps {
                let (past_h, now_h) = cache.h.split_at_mut(t * batch * p.hidden);
                let z = &mut cache.gates[t * batch * h4..(t + 1) * batch * h4];
                if t > 0 {
                    let h_prev = &past_h[(t - 1) * batch * p.hidden..];
                    gemm(
                        batch,
                        p.hidden,
                        h4,
                        h_prev,
                        p.hidden as isize,
                        1,
                        r,
                        1,
                        p.hidden as isize,
                        1.0,
                        z,
                    );
                }
                let (past_c, now_c) = cache.c.split_at_mut(t * batch * p.hidden);
                for b in 0..batch {
                    let zb = &mut z[b * h4..(b + 1) * h4];
                    for j in 0..p.hidden {
                        let i = sigmoid(zb[j] + bias[j]);
                        let f = sigmoid(zb[p.hidden + j] + bias[p.hidden + j]);
                        let g = fast_tanh(zb[2 * p.hidden + j] + bias[2 * p.hidden + j]);
                        let o = sigmoid(zb[3 * p.hidden + j] + bias[3 * p.hidden + j]);
                        zb[j] = i;
                        zb[p.hidden + j] = f;
                        zb[2 * p.hidden + j] = g;
                        zb[3 * p.hidden + j] = o;
                        let k = b * p.hidden + j;
                        let c_prev = if t > 0 {
                            past_c[(t - 1) * batch * p.hidden + k]
                        } else {
                            0.0
                        };
                        let c = f * c_prev + i * g;
                        now_c[k] = c;
                        now_h[k] = o * fast_tanh(c);
                    }
                }
            }
        }
        let top = self.shape.top();
        let nc = self.shape.classes;
        let (wh, bh) = self.head();
        let last = &ws.layers[self.shape.hidden.len() - 1].h[(steps - 1) * batch * top..];
        resize(&mut ws.logits, batch * nc);
        gemm(
            batch,
            top,
            nc,
            last,
            top as isize,
            1,
            &self.params[wh..bh],
            1,
            top as isize,
            0.0,
            &mut ws.logits,
        );
        for row in ws.logits.chunks_exact_mut(nc) {
            for (v, b) in row.iter_mut().zip(&self.params[bh..bh + nc]) {
                *v += b;
            }
        }
    }

    /// Backward pass of the last [`LstmClassifier::forward`] in `ws` for the
    /// loss gradient `d_logits [B][C]`; *adds* the parameter gradient to `grad`.
    pub fn backward(&self, ws: &mut Workspace, d_logits: &[f32], grad: &mut [f32]) {
        let (batch, steps) = (ws.batch, ws.steps);
        let tb = batch * steps;
        let top = self.shape.top();
        let nc = self.shape.classes;
        let (wh, bh) = self.head();
        let layers = self.shape.hidden.len();
        {
            let last = &ws.layers[layers - 1].h[(steps - 1) * batch * top..];
            gemm(
                nc,
                batch,
                top,
                d_logits,
                1,
                nc as isize,
                last,
                top as isize,
                1,
                1.0,
                &mut grad[wh..bh],
            );
        }
        for row in d_logits.chunks_exact(nc) {
            for (g, d) in grad[bh..bh + nc].iter_mut().zip(row) {
                *g += d;
            }
        }
        resize(&mut ws.dh_above, tb * top);
        gemm(
            batch,
            nc,
            top,
            d_logits,
            nc as isize,
            1,
            &self.params[wh..bh],
            top as isize,
            1,
            0.0,
            &mut ws.dh_above[(steps - 1) * batch * top..],
        );
        for l in (0..layers).rev() {
            let p = self.layer(l);
            let (hn, h4) = (p.hidden, 4 * p.hidden);
            let cache = &ws.layers[l];
            resize(&mut ws.dz, tb * h4);
            resize(&mut ws.dh_next, batch * hn);
            resize(&mut ws.dc_next, batch * hn);
            let r = &self.params[p.r..p.b];
            for t in (0..steps).rev() {
                let base = t * batch;
                for b in 0..batch {
                    let k0 = (base + b) * hn;
                    let g0 = (base + b) * h4;
                    for j in 0..hn {
                        let k = k0 + j;
                        let (i, f, g, o) = (
                            cache.gates[g0 + j],
                            cache.gates[g0 + hn + j],
                            cache.gates[g0 + 2 * hn + j],
                            cache.gates[g0 + 3 * hn + j],
                        );
                        let c = cache.c[k];
                        let c_prev = if t > 0 { cache.c[k - batch * hn] } else { 0.0 };
                        let tc = fast_tanh(c);
                        let dh = ws.dh_above[k] + ws.dh_next[b * hn + j];
                        let d_o = dh * tc;
                        let dc = ws.dc_next[b * hn + j] + dh * o * (1.0 - tc * tc);
                        ws.dc_next[b * hn + j] = dc * f;
                        let dz = &mut ws.dz[g0..g0 + h4];
                        dz[j] = dc * g * i * (1.0 - i);
                        dz[hn + j] = dc * c_prev * f * (1.0 - f);
                        dz[2 * hn + j] = dc * i * (1.0 - g * g);
                        dz[3 * hn + j] = d_o * o * (1.0 - o);
                    }
                }
                if t > 0 {
                    let dz_t = &ws.dz[base * h4..(base + batch) * h4];
                    gemm(
                        batch,
                        h4,
                        hn,
                        dz_t,
                        h4 as isize,
                        1,
                        r,
                        hn as isize,
                        1,
                        0.0,
                        &mut ws.dh_next,
                    );
                }
            }
            let input: &[f32] = if l == 0 { &ws.x } else { &ws.layers[l - 1].h };
            gemm(
                h4,
                tb,
                p.input,
                &ws.dz,
                1,
                h4 as isize,
                input,
                p.input as isize,
                1,
                1.0,
                &mut grad[p.w..p.r],
            );
            if steps > 1 {
                let n = (steps - 1) * batch;
                gemm(
                    h4,
                    n,
                    hn,
                    &ws.dz[batch * h4..],
                    1,
                    h4 as isize,
                    &cache.h,
                    hn as isize,
                    1,
                    1.0,
                    &mut grad[p.r..p.b],
                );
            }
            for row in ws.dz.chunks_exact(h4) {
                for (g, d) in grad[p.b..p.b + h4].iter_mut().zip(row) {
                    *g += d;
                }
            }
            if l > 0 {
                resize(&mut ws.dh_below, tb * p.input);
                let w = &self.params[p.w..p.r];
                gemm(
                    tb,
                    h4,
                    p.input,
                    &ws.dz,
                    h4 as isize,
                    1,
                    w,
                    p.input as isize,
                    1,
                    0.0,
                    &mut ws.dh_below,
                );
                std::mem::swap(&mut ws.dh_above, &mut ws.dh_below);
            }
        }
    }

    /// Class probabilities of `batch` windows (`raw` time-major `[T][B][I]`),
    /// `[B][C]`, in chunks over the rayon threads.
    pub fn predict(&self, raw: &[f32], batch: usize, steps: usize) -> Vec<f32> {
        let mut p = self.logits_batch(raw, batch, steps);
        p.chunks_exact_mut(self.shape.classes).for_each(softmax_in_place);
        p
    }

    /// Logits of `batch` windows (`raw` time-major `[T][B][I]`), `[B][C]`,
    /// in chunks over the rayon threads.
    pub fn logits_batch(&self, raw: &[f32], batch: usize, steps: usize) -> Vec<f32> {
        let ni = self.shape.inputs;
        let threads = rayon::current_num_threads().max(1);
        let chunk = batch.div_ceil(threads).clamp(1, 256);
        let starts: Vec<usize> = (0..batch).step_by(chunk).collect();
        let parts: Vec<Vec<f32>> = starts
            .par_iter()
            .map_init(Workspace::default, |ws, &s| {
                let n = chunk.min(batch - s);
                let x = share(raw, batch, s, n, steps, ni);
                self.forward(&x, n, steps, ws);
                ws.logits.clone()
            })
            .collect();
        parts.concat()
    }
}

/// Windows `start..start + n` of a time-major batch `[T][batch][width]`, as
/// their own time-major batch `[T][n][width]`.
fn share(windows: &[f32], batch: usize, start: usize, n: usize, steps: usize, width: usize) -> Vec<f32> {
    let mut x = Vec::with_capacity(n * steps * width);
    for t in 0..steps {
        let row = (t * batch + start) * width;
        x.extend_from_slice(&windows[row..row + n * width]);
    }
    x
}

/// Softmax of one row of logits, in place.
pub fn softmax_in_place(row: &mut [f32]) {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0;
    for v in row.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    row.iter_mut().for_each(|v| *v /= sum);
}

/// Weighted softmax cross-entropy of logits `[B][C]` against `labels`:
/// returns the loss `Σ w_b·(−log p_b,y) / Σ w_b` and writes its gradient
/// with respect to the logits into `d_logits`. `norm` is the `Σ w` of the
/// whole minibatch (the batch may be one thread's share of it).
pub fn cross_entropy(
    logits: &[f32],
    labels: &[u8],
    weights: &[f32],
    norm: f32,
    d_logits: &mut Vec<f32>,
) -> f32 {
    let nc = logits.len() / labels.len().max(1);
    d_logits.clear();
    d_logits.extend_from_slice(logits);
    let mut loss = 0.0;
    for ((row, &y), &w) in d_logits.chunks_exact_mut(nc).zip(labels).zip(weights) {
        softmax_in_place(row);
        loss -= w * row[y as usize].max(1e-30).ln();
        row[y as usize] -= 1.0;
        row.iter_mut().for_each(|v| *v *= w / norm);
    }
    loss / norm
}

/// One data-parallel gradient of the weighted cross-entropy over a minibatch:
/// `windows` time-major `[T][B][I]` is split into per-thread shares (one
/// [`Workspace`] each in `pool`), gradients summed into `grad` (overwritten).
/// Returns (loss, correct predictions).
pub fn minibatch_gradient(
    net: &LstmClassifier,
    windows: &[f32],
    labels: &[u8],
    weights: &[f32],
    steps: usize,
    pool: &mut [Workspace],
    grad: &mut [f32],
) -> (f32, usize) {
    let ni = net.shape.inputs;
    let batch = labels.len();
    let norm: f32 = weights.iter().sum::<f32>().max(1e-12);
    let shares = pool.len().max(1);
    let chunk = batch.div_ceil(shares);
    let results: Vec<(Vec<f32>, f32, usize)> = pool
        .par_iter_mut()
        .enumerate()
        .filter(|(k, _)| k * chunk < batch)
        .map(|(k, ws)| {
            let s = k * chunk;
            let n = chunk.min(batch - s);
            let x = share(windows, batch, s, n, steps, ni);
            net.forward(&x, n, steps, ws);
            let correct = ws
                .logits
                .chunks_exact(net.shape.classes)
                .zip(&labels[s..s + n])
                .filter(|(row, &y)| argmax(row) == y as usize)
                .count();
            let mut d = Vec::new();
            let loss = cross_entropy(&ws.logits, &labels[s..s + n], &weights[s..s + n], norm, &mut d);
            let mut g = vec![0.0f32; net.params.len()];
            net.backward(ws, &d, &mut g);
            (g, loss, correct)
        })
        .collect();
    grad.iter_mut().for_each(|g| *g = 0.0);
    let mut loss = 0.0;
    let mut correct = 0;
    for (g, l, c) in results {
        grad.iter_mut().zip(&g).for_each(|(a, b)| *a += b);
        loss += l;
        correct += c;
    }
    (loss, correct)
}

/// Index of the largest value.
pub fn argmax(row: &[f32]) -> usize {
    row.iter()
        .enumerate()
        .fold(
            (0, f32::NEG_INFINITY),
            |(bi, bv), (i, &v)| if v > bv { (i, v) } else { (bi, bv) },
        )
        .0
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn small() -> (LstmClassifier, Vec<f32>, Vec<u8>, usize, usize) {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let shape = LstmShape {
            inputs: 3,
            hidden: vec![5, 4],
            classes: 3,
        };
        let mut net = LstmClassifier::new(shape, &mut rng);
        net.input_mean = vec![0.1, -0.2, 0.3];
        net.input_std = vec![1.5, 0.5, 2.0];
        let (steps, batch) = (6, 4);
        let x: Vec<f32> = (0..steps * batch * 3).map(|_| rng.gen_range(-2.0..2.0)).collect();
        let labels = vec![0, 2, 1, 2];
        (net, x, labels, steps, batch)
    }

    fn loss(net: &LstmClassifier, x: &[f32], labels: &[u8], steps: usize) -> f64 {
        let mut ws = Workspace::default();
        net.forward(x, labels.len(), steps, &mut ws);
        let w = vec![1.0; labels.len()];
        let mut d = Vec::new();
        f64::from(cross_entropy(
            ws.logits(),
            labels,
            &w,
            labels.len() as f32,
            &mut d,
        ))
    }

    #[test]
    fn backward_matches_finite_differences() {
        let (net, x, labels, steps, batch) = small();
        let mut ws = Workspace::default();
        net.forward(&x, batch, steps, &mut ws);
        let mut d = Vec::new();
        cross_entropy(ws.logits(), &labels, &[1.0; 4], 4.0, &mut d);
        let mut grad = vec![0.0; net.params.len()];
        net.backward(&mut ws, &d, &mut grad);
        let eps = 1e-2f32;
        let mut worst = 0.0f64;
        for k in 0..net.params.len() {
            let mut plus = net.clone();
            plus.params[k] += eps;
            let mut minus = net.clone();
            minus.params[k] -= eps;
            let numeric =
                (loss(&plus, &x, &labels, steps) - loss(&minus, &x, &labels, steps)) / (2.0 * f64::from(eps));
            let err =
                (numeric - f64::from(grad[k])).abs() / (numeric.abs().max(f64::from(grad[k]).abs()) + 1e-3);
            worst = worst.max(err);
        }
        assert!(worst < 2e-2, "worst relative gradient error {worst}");
    }

    #[test]
    fn data_parallel_gradient_equals_one_batch() {
        let (net, x, labels, steps, batch) = small();
        let w = vec![1.0, 2.0, 0.5, 1.0];
        let mut one = vec![Workspace::default()];
        let mut g1 = vec![0.0; net.params.len()];
        let (l1, _) = minibatch_gradient(&net, &x, &labels, &w, steps, &mut one, &mut g1);
        let mut three = vec![Workspace::default(), Workspace::default(), Workspace::default()];
        let mut g3 = vec![0.0; net.params.len()];
        let (l3, _) = minibatch_gradient(&net, &x, &labels, &w, steps, &mut three, &mut g3);
        assert!((l1 - l3).abs() < 1e-5, "{l1} vs {l3}");
        for (a, b) in g1.iter().zip(&g3) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
        assert_eq!(batch, labels.len());
    }

    #[test]
    fn predict_is_the_softmax_of_forward_in_any_chunking() {
        let (net, x, _, steps, batch) = small();
        let p = net.predict(&x, batch, steps);
        let mut ws = Workspace::default();
        net.forward(&x, batch, steps, &mut ws);
        let mut want = ws.logits().to_vec();
        want.chunks_exact_mut(3).for_each(softmax_in_place);
        for (a, b) in p.iter().zip(&want) {
            assert!((a - b).abs() < 1e-6);
        }
    }

    #[test]
    fn learns_which_channel_carries_a_step() {
        // Class k: a step appears on channel k−1 in the second half; class 0: none.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let shape = LstmShape {
            inputs: 3,
            hidden: vec![8, 6],
            classes: 4,
        };
        let mut net = LstmClassifier::new(shape, &mut rng);
        let (steps, batch) = (12, 64);
        let mut adam = crate::nn::Adam::new(net.params.len(), 1e-2);
        let mut pool = vec![Workspace::default(), Workspace::default()];
        let mut grad = vec![0.0; net.params.len()];
        let mut acc = 0.0;
        for _ in 0..300 {
            let labels: Vec<u8> = (0..batch).map(|_| rng.gen_range(0..4u8)).collect();
            let mut x = vec![0.0f32; steps * batch * 3];
            for t in 0..steps {
                for (b, &y) in labels.iter().enumerate() {
                    for i in 0..3 {
                        let step = if y as usize == i + 1 && t >= steps / 2 {
                            1.0
                        } else {
                            0.0
                        };
                        x[(t * batch + b) * 3 + i] = step + 0.2 * rng.gen_range(-1.0..1.0f32);
                    }
                }
            }
            let w = vec![1.0; batch];
            let (_, correct) = minibatch_gradient(&net, &x, &labels, &w, steps, &mut pool, &mut grad);
            acc = correct as f32 / batch as f32;
            adam.step(&mut net.params, &grad);
        }
        assert!(acc > 0.95, "accuracy {acc}");
    }
}

/// The trainer's network as the online detector's classifier (batch 1):
/// what `eval detection --detector lstm` replays offline, run tick by tick.
#[derive(Debug, Clone)]
pub struct OnlineClassifier {
    net: LstmClassifier,
    steps: usize,
    ws: Workspace,
    x: Vec<f32>,
}

impl OnlineClassifier {
    /// Windows of `steps` ticks.
    pub fn new(net: LstmClassifier, steps: usize) -> OnlineClassifier {
        OnlineClassifier {
            net,
            steps,
            ws: Workspace::default(),
            x: Vec::new(),
        }
    }
}

impl propguard_core::detect::WindowClassifier for OnlineClassifier {
    type Error = String;

    fn classes(&self) -> usize {
        self.net.shape.classes
    }

    fn logits(&mut self, window: &[f32], logits: &mut [f32]) -> Result<(), String> {
        let width = self.net.shape.inputs;
        if window.len() != self.steps * width || logits.len() != self.net.shape.classes {
            return Err(format!(
                "window of {} numbers, expected {}×{width}",
                window.len(),
                self.steps
            ));
        }
        // Batch 1: time-major equals row-major.
        self.x.clear();
        self.x.extend_from_slice(window);
        self.net.forward(&self.x, 1, self.steps, &mut self.ws);
        logits.copy_from_slice(self.ws.logits());
        Ok(())
    }
}
