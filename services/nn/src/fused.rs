//! A CPU multi-layer perceptron with hand-written, fused forward and
//! backward passes, and an in-place Adam.
//!
//! Why: candle's autograd runs an MLP's training step as dozens of small
//! ops, each allocating its output, with elementwise kernels several times
//! slower than PyTorch's (tanh ~6x, exp ~3x on this CPU). roved's networks are plain dense stacks
//! with one activation per layer, so the whole backward pass is, per layer,
//! one elementwise pass and two matrix products. This module writes that
//! out:
//!
//! - parameters live in one flat buffer per network (layer `i`: weight
//!   `[out, in]` row-major, then bias `[out]`, the layout and names
//!   `l{i}.weight` / `l{i}.bias` of [`crate::Mlp`]);
//! - the forward pass fuses bias and activation into the matrix product's
//!   epilogue and keeps each layer's output in a reusable [`Tape`];
//! - the backward pass takes activation derivatives from the stored outputs
//!   (ReLU, LeakyReLU and tanh derivatives are functions of the output),
//!   skips weight gradients when only the input gradient is wanted (SAC's
//!   actor loss through the critics) and never allocates once warm;
//! - matrix products are the `gemm` crate's kernels (the ones candle uses),
//!   with the output's rows split over the rayon pool so both cores work on
//!   every product.
//!
//! [`FusedMlp`] computes what [`crate::Mlp`] computes; the tests below
//! compare outputs, input gradients and parameter gradients with candle's
//! autograd, and [`Adam`] with candle's optimizer.

use crate::Activation;
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarMap;
use rayon::prelude::*;
use std::collections::HashMap;

/// Products smaller than this many multiply-adds run on one thread.
const PAR_MIN_MACS: usize = 1 << 18;
/// ... and so do products with a shorter inner dimension than this (e.g. a
/// first layer over 43 inputs): packing dominates them, and splitting
/// their rows measured 2x slower at batch 512.
const PAR_MIN_K: usize = 64;
const PAR_SMALL_K_MACS: usize = 1 << 24;
/// Products with at least this many rows are split in 4 blocks per thread.
const TALL_ROWS: usize = 4096;

/// Whether work may be split over the pool here (more than one thread,
/// and not inside [`join`]).
fn parallel() -> bool {
    rayon::current_num_threads() > 1 && !SERIAL.with(|s| s.get())
}

/// Column sums of `g` (`rows x cols`) into `out` (added to it with
/// `accumulate`). One thread: every caller's gradient is either small
/// (SAC's batch) or already one task of many (the reward ensemble).
fn column_sums(g: &[f32], cols: usize, out: &mut [f32], accumulate: bool) {
    if !accumulate {
        out.fill(0.0);
    }
    for row in g.chunks_exact(cols) {
        for (s, v) in out.iter_mut().zip(row) {
            *s += v;
        }
    }
}

thread_local! {
    static SERIAL: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `a` and `b` at once on the rayon pool, each computing its matrix
/// products on its own thread (two independent networks, e.g. SAC's twin
/// critics: two one-thread products beat two split ones in turn).
pub fn join<A: Send, B: Send>(a: impl FnOnce() -> A + Send, b: impl FnOnce() -> B + Send) -> (A, B) {
    rayon::join(|| on_this_thread(a), || on_this_thread(b))
}

/// Runs `f` with every matrix product on the calling thread: for tasks that
/// are themselves spread over the pool (members x row blocks of an
/// ensemble), where one-thread products without barriers beat split ones.
pub fn on_this_thread<R>(f: impl FnOnce() -> R) -> R {
    let before = SERIAL.with(|s| s.replace(true));
    let r = f();
    SERIAL.with(|s| s.set(before));
    r
}

/// A matrix operand: `data[r * rs + c * cs]` is element `(r, c)`.
#[derive(Clone, Copy)]
pub struct View<'a> {
    pub data: &'a [f32],
    pub rs: usize,
    pub cs: usize,
}

