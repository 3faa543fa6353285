//! The learned reward: an ensemble of MLPs r_theta(s, a) trained with the
//! Bradley-Terry preference model (paper Eq. 1) and its cross-entropy loss
//! (Eq. 2), as PEBBLE.

//!
//! Two engines train it (`compute.engine`): the fused CPU MLPs of
//! [`roved_nn::fused`] with the loss gradient written out, and candle's
//! autograd over [`bt_loss`]; a test checks they agree step by step.

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use rand::Rng;
use rayon::prelude::*;
use roved_nn::fused::{self, Adam, FusedMlp, Tape};
use roved_nn::{snapshot, Activation, Mlp};
use roved_pref::bt;
use roved_runtime::config::{ComputeSection, Engine, RewardConfig};
use std::collections::HashMap;
use std::sync::Mutex;

/// Labelled pairs kept for reward training. Segment rows are copied in, so
/// a pair outlives the replay entries it was drawn from.
#[derive(Clone)]
pub struct PreferenceBuffer {
    row_dim: usize,
    seg_len: usize,
    /// Per pair: left rows then right rows, `2 * seg_len * row_dim` floats.
    pub(crate) data: Vec<f32>,
    /// y(1): the probability mass on the right segment (1, 0 or 0.5), as
    /// trained on.
    pub(crate) right_mass: Vec<f32>,
    /// Whether a pair is trained on (ROVED leaves its uncertain VLE pairs
    /// out, Sec. IV-C).
    pub(crate) active: Vec<bool>,
}

impl PreferenceBuffer {
    pub fn new(row_dim: usize, seg_len: usize) -> Self {
        PreferenceBuffer { row_dim, seg_len, data: Vec::new(), right_mass: Vec::new(), active: Vec::new() }
    }

    pub fn len(&self) -> usize {
        self.right_mass.len()
    }

    pub fn is_empty(&self) -> bool {
        self.right_mass.is_empty()
    }

    pub fn push(&mut self, left: &[f32], right: &[f32], right_mass: f32) {
        let n = self.seg_len * self.row_dim;
        assert!(left.len() == n && right.len() == n, "segment of the wrong size");
        self.data.extend_from_slice(left);
        self.data.extend_from_slice(right);
        self.right_mass.push(right_mass);
        self.active.push(true);
    }

    /// Pairs trained on.
    pub fn active(&self) -> usize {
        self.active.iter().filter(|&&a| a).count()
    }

    /// The label pair `i` is trained with, and whether it is trained on.
    pub fn set(&mut self, i: usize, right_mass: f32, active: bool) {
        self.right_mass[i] = right_mass;
        self.active[i] = active;
    }

    /// The left and right rows of pair `i`.
    pub fn pair_rows(&self, i: usize) -> (&[f32], &[f32]) {
        let n = self.seg_len * self.row_dim;
        let start = i * 2 * n;
        (&self.data[start..start + n], &self.data[start + n..start + 2 * n])
    }

    pub fn right_mass(&self, i: usize) -> f32 {
        self.right_mass[i]
    }

    /// Rows `batch * 2 * seg_len x row_dim` (row-major) and targets y(1)
    /// (`batch`) of pairs `idx`, into reused buffers.
    fn gather_into(&self, idx: &[usize], rows: &mut Vec<f32>, y: &mut Vec<f32>) {
        let per = 2 * self.seg_len * self.row_dim;
        rows.clear();
        for &i in idx {
            rows.extend_from_slice(&self.data[i * per..(i + 1) * per]);
        }
        y.clear();
        y.extend(idx.iter().map(|&i| self.right_mass[i]));
    }
}

pub use roved_nn::bt::{bt_loss, prob_right};

/// The ensemble's members on one engine (`compute.engine`).
enum Members {
    Fused {
        nets: Vec<FusedMlp>,
        opts: Vec<Adam>,
        /// Per pool thread: the scratch of the block of pairs it works on.
        scratch: Vec<Mutex<BlockScratch>>,
        /// Per (member, pool thread): the member's gradient summed over
        /// the blocks that thread did in this step.
        grads: Vec<Mutex<Vec<f32>>>,
        /// Inference scratch per pool thread (predict takes `&self`).
        infer: Vec<Mutex<Tape>>,
    },
    Candle {
        device: Device,
        vars: Vec<VarMap>,
        nets: Vec<Mlp>,
        opts: Vec<AdamW>,
    },
}

