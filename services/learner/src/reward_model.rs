//! The learned reward: an ensemble of MLPs r_theta(s, a) trained with the
//! Bradley-Terry preference model (paper Eq. 1) and its cross-entropy loss
//! (Eq. 2), as PEBBLE.

use candle_core::{DType, Device, Result, Tensor, D};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use rand::Rng;
use roved_nn::{Activation, Mlp};
use roved_runtime::config::RewardConfig;

/// Labelled pairs kept for reward training. Segment rows are copied in, so
/// a pair outlives the replay entries it was drawn from.
pub struct PreferenceBuffer {
    row_dim: usize,
    seg_len: usize,
    /// Per pair: left rows then right rows, `2 * seg_len * row_dim` floats.
    pub(crate) data: Vec<f32>,
    /// y(1): the probability mass on the right segment (1, 0 or 0.5).
    pub(crate) right_mass: Vec<f32>,
}

impl PreferenceBuffer {
    pub fn new(row_dim: usize, seg_len: usize) -> Self {
        PreferenceBuffer { row_dim, seg_len, data: Vec::new(), right_mass: Vec::new() }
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
    }

    /// Rows `[batch * 2 * seg_len, row_dim]` and targets `[batch]` of pairs `idx`.
    fn gather(&self, idx: &[usize]) -> Result<(Tensor, Tensor)> {
        let per = 2 * self.seg_len * self.row_dim;
        let mut rows = Vec::with_capacity(idx.len() * per);
        for &i in idx {
            rows.extend_from_slice(&self.data[i * per..(i + 1) * per]);
        }
        let x = roved_nn::matrix(rows, idx.len() * 2 * self.seg_len, self.row_dim)?;
        let y = Tensor::from_vec(idx.iter().map(|&i| self.right_mass[i]).collect(), idx.len(), &Device::Cpu)?;
        Ok((x, y))
    }
}

/// Bradley-Terry cross-entropy (Eq. 1-2). `returns` is `[batch, 2]`, the
/// summed rewards of (sigma_0, sigma_1); `right_mass` is y(1), `[batch]`.
/// Returns the mean over the batch of
/// `-(y(0) ln P[sigma_0 > sigma_1] + y(1) ln P[sigma_1 > sigma_0])`,
/// where P is the softmax of the two returns.
pub fn bt_loss(returns: &Tensor, right_mass: &Tensor) -> Result<Tensor> {
    let logp = candle_nn::ops::log_softmax(returns, D::Minus1)?;
    let y1 = right_mass.unsqueeze(1)?;
    let y0 = (y1.ones_like()? - &y1)?;
    let y = Tensor::cat(&[&y0, &y1], 1)?;
    (y * logp)?.sum(1)?.mean_all()?.neg()
}

/// P[sigma_1 > sigma_0] from the two returns (Eq. 1).
pub fn prob_right(returns: &Tensor) -> Result<Tensor> {
    candle_nn::ops::softmax(returns, D::Minus1)?.narrow(1, 1, 1)?.squeeze(1)
}

pub struct RewardEnsemble {
    cfg: RewardConfig,
    vars: Vec<VarMap>,
    members: Vec<Mlp>,
    opts: Vec<AdamW>,
    row_dim: usize,
}

/// Outcome of one reward update.
#[derive(Debug, Clone, Copy, Default)]
pub struct RewardTrainStats {
    pub first_loss: f32,
    pub last_loss: f32,
    pub accuracy: f32,
}

impl RewardEnsemble {
    pub fn new(cfg: &RewardConfig, row_dim: usize) -> Result<Self> {
        let mut vars = Vec::new();
        let mut members = Vec::new();
        let mut opts = Vec::new();
        for _ in 0..cfg.ensemble {
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
            members.push(Mlp::new(vb, row_dim, cfg.hidden, cfg.layers, 1, Activation::LeakyRelu, Activation::Tanh)?);
            let params = ParamsAdamW { lr: cfg.lr, weight_decay: 0.0, ..Default::default() };
            opts.push(AdamW::new(vm.all_vars(), params)?);
            vars.push(vm);
        }
        Ok(RewardEnsemble { cfg: cfg.clone(), vars, members, opts, row_dim })
    }

    pub fn vars(&self) -> &[VarMap] {
        &self.vars
    }