impl<'a> View<'a> {
    /// A row-major `rows x cols` matrix.
    pub fn rows(data: &'a [f32], cols: usize) -> Self {
        View { data, rs: cols, cs: 1 }
    }

    /// The transpose of a row-major matrix with `cols` columns.
    pub fn transposed(data: &'a [f32], cols: usize) -> Self {
        View { data, rs: 1, cs: cols }
    }

    fn check(&self, rows: usize, cols: usize, what: &str) {
        if rows > 0 && cols > 0 {
            let last = (rows - 1) * self.rs + (cols - 1) * self.cs;
            assert!(last < self.data.len(), "{what}: {rows}x{cols} view past the end of {} values", self.data.len());
        }
    }
}

/// `c = a b` (or `c += a b` with `accumulate`), `c` row-major `m x n`,
/// `a` `m x k`, `b` `k x n`. Rows of `c` are split over the rayon pool;
/// `epilogue(first_row, rows)` then runs on each finished block of rows
/// while it is still in cache.
#[allow(clippy::too_many_arguments)] // a BLAS-style signature: sizes, output, inputs, mode, epilogue
pub fn matmul(m: usize, n: usize, k: usize, c: &mut [f32], a: View, b: View, accumulate: bool, epilogue: impl Fn(usize, &mut [f32]) + Sync) {
    assert!(c.len() >= m * n, "matmul: output of {} values for {m}x{n}", c.len());
    a.check(m, k, "matmul lhs");
    b.check(k, n, "matmul rhs");
    let c = &mut c[..m * n];
    if m == 0 || n == 0 {
        return;
    }
    let block = |row0: usize, out: &mut [f32]| {
        let rows = out.len() / n;
        if k == 0 {
            if !accumulate {
                out.fill(0.0);
            }
        } else {
            // SAFETY: `check` above proved every element of the a/b views in
            // bounds, `out` is exactly `rows x n`, and the kernel reads and
            // writes nothing else.
            unsafe {
                gemm::gemm(
                    rows,
                    n,
                    k,
                    out.as_mut_ptr(),
                    1,
                    n as isize,
                    accumulate,
                    a.data.as_ptr().add(row0 * a.rs),
                    a.cs as isize,
                    a.rs as isize,
                    b.data.as_ptr(),
                    b.cs as isize,
                    b.rs as isize,
                    1.0f32,
                    1.0f32,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
            }
        }
        epilogue(row0, out);
    };
    let threads = rayon::current_num_threads();
    if !parallel() || m < 2 || (k < PAR_MIN_K && m * n * k < PAR_SMALL_K_MACS) || m * n * k < PAR_MIN_MACS {
        block(0, c);
    } else {
        // Tall products in a few blocks per thread, so that a thread that
        // falls behind (a shared machine) is helped by the others.
        let blocks = threads * if m >= TALL_ROWS { 4 } else { 1 };
        let per = m.div_ceil(blocks.min(m));
        c.par_chunks_mut(per * n).enumerate().for_each(|(i, out)| block(i * per, out));
    }
}

/// `y = act(y + bias)` for every row of `block` (`rows x bias.len()`).
/// One loop per activation, so that each compiles to vector code.
fn bias_activate(act: Activation, block: &mut [f32], bias: &[f32]) {
    let rows = block.chunks_exact_mut(bias.len());
    match act {
        Activation::Relu => rows.for_each(|row| {
            for (y, b) in row.iter_mut().zip(bias) {
                let v = *y + b;
                *y = if v > 0.0 { v } else { 0.0 };
            }
        }),
        Activation::LeakyRelu => rows.for_each(|row| {
            for (y, b) in row.iter_mut().zip(bias) {
                let v = *y + b;
                *y = if v > 0.0 { v } else { 0.01 * v };
            }
        }),
        Activation::Tanh => rows.for_each(|row| {
            for (y, b) in row.iter_mut().zip(bias) {
                *y = (*y + b).tanh();
            }
        }),
        Activation::Identity => rows.for_each(|row| {
            for (y, b) in row.iter_mut().zip(bias) {
                *y += b;
            }
        }),
    }
}

/// `g *= act'(x)` where `y = act(x)` is the layer's stored output: ReLU,
/// LeakyReLU and tanh derivatives are functions of the output.
fn mul_derivative(act: Activation, g: &mut [f32], y: &[f32]) {
    let pairs = g.iter_mut().zip(y);
    match act {
        Activation::Relu => pairs.for_each(|(g, &y)| *g = if y > 0.0 { *g } else { 0.0 }),
        Activation::LeakyRelu => pairs.for_each(|(g, &y)| *g = if y > 0.0 { *g } else { 0.01 * *g }),
        Activation::Tanh => pairs.for_each(|(g, &y)| *g *= 1.0 - y * y),
        Activation::Identity => {}
    }
}

/// Each layer's output of one forward pass, kept for the backward pass, and
/// the backward pass's scratch. Reused across calls: once its buffers have
/// grown to a batch size, passes of that size do not allocate.
#[derive(Debug, Default, Clone)]
pub struct Tape {
    rows: usize,
    outs: Vec<Vec<f32>>,
    grad: Vec<f32>,
    grad_next: Vec<f32>,
}

impl Tape {
    /// Rows of the last forward pass.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// The network's output of the last forward pass, `rows x out`.
    pub fn output(&self) -> &[f32] {
        self.outs.last().map(|v| v.as_slice()).unwrap_or(&[])
    }
}

/// `dims[0] -> dims[1] -> ... -> dims[L]`, `hidden_act` after every layer
/// but the last, `output_act` after the last.
#[derive(Debug, Clone)]
pub struct FusedMlp {
    dims: Vec<usize>,
    hidden_act: Activation,
    output_act: Activation,
    /// Start of each layer's weight in `params`.
    offsets: Vec<usize>,
    /// All parameters, layer by layer: weight `[out, in]`, then bias `[out]`.
    pub params: Vec<f32>,
}

impl FusedMlp {
    /// A network with zero parameters (fill them with [`FusedMlp::set_tensors`]
    /// or [`FusedMlp::from_varmap`]).
    pub fn zeros(dims: &[usize], hidden_act: Activation, output_act: Activation) -> Self {
        assert!(dims.len() >= 2, "an MLP needs an input and an output size");
        let mut offsets = Vec::with_capacity(dims.len() - 1);
        let mut len = 0;
        for w in dims.windows(2) {
            offsets.push(len);
            len += w[0] * w[1] + w[1];
        }
        FusedMlp { dims: dims.to_vec(), hidden_act, output_act, offsets, params: vec![0.0; len] }
    }

    /// The layer sizes `[input, hidden.., output]` of `input -> hidden x
    /// layers -> output` (the shape [`crate::Mlp::new`] takes).
    pub fn dims(input: usize, hidden: usize, layers: usize, output: usize) -> Vec<usize> {
        let mut dims = vec![input];
        dims.extend(std::iter::repeat_n(hidden, layers));
        dims.push(output);
        dims
    }

    /// The same network as a [`crate::Mlp`] built on `vars` under `prefix`
    /// (`""` or e.g. `"q1."`), with its parameters copied.
    pub fn from_varmap(vars: &VarMap, prefix: &str, dims: &[usize], hidden_act: Activation, output_act: Activation) -> Result<Self> {
        let mut net = Self::zeros(dims, hidden_act, output_act);
        let data = vars.data().lock().expect("varmap lock");
        let tensors: HashMap<String, Tensor> = data.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
        drop(data);
        net.set_tensors(prefix, &tensors)?;
        Ok(net)
    }

    pub fn input_dim(&self) -> usize {
        self.dims[0]
    }

    pub fn output_dim(&self) -> usize {
        *self.dims.last().expect("dims")
    }

    fn layers(&self) -> usize {
        self.dims.len() - 1
    }

    fn weight(&self, l: usize) -> &[f32] {
        let (i, o) = (self.dims[l], self.dims[l + 1]);
        &self.params[self.offsets[l]..self.offsets[l] + i * o]
    }

    fn bias(&self, l: usize) -> &[f32] {
        let (i, o) = (self.dims[l], self.dims[l + 1]);
        let at = self.offsets[l] + i * o;
        &self.params[at..at + o]
    }

    /// Forward pass over `rows` rows of `x` (`rows x input`, row-major),
    /// keeping every layer's output in `tape`. Returns the output.
    pub fn forward<'t>(&self, x: &[f32], rows: usize, tape: &'t mut Tape) -> &'t [f32] {
        assert_eq!(x.len(), rows * self.input_dim(), "forward: input is not rows x {}", self.input_dim());
        let layers = self.layers();
        tape.rows = rows;
        tape.outs.resize_with(layers, Vec::new);
        for l in 0..layers {
            let (i, o) = (self.dims[l], self.dims[l + 1]);
            let act = if l + 1 == layers { self.output_act } else { self.hidden_act };
            let (done, rest) = tape.outs.split_at_mut(l);
            let input = if l == 0 { x } else { &done[l - 1] };
            let out = &mut rest[0];
            out.resize(rows * o, 0.0);
            let bias = self.bias(l);
            // out = input . W^T, then out = act(out + b) row by row.
            matmul(rows, o, i, out, View::rows(input, i), View::transposed(self.weight(l), i), false, |_, block| bias_activate(act, block, bias));
        }
        tape.output()
    }

    /// Outputs for `rows` rows of `x`, without keeping a tape.
    pub fn predict(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let mut tape = Tape::default();
        self.forward(x, rows, &mut tape);
        tape.outs.pop().unwrap_or_default()
    }

    /// Backward pass of the last [`FusedMlp::forward`] on `x` (kept in
    /// `tape`), for the output gradient `d_out` (`rows x output`).
    /// Writes parameter gradients (same layout as `params`) into `grads`
    /// when given, and the input gradient into `d_input` when given.
    pub fn backward(&self, x: &[f32], tape: &mut Tape, d_out: &[f32], grads: Option<&mut [f32]>, d_input: Option<&mut [f32]>) {
        self.backward_into(x, tape, d_out, grads, false, d_input)
    }

    /// [`FusedMlp::backward`], adding the parameter gradients to `grads`
    /// when `accumulate` (a loss summed over blocks of rows).
    pub fn backward_into(&self, x: &[f32], tape: &mut Tape, d_out: &[f32], mut grads: Option<&mut [f32]>, accumulate: bool, d_input: Option<&mut [f32]>) {
        let rows = tape.rows;
        let layers = self.layers();
        assert_eq!(tape.outs.len(), layers, "backward without a forward pass");
        assert_eq!(x.len(), rows * self.input_dim(), "backward: input is not the forward pass's");
        assert_eq!(d_out.len(), rows * self.output_dim(), "backward: output gradient is not rows x {}", self.output_dim());
        if let Some(g) = grads.as_deref() {
            assert_eq!(g.len(), self.params.len(), "backward: gradient buffer of the wrong size");
        }
        let Tape { outs, grad, grad_next, .. } = tape;
        // grad = d_out * act'(y) for the output layer.
        grad.clear();
        grad.extend_from_slice(d_out);
        mul_derivative(self.output_act, grad, &outs[layers - 1]);
        let mut d_input = d_input;
        for l in (0..layers).rev() {
            let (i, o) = (self.dims[l], self.dims[l + 1]);
            let input: &[f32] = if l == 0 { x } else { &outs[l - 1] };
            if let Some(g) = grads.as_deref_mut() {
                let (w_at, b_at) = (self.offsets[l], self.offsets[l] + i * o);
                // dW = grad^T . input  (o x i).
                matmul(o, i, rows, &mut g[w_at..b_at], View::transposed(grad, o), View::rows(input, i), accumulate, |_, _| {});
                // db = column sums of grad.
                column_sums(grad, o, &mut g[b_at..b_at + o], accumulate);
            }
            if l > 0 {
                // grad_next = (grad . W) * act'(input).
                grad_next.resize(rows * i, 0.0);
                let act = self.hidden_act;
                let below: &[f32] = &outs[l - 1];
                matmul(rows, i, o, grad_next, View::rows(grad, o), View::rows(self.weight(l), i), false, |row0, block| {
                    mul_derivative(act, block, &below[row0 * i..row0 * i + block.len()])
                });
                std::mem::swap(grad, grad_next);
            } else if let Some(dx) = d_input.take() {
                assert_eq!(dx.len(), rows * i, "backward: input gradient buffer is not rows x {i}");
                matmul(rows, i, o, dx, View::rows(grad, o), View::rows(self.weight(0), i), false, |_, _| {});
            }
        }
    }

    /// The parameters as named tensors `{prefix}l{i}.weight` / `.bias`.
    pub fn tensors(&self, prefix: &str) -> Result<Vec<(String, Tensor)>> {
        let mut out = Vec::with_capacity(2 * self.layers());
        for l in 0..self.layers() {
            let (i, o) = (self.dims[l], self.dims[l + 1]);
            out.push((format!("{prefix}l{l}.weight"), Tensor::from_slice(self.weight(l), (o, i), &Device::Cpu)?));
            out.push((format!("{prefix}l{l}.bias"), Tensor::from_slice(self.bias(l), o, &Device::Cpu)?));
        }
        Ok(out)
    }

    /// Sets every parameter from `tensors` (names as [`FusedMlp::tensors`]);
    /// a missing tensor or a wrong shape is an error and changes nothing.
    pub fn set_tensors(&mut self, prefix: &str, tensors: &HashMap<String, Tensor>) -> Result<()> {
        let mut params = self.params.clone();
        for l in 0..self.layers() {
            let (i, o) = (self.dims[l], self.dims[l + 1]);
            for (name, shape, at) in [("weight", vec![o, i], self.offsets[l]), ("bias", vec![o], self.offsets[l] + i * o)] {
                let key = format!("{prefix}l{l}.{name}");
                let t = tensors.get(&key).ok_or_else(|| candle_core::Error::Msg(format!("no tensor {key}")))?;
                if t.dims() != shape.as_slice() {
                    return Err(candle_core::Error::Msg(format!("tensor {key}: shape {:?}, network wants {shape:?}", t.dims())));
                }
                let v = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
                params[at..at + v.len()].copy_from_slice(&v);
            }
        }
        self.params = params;
        Ok(())
    }
}