pub struct RewardEnsemble {
    cfg: RewardConfig,
    members: Members,
    row_dim: usize,
}

/// A block of pairs being trained on by one thread of the fused engine.
#[derive(Default)]
struct BlockScratch {
    /// The block's rows and targets y(1), gathered from the preference buffer.
    x: Vec<f32>,
    y: Vec<f32>,
    tape: Tape,
    d_r: Vec<f32>,
}

/// Rows per inference task.
const INFER_BLOCK_ROWS: usize = 512;

/// Pairs per training task (400 rows: the block's activations stay in a
/// core's cache from its forward pass through its backward pass).
const PAIRS_PER_BLOCK: usize = 4;

/// Outcome of one reward update.
#[derive(Debug, Clone, Copy, Default)]
pub struct RewardTrainStats {
    /// Mean minibatch loss (Eq. 2) over the update's first tenth of its
    /// steps (at least one step): a single batch swings too much to tell
    /// whether the loss fell.
    pub first_loss: f32,
    /// The same over its last tenth.
    pub last_loss: f32,
    /// Share of the last step's pairs the ensemble ranks like their labels.
    pub accuracy: f32,
}

/// Segment returns `[batch, 2]` (row-major) of per-row rewards `r` of
/// stacked pairs `[left L rows, right L rows]`.
fn segment_returns(r: &[f32], seg_len: usize) -> Vec<f32> {
    r.chunks_exact(seg_len).map(|s| s.iter().sum()).collect()
}