    /// Segment returns `[batch, 2]` of one member for stacked rows
    /// `[batch * 2 * seg_len, row_dim]`.
    fn returns(&self, member: usize, x: &Tensor, batch: usize) -> Result<Tensor> {
        let r = self.members[member].forward(x)?; // [batch*2*L, 1]
        r.reshape((batch, 2, self.cfg.segment_len as usize))?.sum(2)
    }

    /// `steps` gradient steps; each member draws its own batches (B-Pref).
    pub fn train(&mut self, prefs: &PreferenceBuffer, steps: usize, rng: &mut impl Rng) -> Result<RewardTrainStats> {
        let mut stats = RewardTrainStats::default();
        if prefs.is_empty() {
            return Ok(stats);
        }
        let b = self.cfg.batch_size.min(prefs.len());
        for step in 0..steps {
            let mut total = Tensor::zeros((), DType::F32, &Device::Cpu)?;
            let (mut correct, mut counted) = (0usize, 0usize);
            for m in 0..self.members.len() {
                let idx: Vec<usize> = (0..b).map(|_| rng.gen_range(0..prefs.len())).collect();
                let (x, y) = prefs.gather(&idx)?;
                let ret = self.returns(m, &x, b)?;
                total = (total + bt_loss(&ret, &y)?)?;
                if step + 1 == steps {
                    let p: Vec<f32> = prob_right(&ret)?.to_vec1()?;
                    let y: Vec<f32> = y.to_vec1()?;
                    for (p, y) in p.iter().zip(&y) {
                        if *y != 0.5 {
                            counted += 1;
                            correct += usize::from((*p > 0.5) == (*y > 0.5));
                        }
                    }
                }
            }
            let loss = (total / self.members.len() as f64)?;
            let value: f32 = loss.to_scalar()?;
            if step == 0 {
                stats.first_loss = value;
            }
            stats.last_loss = value;
            if step + 1 == steps {
                stats.accuracy = if counted > 0 { correct as f32 / counted as f32 } else { 0.0 };
            }
            let grads = loss.backward()?;
            for opt in &mut self.opts {
                opt.step(&grads)?;
            }
        }
        Ok(stats)
    }

    /// Ensemble-mean reward of `n` rows (used to relabel the replay buffer).
    pub fn predict(&self, rows: &[f32], n: usize) -> Result<Vec<f32>> {
        let x = roved_nn::matrix(rows.to_vec(), n, self.row_dim)?;
        let mut sum = Tensor::zeros((n, 1), DType::F32, &Device::Cpu)?;
        for m in &self.members {
            sum = (sum + m.forward(&x)?)?;
        }
        (sum / self.members.len() as f64)?.flatten_all()?.to_vec1()
    }

    /// Per member, P[right > left] of each pair; `pairs` are (left, right)
    /// row blocks of one segment each.
    pub fn pair_probs(&self, pairs: &[(&[f32], &[f32])]) -> Result<Vec<Vec<f32>>> {
        let mut rows = Vec::with_capacity(pairs.len() * 2 * self.cfg.segment_len as usize * self.row_dim);
        for (l, r) in pairs {
            rows.extend_from_slice(l);
            rows.extend_from_slice(r);
        }
        let x = roved_nn::matrix(rows, pairs.len() * 2 * self.cfg.segment_len as usize, self.row_dim)?;
        (0..self.members.len()).map(|m| prob_right(&self.returns(m, &x, pairs.len())?)?.to_vec1()).collect()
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

    #[test]
    fn ensemble_learns_a_consistent_preference() {
        // Preferences from the true reward r = first feature: loss falls and
        // accuracy rises.
        let cfg = RewardConfig { hidden: 32, segment_len: 5, batch_size: 32, ..Default::default() };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut prefs = PreferenceBuffer::new(3, 5);
        for _ in 0..200 {
            let l: Vec<f32> = (0..15).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let r: Vec<f32> = (0..15).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let ret = |s: &[f32]| s.chunks(3).map(|c| c[0]).sum::<f32>();
            prefs.push(&l, &r, if ret(&r) > ret(&l) { 1.0 } else { 0.0 });
        }
        let mut ens = RewardEnsemble::new(&cfg, 3).unwrap();
        let s = ens.train(&prefs, 150, &mut rng).unwrap();
        assert!(s.last_loss < 0.5 * s.first_loss, "{s:?}");
        assert!(s.accuracy > 0.85, "{s:?}");
        let r = ens.predict(&[0.9, 0.0, 0.0, -0.9, 0.0, 0.0], 2).unwrap();
        assert!(r[0] > r[1]);
    }
}