/// Adam (Kingma & Ba; PyTorch's defaults and bias correction, no weight
/// decay), updating a flat parameter buffer in place:
/// `m = b1 m + (1-b1) g`, `v = b2 v + (1-b2) g^2`,
/// `p -= lr (m / (1-b1^t)) / (sqrt(v / (1-b2^t)) + eps)`.
#[derive(Debug, Clone)]
pub struct Adam {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Steps taken so far.
    pub t: u64,
    pub m: Vec<f32>,
    pub v: Vec<f32>,
}

impl Adam {
    pub fn new(len: usize, lr: f64) -> Self {
        Adam { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8, t: 0, m: vec![0.0; len], v: vec![0.0; len] }
    }

    pub fn step(&mut self, params: &mut [f32], grads: &[f32]) {
        assert!(params.len() == self.m.len() && grads.len() == self.m.len(), "adam: buffer sizes differ");
        self.t += 1;
        let (b1, b2) = (self.beta1 as f32, self.beta2 as f32);
        let c1 = 1.0 / (1.0 - self.beta1.powi(self.t as i32)) as f32;
        let c2 = 1.0 / (1.0 - self.beta2.powi(self.t as i32)) as f32;
        let (lr, eps) = (self.lr as f32, self.eps as f32);
        const CHUNK: usize = 1 << 15;
        params.par_chunks_mut(CHUNK).zip(grads.par_chunks(CHUNK)).zip(self.m.par_chunks_mut(CHUNK)).zip(self.v.par_chunks_mut(CHUNK)).for_each(
            |(((p, g), m), v)| {
                for (((p, g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                    *m = b1 * *m + (1.0 - b1) * g;
                    *v = b2 * *v + (1.0 - b2) * g * g;
                    *p -= lr * (*m * c1) / ((*v * c2).sqrt() + eps);
                }
            },
        );
    }

    /// Moments and step count as tensors `{prefix}m`, `{prefix}v`, `{prefix}t`
    /// (for checkpoints).
    pub fn tensors(&self, prefix: &str) -> Result<Vec<(String, Tensor)>> {
        Ok(vec![
            (format!("{prefix}m"), Tensor::from_slice(&self.m, self.m.len(), &Device::Cpu)?),
            (format!("{prefix}v"), Tensor::from_slice(&self.v, self.v.len(), &Device::Cpu)?),
            (format!("{prefix}t"), Tensor::new(&[self.t as i64], &Device::Cpu)?),
        ])
    }

    pub fn set_tensors(&mut self, prefix: &str, tensors: &HashMap<String, Tensor>) -> Result<()> {
        let get = |k: &str| tensors.get(&format!("{prefix}{k}")).ok_or_else(|| candle_core::Error::Msg(format!("no tensor {prefix}{k}")));
        let m = get("m")?.to_vec1::<f32>()?;
        let v = get("v")?.to_vec1::<f32>()?;
        let t = get("t")?.to_vec1::<i64>()?;
        if m.len() != self.m.len() || v.len() != self.v.len() || t.len() != 1 {
            return Err(candle_core::Error::Msg(format!("optimizer state {prefix}: sizes differ from the network's")));
        }
        (self.m, self.v, self.t) = (m, v, t[0] as u64);
        Ok(())
    }
}

/// `target <- tau * source + (1 - tau) * target`.
pub fn polyak(target: &mut [f32], source: &[f32], tau: f32) {
    assert_eq!(target.len(), source.len(), "polyak: sizes differ");
    for (t, s) in target.iter_mut().zip(source) {
        *t = tau * s + (1.0 - tau) * *t;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Mlp;
    use candle_core::Var;
    use candle_nn::{Optimizer, VarBuilder};
    use rand::{Rng, SeedableRng};

    fn rand_vec(rng: &mut impl Rng, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.gen_range(-1.0f32..1.0)).collect()
    }

    fn max_rel_err(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-6);
        a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
    }

    #[test]
    fn matmul_matches_naive_for_every_layout_and_split() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        // Large enough to be split over threads, odd sizes to test the edges.
        let (m, n, k) = (131, 67, 45);
        let a = rand_vec(&mut rng, m * k);
        let b = rand_vec(&mut rng, k * n);
        let bt: Vec<f32> = (0..n * k).map(|idx| b[(idx % k) * n + idx / k]).collect(); // n x k
        let naive: Vec<f32> = (0..m * n).map(|idx| (0..k).map(|t| a[(idx / n) * k + t] * b[t * n + idx % n]).sum()).collect();
        let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
        for threads in [1, 3] {
            let run = || {
                let mut c = vec![0.0; m * n];
                matmul(m, n, k, &mut c, View::rows(&a, k), View::rows(&b, n), false, |_, _| {});
                assert!(max_rel_err(&c, &naive) < 1e-5);
                let mut c2 = vec![1.0; m * n];
                matmul(m, n, k, &mut c2, View::rows(&a, k), View::transposed(&bt, k), true, |_, _| {});
                let plus1: Vec<f32> = naive.iter().map(|x| x + 1.0).collect();
                assert!(max_rel_err(&c2, &plus1) < 1e-5);
            };
            if threads == 1 {
                run();
            } else {
                pool.install(run);
            }
        }
    }