impl RewardEnsemble {
    pub fn new(cfg: &RewardConfig, compute: &ComputeSection, row_dim: usize) -> Result<Self> {
        let device = crate::sac::device(compute)?;
        let dims = FusedMlp::dims(row_dim, cfg.hidden, cfg.layers, 1);
        let (mut vars, mut nets) = (Vec::new(), Vec::new());
        for _ in 0..cfg.ensemble {
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F32, &device);
            nets.push(Mlp::new(vb, row_dim, cfg.hidden, cfg.layers, 1, Activation::LeakyRelu, Activation::Tanh)?);
            vars.push(vm);
        }
        let members = match compute.engine {
            Engine::Fused => {
                let nets = vars.iter().map(|vm| FusedMlp::from_varmap(vm, "", &dims, Activation::LeakyRelu, Activation::Tanh)).collect::<Result<Vec<_>>>()?;
                let opts = nets.iter().map(|n| Adam::new(n.params.len(), cfg.lr)).collect();
                let threads = rayon::current_num_threads().max(1);
                let scratch = (0..threads).map(|_| Default::default()).collect();
                let grads = (0..cfg.ensemble * threads).map(|_| Default::default()).collect();
                let infer = (0..threads).map(|_| Default::default()).collect();
                Members::Fused { nets, opts, scratch, grads, infer }
            }
            Engine::Candle => {
                let params = ParamsAdamW { lr: cfg.lr, weight_decay: 0.0, ..Default::default() };
                let opts = vars.iter().map(|vm| AdamW::new(vm.all_vars(), params.clone())).collect::<Result<Vec<_>>>()?;
                Members::Candle { device, vars, nets, opts }
            }
        };
        Ok(RewardEnsemble { cfg: cfg.clone(), members, row_dim })
    }

    fn len(&self) -> usize {
        self.cfg.ensemble
    }

    /// `steps` gradient steps on the Bradley-Terry loss (Eq. 2) averaged
    /// over members; each member draws its own batches (B-Pref).
    pub fn train(&mut self, prefs: &PreferenceBuffer, steps: usize, rng: &mut impl Rng) -> Result<RewardTrainStats> {
        let mut stats = RewardTrainStats::default();
        let pool: Vec<usize> = (0..prefs.len()).filter(|&i| prefs.active[i]).collect();
        if pool.is_empty() {
            return Ok(stats);
        }
        let b = self.cfg.batch_size.min(pool.len());
        // `window <= steps` whenever there is a step, so both means have
        // `window` terms.
        let window = (steps / 10).max(1);
        for step in 0..steps {
            let idx: Vec<Vec<usize>> = (0..self.len()).map(|_| (0..b).map(|_| pool[rng.gen_range(0..pool.len())]).collect()).collect();
            let (loss, probs) = self.step(prefs, &idx)?;
            if step < window {
                stats.first_loss += loss / window as f32;
            }
            if step + window >= steps {
                stats.last_loss += loss / window as f32;
            }
            if step + 1 == steps {
                let (mut correct, mut counted) = (0usize, 0usize);
                for (p, idx) in probs.iter().zip(&idx) {
                    for (p, y) in p.iter().zip(idx.iter().map(|&i| prefs.right_mass[i])) {
                        if y != 0.5 {
                            counted += 1;
                            correct += usize::from((*p > 0.5) == (y > 0.5));
                        }
                    }
                }
                stats.accuracy = if counted > 0 { correct as f32 / counted as f32 } else { 0.0 };
            }
        }
        Ok(stats)
    }

    /// One gradient step of every member on its batch (pairs `idx[member]`
    /// of `prefs`); returns the mean loss and each member's P[right > left]
    /// per pair.
    fn step(&mut self, prefs: &PreferenceBuffer, idx: &[Vec<usize>]) -> Result<(f32, Vec<Vec<f32>>)> {
        let (seg_len, row_dim, m) = (self.cfg.segment_len as usize, self.row_dim, self.len());
        match &mut self.members {
            Members::Fused { nets, opts, scratch, grads, .. } => {
                // Members are independent and each pair's loss needs only its
                // own two segments, so a block of a few pairs is a task done
                // start to finish by one thread (gather, forward, loss,
                // backward; one-thread products, data in cache), its gradient
                // added to that thread's sum for the member.
                let threads = scratch.len();
                for (i, g) in grads.iter().enumerate() {
                    let mut g = g.lock().expect("gradient sum");
                    g.clear();
                    g.resize(nets[i / threads].params.len(), 0.0);
                }
                let tasks: Vec<(usize, usize)> =
                    (0..m).flat_map(|member| (0..idx[member].len()).step_by(PAIRS_PER_BLOCK).map(move |first| (member, first))).collect();
                let nets_ref: &Vec<FusedMlp> = nets;
                let done: Vec<(f64, Vec<f32>)> = tasks
                    .par_iter()
                    .map(|&(member, first)| {
                        let t = rayon::current_thread_index().unwrap_or(0) % threads;
                        let mut sc = scratch[t].lock().expect("block scratch");
                        let BlockScratch { x, y, tape, d_r } = &mut *sc;
                        let pairs = &idx[member][first..(first + PAIRS_PER_BLOCK).min(idx[member].len())];
                        prefs.gather_into(pairs, x, y);
                        let net = &nets_ref[member];
                        let b = idx[member].len();
                        fused::on_this_thread(|| {
                            let ret = segment_returns(net.forward(x, x.len() / row_dim, tape), seg_len);
                            // Eq. 2 with P = softmax(R0, R1) (Eq. 1), averaged over
                            // the batch and the members: dloss/dRk = (Pk - yk) / (b m).
                            let scale = 1.0 / (b * m) as f32;
                            let (mut loss, mut p_right) = (0.0f64, Vec::with_capacity(pairs.len()));
                            d_r.clear();
                            for (r, &y1) in ret.chunks_exact(2).zip(y.iter()) {
                                let pl = bt::pair_loss(r[0], r[1], y1);
                                loss += pl.loss as f64;
                                p_right.push(pl.p_right);
                                d_r.extend(std::iter::repeat_n(pl.d_r0 * scale, seg_len));
                                d_r.extend(std::iter::repeat_n(pl.d_r1 * scale, seg_len));
                            }
                            let mut g = grads[member * threads + t].lock().expect("gradient sum");
                            net.backward_into(x, tape, d_r, Some(&mut g), true, None);
                            (loss / b as f64, p_right)
                        })
                    })
                    .collect();
                let mut total = 0.0f64;
                let mut probs = vec![Vec::new(); m];
                for (&(member, _), (loss, p)) in tasks.iter().zip(done) {
                    total += loss;
                    probs[member].extend(p);
                }
                for (member, (net, opt)) in nets.iter_mut().zip(opts.iter_mut()).enumerate() {
                    let sums = &grads[member * threads..(member + 1) * threads];
                    let mut first = sums[0].lock().expect("gradient sum");
                    for other in &sums[1..] {
                        first.iter_mut().zip(other.lock().expect("gradient sum").iter()).for_each(|(g, o)| *g += o);
                    }
                    opt.step(&mut net.params, &first);
                }
                Ok(((total / m as f64) as f32, probs))
            }
            Members::Candle { device, nets, opts, .. } => {
                let mut total = Tensor::zeros((), DType::F32, device)?;
                let mut probs = Vec::with_capacity(m);
                for (net, idx) in nets.iter().zip(idx) {
                    let b = idx.len();
                    let (mut x, mut y) = (Vec::new(), Vec::new());
                    prefs.gather_into(idx, &mut x, &mut y);
                    let xt = Tensor::from_slice(&x, (x.len() / row_dim, row_dim), device)?;
                    let yt = Tensor::from_slice(&y, b, device)?;
                    let ret = net.forward(&xt)?.reshape((b, 2, seg_len))?.sum(2)?;
                    total = (total + bt_loss(&ret, &yt)?)?;
                    probs.push(prob_right(&ret)?.to_vec1()?);
                }
                let loss = (total / m as f64)?;
                let grads = loss.backward()?;
                for opt in opts.iter_mut() {
                    opt.step(&grads)?;
                }
                Ok((loss.to_scalar()?, probs))
            }
        }
    }

    /// Each member's reward of `n` rows.
    fn member_rewards(&self, rows: &[f32], n: usize) -> Result<Vec<Vec<f32>>> {
        match &self.members {
            Members::Fused { nets, infer, .. } => {
                // Tasks of (member, block of rows), one-thread products, over the pool.
                let blocks = n.div_ceil(INFER_BLOCK_ROWS).max(1);
                let per = n.div_ceil(blocks);
                let mut out = vec![vec![0.0f32; n]; nets.len()];
                let mut tasks: Vec<(usize, usize, &mut [f32])> = Vec::new();
                for (member, o) in out.iter_mut().enumerate() {
                    for (block, chunk) in o.chunks_mut(per.max(1)).enumerate() {
                        tasks.push((member, block * per, chunk));
                    }
                }
                tasks.into_par_iter().for_each(|(member, first, chunk)| {
                    let slot = rayon::current_thread_index().unwrap_or(0) % infer.len();
                    let mut tape = infer[slot].lock().expect("inference tape");
                    let x = &rows[first * self.row_dim..(first + chunk.len()) * self.row_dim];
                    chunk.copy_from_slice(fused::on_this_thread(|| nets[member].forward(x, chunk.len(), &mut tape)));
                });
                Ok(out)
            }
            Members::Candle { device, nets, .. } => {
                let x = Tensor::from_slice(rows, (n, self.row_dim), device)?;
                nets.iter().map(|net| net.forward(&x)?.flatten_all()?.to_vec1()).collect()
            }
        }
    }

    /// Ensemble-mean reward of `n` rows (used to relabel the replay buffer).
    pub fn predict(&self, rows: &[f32], n: usize) -> Result<Vec<f32>> {
        let per = self.member_rewards(rows, n)?;
        let k = per.len() as f32;
        Ok((0..n).map(|i| per.iter().map(|r| r[i]).sum::<f32>() / k).collect())
    }

    /// Per member, P[right > left] of each pair; `pairs` are (left, right)
    /// row blocks of one segment each.
    pub fn pair_probs(&self, pairs: &[(&[f32], &[f32])]) -> Result<Vec<Vec<f32>>> {
        let seg_len = self.cfg.segment_len as usize;
        let mut rows = Vec::with_capacity(pairs.len() * 2 * seg_len * self.row_dim);
        for (l, r) in pairs {
            rows.extend_from_slice(l);
            rows.extend_from_slice(r);
        }
        let per = self.member_rewards(&rows, pairs.len() * 2 * seg_len)?;
        Ok(per.iter().map(|r| segment_returns(r, seg_len).chunks_exact(2).map(|p| bt::prob_right(p[0], p[1])).collect()).collect())
    }

    /// Every member's parameters, `reward.{i}.l{j}.weight/bias`, and for the
    /// fused engine its optimizer state (`adam.reward.{i}.*`).
    pub fn tensors(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        match &self.members {
            Members::Fused { nets, opts, .. } => {
                for (i, (net, opt)) in nets.iter().zip(opts).enumerate() {
                    out.extend(net.tensors(&format!("reward.{i}."))?);
                    out.extend(opt.tensors(&format!("adam.reward.{i}."))?);
                }
            }
            Members::Candle { vars, .. } => {
                for (i, vm) in vars.iter().enumerate() {
                    snapshot::insert_prefixed(vm, &format!("reward.{i}."), &mut out)?;
                }
            }
        }
        Ok(out)
    }

    /// Restores [`RewardEnsemble::tensors`]; optimizer state where present.
    pub fn set_tensors(&mut self, t: &HashMap<String, Tensor>) -> Result<()> {
        match &mut self.members {
            Members::Fused { nets, opts, .. } => {
                let mut next = nets.clone();
                for (i, net) in next.iter_mut().enumerate() {
                    net.set_tensors(&format!("reward.{i}."), t)?;
                }
                *nets = next;
                for (i, opt) in opts.iter_mut().enumerate() {
                    if t.contains_key(&format!("adam.reward.{i}.m")) {
                        opt.set_tensors(&format!("adam.reward.{i}."), t)?;
                    }
                }
            }
            Members::Candle { device, vars, .. } => {
                let mut staged = Vec::new();
                for (i, vm) in vars.iter().enumerate() {
                    staged.extend(snapshot::stage_prefixed(vm, &format!("reward.{i}."), t, device)?);
                }
                for (var, src) in staged {
                    var.set(&src)?;
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;
    use rand::SeedableRng;

    #[test]
    fn bt_loss_and_gradient_by_hand() {
        // Returns (1, 3): P_right = e^3/(e^1+e^3) = sigmoid(2).
        let p1 = 1.0 / (1.0 + (-2.0f64).exp());
        for (y1, want) in [(1.0f32, -p1.ln()), (0.0, -(1.0 - p1).ln()), (0.5, -0.5 * p1.ln() - 0.5 * (1.0 - p1).ln())] {
            let r = Var::from_tensor(&Tensor::new(&[[1.0f32, 3.0]], &Device::Cpu).unwrap()).unwrap();
            let y = Tensor::new(&[y1], &Device::Cpu).unwrap();
            let loss = bt_loss(r.as_tensor(), &y).unwrap();
            let got: f32 = loss.to_scalar().unwrap();
            assert!((got as f64 - want).abs() < 1e-6, "y1={y1}: {got} vs {want}");
            // d loss / d R1 = P1 - y1, d loss / d R0 = P0 - y0.
            let g: Vec<f32> = loss.backward().unwrap().get(r.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            assert!((g[1] as f64 - (p1 - y1 as f64)).abs() < 1e-6, "{g:?}");
            assert!((g[0] as f64 - ((1.0 - p1) - (1.0 - y1 as f64))).abs() < 1e-6, "{g:?}");
        }
    }

    #[test]
    fn bt_loss_is_a_batch_mean() {
        let r = Tensor::new(&[[0.0f32, 0.0], [2.0, 0.0]], &Device::Cpu).unwrap();
        let y = Tensor::new(&[1.0f32, 0.0], &Device::Cpu).unwrap();
        let got: f32 = bt_loss(&r, &y).unwrap().to_scalar().unwrap();
        let want = 0.5 * (2f64.ln() + (1.0 + (-2f64).exp()).ln());
        assert!((got as f64 - want).abs() < 1e-6);
    }

    /// `n` pairs of 5-step segments of 3 features drawn uniform in -1..1
    /// from a generator seeded with `seed`, each labelled
    /// `label(left, right, generator)` right after its segments are drawn.
    fn random_prefs(seed: u64, n: usize, mut label: impl FnMut(&[f32], &[f32], &mut rand_chacha::ChaCha8Rng) -> f32) -> PreferenceBuffer {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut prefs = PreferenceBuffer::new(3, 5);
        for _ in 0..n {
            let l: Vec<f32> = (0..15).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let r: Vec<f32> = (0..15).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let y = label(&l, &r, &mut rng);
            prefs.push(&l, &r, y);
        }
        prefs
    }

    #[test]
    fn ensemble_learns_a_consistent_preference() {
        // Preferences from the true reward r = first feature: loss falls and
        // accuracy rises.
        let cfg = RewardConfig { hidden: 32, segment_len: 5, batch_size: 32, ..Default::default() };
        let ret = |s: &[f32]| s.chunks(3).map(|c| c[0]).sum::<f32>();
        let prefs = random_prefs(3, 200, |l, r, _| if ret(r) > ret(l) { 1.0 } else { 0.0 });
        for engine in [Engine::Fused, Engine::Candle] {
            let mut ens = RewardEnsemble::new(&cfg, &ComputeSection { engine, ..Default::default() }, 3).unwrap();
            // Seeded weights and batches: with candle's unseeded init the
            // test failed about once in 26 runs.
            seed_weights(&mut ens, 5);
            let mut batches = rand_chacha::ChaCha8Rng::seed_from_u64(4);
            let s = ens.train(&prefs, 300, &mut batches).unwrap();
            assert!(s.last_loss < 0.5 * s.first_loss, "{engine:?}: {s:?}");
            assert!(s.accuracy > 0.85, "{engine:?}: {s:?}");
            let r = ens.predict(&[0.9, 0.0, 0.0, -0.9, 0.0, 0.0], 2).unwrap();
            assert!(r[0] > r[1], "{engine:?}");
        }
    }

    #[test]
    fn an_updates_first_and_last_loss_are_means_over_its_first_and_last_tenth_of_steps() {
        let cfg = RewardConfig { hidden: 16, segment_len: 5, batch_size: 8, ..Default::default() };
        let prefs = random_prefs(9, 40, |_, _, rng| if rng.gen_bool(0.5) { 1.0 } else { 0.0 });
        let compute = ComputeSection { engine: Engine::Candle, ..Default::default() };
        let (mut whole, mut stepwise) = (RewardEnsemble::new(&cfg, &compute, 3).unwrap(), RewardEnsemble::new(&cfg, &compute, 3).unwrap());
        seed_weights(&mut whole, 2);
        seed_weights(&mut stepwise, 2);
        let s = whole.train(&prefs, 30, &mut rand_chacha::ChaCha8Rng::seed_from_u64(1)).unwrap();
        // The same 30 steps one at a time (same weights, same batches): a
        // one-step update's losses are that step's.
        let mut batches = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let losses: Vec<f32> = (0..30).map(|_| stepwise.train(&prefs, 1, &mut batches).unwrap().last_loss).collect();
        let mean = |l: &[f32]| l.iter().sum::<f32>() / l.len() as f32;
        assert!((s.first_loss - mean(&losses[..3])).abs() < 1e-4, "{s:?} {losses:?}");
        assert!((s.last_loss - mean(&losses[27..])).abs() < 1e-4, "{s:?} {losses:?}");
        assert!((s.first_loss - losses[0]).abs() > 1e-4, "the batches' losses differ, so a mean is not the first one: {losses:?}");
    }

    /// Sets every weight and bias of `ens` uniform in +-1/sqrt(fan_in), as a
    /// linear layer's default init does, from a seeded generator (names in
    /// sorted order, so the draw is the same for both engines).
    fn seed_weights(ens: &mut RewardEnsemble, seed: u64) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let current = ens.tensors().unwrap();
        let mut names: Vec<&String> = current.keys().filter(|k| k.starts_with("reward.")).collect();
        names.sort();
        let mut seeded = HashMap::new();
        for name in names {
            let t = &current[name];
            let fan_in = if t.dims().len() == 2 { t.dims()[1] } else { t.elem_count() };
            let bound = 1.0 / (fan_in as f32).sqrt();
            let values: Vec<f32> = (0..t.elem_count()).map(|_| rng.gen_range(-bound..bound)).collect();
            seeded.insert(name.clone(), Tensor::from_vec(values, t.dims(), &Device::Cpu).unwrap());
        }
        ens.set_tensors(&seeded).unwrap();
    }

    fn prefs_of(rng: &mut impl Rng, n: usize, row: usize, len: usize) -> PreferenceBuffer {
        let mut prefs = PreferenceBuffer::new(row, len);
        for i in 0..n {
            let l: Vec<f32> = (0..row * len).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let r: Vec<f32> = (0..row * len).map(|_| rng.gen_range(-1.0..1.0)).collect();
            prefs.push(&l, &r, [0.0, 1.0, 0.5][i % 3]);
        }
        prefs
    }

    /// Same weights, same batches: the fused and candle engines give the
    /// same losses at every step, the same probabilities and the same
    /// relabelled rewards after training. Bound: relative 1e-4 on losses,
    /// 1e-3 on rewards after 20 Adam steps, absolute for rewards below 1
    /// (tanh outputs; f32 with another summation order: one full-suite run
    /// in many found a reward near 0 off by more than 1e-4).
    #[test]
    fn fused_and_candle_engines_agree() {
        let cfg = RewardConfig { hidden: 48, segment_len: 6, batch_size: 16, ..Default::default() };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        // One pair (fewer pairs than the fused engine's blocks), then 40.
        for n_pairs in [1, 40] {
            let prefs = prefs_of(&mut rng, n_pairs, 5, 6);
            let mut f = RewardEnsemble::new(&cfg, &ComputeSection { engine: Engine::Fused, ..Default::default() }, 5).unwrap();
            let mut c = RewardEnsemble::new(&cfg, &ComputeSection { engine: Engine::Candle, ..Default::default() }, 5).unwrap();
            c.set_tensors(&f.tensors().unwrap()).unwrap();
            for step in 0..20 {
                let (mut r1, mut r2) = (rand_chacha::ChaCha8Rng::seed_from_u64(step), rand_chacha::ChaCha8Rng::seed_from_u64(step));
                let (sf, sc) = (f.train(&prefs, 1, &mut r1).unwrap(), c.train(&prefs, 1, &mut r2).unwrap());
                assert!((sf.last_loss - sc.last_loss).abs() <= 1e-4 * sc.last_loss.abs(), "{n_pairs} pairs, step {step}: {sf:?} vs {sc:?}");
                assert_eq!(sf.accuracy, sc.accuracy, "{n_pairs} pairs, step {step}");
            }
            if n_pairs == 1 {
                continue;
            }
            // More rows than one inference block (several tasks per member).
            let rows: Vec<f32> = (0..5000 * 5).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let (pf, pc) = (f.predict(&rows, 5000).unwrap(), c.predict(&rows, 5000).unwrap());
            for (a, b) in pf.iter().zip(&pc) {
                assert!((a - b).abs() < 1e-3 * b.abs().max(1.0), "{a} vs {b}");
            }
            let seg = |k: usize| &prefs.data[k * 60..(k + 1) * 60];
            let pairs = [(&seg(0)[..30], &seg(0)[30..]), (&seg(1)[..30], &seg(1)[30..])];
            let (qf, qc) = (f.pair_probs(&pairs).unwrap(), c.pair_probs(&pairs).unwrap());
            for (a, b) in qf.iter().flatten().zip(qc.iter().flatten()) {
                assert!((a - b).abs() < 1e-3, "{qf:?} vs {qc:?}");
            }
        }
    }
}