    /// The candle network and the fused copy of it.
    fn pair(dims: &[usize], hidden: Activation, out: Activation) -> (VarMap, Mlp, FusedMlp) {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let mlp = Mlp::new(vb, dims[0], dims[1], dims.len() - 2, dims[dims.len() - 1], hidden, out).unwrap();
        let fused = FusedMlp::from_varmap(&vm, "", dims, hidden, out).unwrap();
        (vm, mlp, fused)
    }

    /// Relative error bound of every fused-vs-autograd comparison below:
    /// both are f32 with different summation orders.
    const TOL: f32 = 1e-4;

    #[test]
    fn forward_and_gradients_match_candle_autograd() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        for (hidden, out) in [(Activation::Relu, Activation::Identity), (Activation::LeakyRelu, Activation::Tanh), (Activation::Tanh, Activation::Identity)] {
            let dims = [7, 33, 33, 3];
            let (vm, mlp, fused) = pair(&dims, hidden, out);
            let rows = 600; // enough to split the products over threads
            let x = rand_vec(&mut rng, rows * 7);
            let dy = rand_vec(&mut rng, rows * 3);
            // Candle: loss = sum(y * dy), so dloss/dy = dy.
            let xv = Var::from_tensor(&Tensor::from_vec(x.clone(), (rows, 7), &Device::Cpu).unwrap()).unwrap();
            let y = mlp.forward(xv.as_tensor()).unwrap();
            let loss = (&y * Tensor::from_vec(dy.clone(), (rows, 3), &Device::Cpu).unwrap()).unwrap().sum_all().unwrap();
            let g = loss.backward().unwrap();
            let mut tape = Tape::default();
            let fy = fused.forward(&x, rows, &mut tape).to_vec();
            assert!(max_rel_err(&fy, &y.flatten_all().unwrap().to_vec1().unwrap()) < TOL, "{hidden:?} forward");
            let mut grads = vec![0.0; fused.params.len()];
            let mut dx = vec![0.0; rows * 7];
            fused.backward(&x, &mut tape, &dy, Some(&mut grads), Some(&mut dx));
            let want_dx: Vec<f32> = g.get(xv.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            assert!(max_rel_err(&dx, &want_dx) < TOL, "{hidden:?} input gradient");
            // Parameter gradients, tensor by tensor, in the fused layout.
            let mut want = FusedMlp::zeros(&dims, hidden, out);
            {
                let data = vm.data().lock().unwrap();
                let t: HashMap<String, Tensor> = data.iter().map(|(k, v)| (k.clone(), g.get(v.as_tensor()).unwrap().clone())).collect();
                want.set_tensors("", &t).unwrap();
            }
            for l in 0..dims.len() - 1 {
                let at = fused.offsets[l];
                let end = if l + 2 < dims.len() { fused.offsets[l + 1] } else { fused.params.len() };
                assert!(max_rel_err(&grads[at..end], &want.params[at..end]) < TOL, "{hidden:?} layer {l} gradient");
            }
            // Input gradient alone (no parameter gradients) is the same.
            let mut dx2 = vec![0.0; rows * 7];
            fused.forward(&x, rows, &mut tape);
            fused.backward(&x, &mut tape, &dy, None, Some(&mut dx2));
            assert_eq!(dx, dx2);
        }
    }

    #[test]
    fn gradients_accumulated_over_row_blocks_equal_the_whole_batch() {
        // A loss summed over rows: backward of two blocks of rows, added
        // with `backward_into(.., accumulate = true, ..)`, is the backward
        // of all rows at once (relative 1e-5: same products, summed in two parts).
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(6);
        let (_, _, net) = pair(&[6, 20, 20, 1], Activation::LeakyRelu, Activation::Tanh);
        let rows = 50;
        let x = rand_vec(&mut rng, rows * 6);
        let dy = rand_vec(&mut rng, rows);
        let mut tape = Tape::default();
        let mut whole = vec![0.0; net.params.len()];
        net.forward(&x, rows, &mut tape);
        net.backward(&x, &mut tape, &dy, Some(&mut whole), None);
        let mut summed = vec![7.0; net.params.len()];
        for (k, (xs, ds)) in [(&x[..20 * 6], &dy[..20]), (&x[20 * 6..], &dy[20..])].into_iter().enumerate() {
            net.forward(xs, ds.len(), &mut tape);
            net.backward_into(xs, &mut tape, ds, Some(&mut summed), k > 0, None);
        }
        assert!(max_rel_err(&summed, &whole) < 1e-5);
    }

    #[test]
    fn gradients_match_finite_differences() {
        // Independent of candle: central differences in f64 of a tiny net.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let dims = [3, 5, 2];
        let mut net = FusedMlp::zeros(&dims, Activation::Tanh, Activation::Tanh);
        net.params = rand_vec(&mut rng, net.params.len());
        let x = rand_vec(&mut rng, 4 * 3);
        let dy = rand_vec(&mut rng, 4 * 2);
        let loss = |n: &FusedMlp| -> f64 { n.predict(&x, 4).iter().zip(&dy).map(|(y, d)| (*y as f64) * (*d as f64)).sum() };
        let mut tape = Tape::default();
        net.forward(&x, 4, &mut tape);
        let mut grads = vec![0.0; net.params.len()];
        net.backward(&x, &mut tape, &dy, Some(&mut grads), None);
        let h = 1e-2f32;
        for (p, &g) in grads.iter().enumerate() {
            let mut plus = net.clone();
            plus.params[p] += h;
            let mut minus = net.clone();
            minus.params[p] -= h;
            let fd = (loss(&plus) - loss(&minus)) / (2.0 * h as f64);
            assert!((fd - g as f64).abs() < 2e-3, "param {p}: finite difference {fd} vs {g}");
        }
    }

    #[test]
    fn adam_matches_candle_adam() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let p0 = rand_vec(&mut rng, 50);
        let var = Var::from_tensor(&Tensor::from_vec(p0.clone(), 50, &Device::Cpu).unwrap()).unwrap();
        let mut opt = candle_nn::AdamW::new(vec![var.clone()], candle_nn::ParamsAdamW { lr: 1e-2, weight_decay: 0.0, ..Default::default() }).unwrap();
        let mut ours = Adam::new(50, 1e-2);
        let mut p = p0;
        for _ in 0..20 {
            let g = rand_vec(&mut rng, 50);
            // loss = sum(p * g) has gradient g.
            let loss = (var.as_tensor() * Tensor::from_vec(g.clone(), 50, &Device::Cpu).unwrap()).unwrap().sum_all().unwrap();
            opt.backward_step(&loss).unwrap();
            ours.step(&mut p, &g);
        }
        let want: Vec<f32> = var.as_tensor().to_vec1().unwrap();
        assert!(max_rel_err(&p, &want) < 1e-5);
    }

    #[test]
    fn tensors_round_trip_and_refuse_wrong_shapes() {
        let (_, _, a) = pair(&[4, 8, 2], Activation::Relu, Activation::Identity);
        let t: HashMap<String, Tensor> = a.tensors("q1.").unwrap().into_iter().collect();
        let mut b = FusedMlp::zeros(&[4, 8, 2], Activation::Relu, Activation::Identity);
        b.set_tensors("q1.", &t).unwrap();
        assert_eq!(a.params, b.params);
        let mut c = FusedMlp::zeros(&[4, 9, 2], Activation::Relu, Activation::Identity);
        let err = c.set_tensors("q1.", &t).unwrap_err().to_string();
        assert!(err.contains("q1.l0.weight") && err.contains("shape"), "{err}");
        assert!(c.params.iter().all(|&x| x == 0.0));
        assert!(b.set_tensors("q2.", &t).unwrap_err().to_string().contains("no tensor q2.l0.weight"));
    }

    #[test]
    fn polyak_mixes() {
        let mut t = vec![1.0, 1.0];
        polyak(&mut t, &[3.0, 5.0], 0.25);
        assert_eq!(t, vec![1.5, 2.0]);
    }
}
