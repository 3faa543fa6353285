//! SAC on the fused CPU MLPs of [`roved_nn::fused`] (engine `fused`, the
//! default): the same update as [`super::candle::CandleSac`], with every
//! derivative written out. The tests in [`super`] check the two engines
//! give the same losses and parameters, update after update.
//!
//! The actor's output row is `[mu (A), raw (A)]`; with the fixed noise
//! `eps ~ N(0, I)` of the reparameterisation:
//!
//! ```text
//! log_std = lmin + h (tanh(raw) + 1),  h = (lmax - lmin) / 2
//! u = mu + exp(log_std) eps,           a = tanh(u)
//! log pi = sum_j [ -eps^2/2 - log_std - ln(2 pi)/2 - 2 (ln 2 - u - softplus(-2u)) ]
//! ```
//!
//! so that `d log pi / du = 2 a` (the tanh Jacobian's derivative),
//! `d log pi / d log_std = -1` and `du / d log_std = exp(log_std) eps`.

use super::UpdateStats;
use crate::replay::Batch;
use candle_core::{Result, Tensor};
use rand::Rng;
use roved_nn::fused::{join, polyak, Adam, FusedMlp, Tape};
use roved_nn::Activation;
use roved_runtime::config::SacConfig;
use std::collections::HashMap;

/// Numerically stable `ln(1 + e^x)`.
fn softplus(x: f32) -> f32 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

/// The squashed Gaussian's constants.
#[derive(Clone, Copy)]
struct Squash {
    act_dim: usize,
    log_std_min: f32,
    half_range: f32,
}

impl Squash {
    /// Actions `a` (`n x A`) and `log pi(a|s)` (`n`) from the actor's
    /// outputs `out` (`n x 2A`) and the noise `eps` (`n x A`).
    fn sample(&self, out: &[f32], eps: &[f32], action: &mut Vec<f32>, log_prob: &mut Vec<f32>) {
        let a_dim = self.act_dim;
        let half_ln_2pi = 0.5 * (2.0 * std::f32::consts::PI).ln();
        action.clear();
        log_prob.clear();
        for (row, e) in out.chunks_exact(2 * a_dim).zip(eps.chunks_exact(a_dim)) {
            let mut lp = 0.0;
            for j in 0..a_dim {
                let log_std = self.log_std_min + self.half_range * (row[a_dim + j].tanh() + 1.0);
                let u = row[j] + log_std.exp() * e[j];
                action.push(u.tanh());
                let log_det = 2.0 * (std::f32::consts::LN_2 - u - softplus(-2.0 * u));
                lp += -0.5 * e[j] * e[j] - log_std - half_ln_2pi - log_det;
            }
            log_prob.push(lp);
        }
    }

    /// Gradient with respect to the actor's outputs (`n x 2A`, into
    /// `d_out`) of a loss with gradients `d_action` (`n x A`) and
    /// `d_log_prob` (`n`) at the sample `sample` made from `out`, `eps`.
    fn backward(&self, out: &[f32], eps: &[f32], action: &[f32], d_action: &[f32], d_log_prob: &[f32], d_out: &mut Vec<f32>) {
        let a_dim = self.act_dim;
        d_out.clear();
        d_out.resize(out.len(), 0.0);
        for r in 0..d_log_prob.len() {
            let row = &out[r * 2 * a_dim..(r + 1) * 2 * a_dim];
            for j in 0..a_dim {
                let t = row[a_dim + j].tanh();
                let std = (self.log_std_min + self.half_range * (t + 1.0)).exp();
                let (a, e, dlp) = (action[r * a_dim + j], eps[r * a_dim + j], d_log_prob[r]);
                let du = d_action[r * a_dim + j] * (1.0 - a * a) + dlp * 2.0 * a;
                let d_log_std = du * e * std - dlp;
                d_out[r * 2 * a_dim + j] = du;
                d_out[r * 2 * a_dim + a_dim + j] = d_log_std * self.half_range * (1.0 - t * t);
            }
        }
    }
}

/// Rows `[obs, action]` (`n x (O + A)`) into `x`.
fn concat(obs: &[f32], action: &[f32], obs_dim: usize, act_dim: usize, x: &mut Vec<f32>) {
    x.clear();
    for (o, a) in obs.chunks_exact(obs_dim).zip(action.chunks_exact(act_dim)) {
        x.extend_from_slice(o);
        x.extend_from_slice(a);
    }
}

/// One critic's regression step on the TD targets `y`: forward, loss
/// `mean (Q - y)^2`, gradient `2 (Q - y) / n`, backward, Adam. Returns the loss.
fn critic_step(net: &mut FusedMlp, opt: &mut Adam, x: &[f32], y: &[f32], tape: &mut Tape, d_q: &mut Vec<f32>, grads: &mut Vec<f32>) -> f64 {
    let n = y.len();
    let q = net.forward(x, n, tape);
    d_q.clear();
    let mut sq = 0.0f64;
    for (q, y) in q.iter().zip(y) {
        sq += ((q - y) as f64).powi(2);
        d_q.push(2.0 * (q - y) / n as f32);
    }
    grads.resize(net.params.len(), 0.0);
    net.backward(x, tape, d_q, Some(grads), None);
    opt.step(&mut net.params, grads);
    sq / n as f64
}

/// Reused buffers, so that a warm update allocates nothing.
#[derive(Default)]
struct Scratch {
    actor_tape: Tape,
    q1_tape: Tape,
    q2_tape: Tape,
    actor_grads: Vec<f32>,
    q1_grads: Vec<f32>,
    q2_grads: Vec<f32>,
    x: Vec<f32>,
    action: Vec<f32>,
    log_prob: Vec<f32>,
    target: Vec<f32>,
    d_q1: Vec<f32>,
    d_q2: Vec<f32>,
    d_x1: Vec<f32>,
    d_x2: Vec<f32>,
    d_action: Vec<f32>,
    d_log_prob: Vec<f32>,
    d_out: Vec<f32>,
}

pub struct FusedSac {
    cfg: SacConfig,
    obs_dim: usize,
    act_dim: usize,
    squash: Squash,
    pub actor: FusedMlp,
    pub q1: FusedMlp,
    pub q2: FusedMlp,
    q1_target: FusedMlp,
    q2_target: FusedMlp,
    pub log_alpha: f32,
    actor_opt: Adam,
    q1_opt: Adam,
    q2_opt: Adam,
    alpha_opt: Adam,
    target_entropy: f32,
    pub updates: u64,
    s: Scratch,
}

impl FusedSac {
    /// Parameters are initialised as candle's `Linear` does (the same
    /// distribution as engine `candle`).
    pub fn new(cfg: &SacConfig, obs_dim: usize, act_dim: usize) -> Result<Self> {
        let actor = Self::init(&FusedMlp::dims(obs_dim, cfg.hidden, cfg.layers, 2 * act_dim))?;
        let (q1, q2) = Self::fresh_critic(cfg, obs_dim, act_dim)?;
        let squash = Squash { act_dim, log_std_min: cfg.log_std_min as f32, half_range: 0.5 * (cfg.log_std_max - cfg.log_std_min) as f32 };
        Ok(FusedSac {
            actor_opt: Adam::new(actor.params.len(), cfg.actor_lr),
            q1_opt: Adam::new(q1.params.len(), cfg.critic_lr),
            q2_opt: Adam::new(q2.params.len(), cfg.critic_lr),
            alpha_opt: Adam::new(1, cfg.alpha_lr),
            q1_target: q1.clone(),
            q2_target: q2.clone(),
            cfg: cfg.clone(),
            obs_dim,
            act_dim,
            squash,
            actor,
            q1,
            q2,
            log_alpha: cfg.init_alpha.ln() as f32,
            target_entropy: -(act_dim as f32),
            updates: 0,
            s: Scratch::default(),
        })
    }

    fn init(dims: &[usize]) -> Result<FusedMlp> {
        let vm = candle_nn::VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&vm, candle_core::DType::F32, &candle_core::Device::Cpu);
        roved_nn::Mlp::new(vb, dims[0], dims[1], dims.len() - 2, dims[dims.len() - 1], Activation::Relu, Activation::Identity)?;
        FusedMlp::from_varmap(&vm, "", dims, Activation::Relu, Activation::Identity)
    }

    fn fresh_critic(cfg: &SacConfig, obs_dim: usize, act_dim: usize) -> Result<(FusedMlp, FusedMlp)> {
        let dims = FusedMlp::dims(obs_dim + act_dim, cfg.hidden, cfg.layers, 1);
        Ok((Self::init(&dims)?, Self::init(&dims)?))
    }

    /// Fresh critics, targets and critic optimizers.
    pub fn reset_critic(&mut self) -> Result<()> {
        let (q1, q2) = Self::fresh_critic(&self.cfg, self.obs_dim, self.act_dim)?;
        self.q1_opt = Adam::new(q1.params.len(), self.cfg.critic_lr);
        self.q2_opt = Adam::new(q2.params.len(), self.cfg.critic_lr);
        (self.q1_target, self.q2_target) = (q1.clone(), q2.clone());
        (self.q1, self.q2) = (q1, q2);
        Ok(())
    }

    pub fn alpha(&self) -> f64 {
        (self.log_alpha as f64).exp()
    }

    /// One SAC update on `batch` with `reward` (`n` values) as the reward;
    /// draws its noise from `rng` in the order engine `candle` does.
    pub fn update(&mut self, batch: &Batch, reward: &[f32], rng: &mut impl Rng) -> Result<UpdateStats> {
        let (n, o, a_dim) = (batch.n, self.obs_dim, self.act_dim);
        assert_eq!(reward.len(), n, "one reward per transition");
        let alpha = self.alpha() as f32;
        let gamma = self.cfg.gamma as f32;
        let s = &mut self.s;

        // Critic: y = r + gamma not_done (min Q'(s', a') - alpha log pi(a'|s')), a' ~ pi(s').
        let eps = roved_nn::randn_vec(rng, n * a_dim);
        let out = self.actor.forward(&batch.next_obs, n, &mut s.actor_tape);
        self.squash.sample(out, &eps, &mut s.action, &mut s.log_prob);
        concat(&batch.next_obs, &s.action, o, a_dim, &mut s.x);
        // The twin critics are independent: each on its own thread.
        let (x, q1t, q2t) = (&s.x, &self.q1_target, &self.q2_target);
        let (tq1, tq2) = join(|| q1t.forward(x, n, &mut s.q1_tape), || q2t.forward(x, n, &mut s.q2_tape));
        s.target.clear();
        for r in 0..n {
            let v = tq1[r].min(tq2[r]) - alpha * s.log_prob[r];
            s.target.push(reward[r] + gamma * batch.not_done[r] * v);
        }
        // loss = mean (Q1 - y)^2 + mean (Q2 - y)^2; dloss/dQi = 2 (Qi - y) / n.
        concat(&batch.obs, &batch.action, o, a_dim, &mut s.x);
        let (x, y) = (&s.x, &s.target);
        let (l1, l2) = join(
            || critic_step(&mut self.q1, &mut self.q1_opt, x, y, &mut s.q1_tape, &mut s.d_q1, &mut s.q1_grads),
            || critic_step(&mut self.q2, &mut self.q2_opt, x, y, &mut s.q2_tape, &mut s.d_q2, &mut s.q2_grads),
        );
        let critic_loss = l1 + l2;
        let mut stats = UpdateStats { critic_loss: critic_loss as f32, alpha, ..Default::default() };

        if self.updates.is_multiple_of(self.cfg.actor_update_every) {
            // Actor: mean(alpha log pi(a|s) - min(Q1, Q2)(s, a)), a ~ pi(s),
            // through the freshly updated critics (their gradients unused).
            let eps = roved_nn::randn_vec(rng, n * a_dim);
            let out = self.actor.forward(&batch.obs, n, &mut s.actor_tape);
            self.squash.sample(out, &eps, &mut s.action, &mut s.log_prob);
            concat(&batch.obs, &s.action, o, a_dim, &mut s.x);
            let (x, q1n, q2n) = (&s.x, &self.q1, &self.q2);
            let (q1, q2) = join(|| q1n.forward(x, n, &mut s.q1_tape), || q2n.forward(x, n, &mut s.q2_tape));
            let (mut loss, inv_n) = (0.0f64, 1.0 / n as f32);
            s.d_q1.clear();
            s.d_q2.clear();
            for r in 0..n {
                loss += (alpha * s.log_prob[r] - q1[r].min(q2[r])) as f64;
                // d min / d Qi: 1 for the smaller, half each on a tie (as candle).
                let (g1, g2) = match q1[r].partial_cmp(&q2[r]) {
                    Some(std::cmp::Ordering::Less) => (1.0, 0.0),
                    Some(std::cmp::Ordering::Greater) => (0.0, 1.0),
                    _ => (0.5, 0.5),
                };
                s.d_q1.push(-inv_n * g1);
                s.d_q2.push(-inv_n * g2);
            }
            stats.actor_loss = (loss / n as f64) as f32;
            let w = o + a_dim;
            s.d_x1.resize(n * w, 0.0);
            s.d_x2.resize(n * w, 0.0);
            let (x, q1n, q2n) = (&s.x, &self.q1, &self.q2);
            join(|| q1n.backward(x, &mut s.q1_tape, &s.d_q1, None, Some(&mut s.d_x1)), || q2n.backward(x, &mut s.q2_tape, &s.d_q2, None, Some(&mut s.d_x2)));
            s.d_action.clear();
            for r in 0..n {
                for j in 0..a_dim {
                    s.d_action.push(s.d_x1[r * w + o + j] + s.d_x2[r * w + o + j]);
                }
            }
            s.d_log_prob.clear();
            s.d_log_prob.resize(n, alpha * inv_n);
            let out = s.actor_tape.output();
            self.squash.backward(out, &eps, &s.action, &s.d_action, &s.d_log_prob, &mut s.d_out);
            s.actor_grads.resize(self.actor.params.len(), 0.0);
            self.actor.backward(&batch.obs, &mut s.actor_tape, &s.d_out, Some(&mut s.actor_grads), None);
            self.actor_opt.step(&mut self.actor.params, &s.actor_grads);
            // Temperature: mean(alpha (-log pi - target_entropy)), bracket detached,
            // alpha = exp(log_alpha): d/d log_alpha = alpha mean(-log pi - H).
            let bracket = s.log_prob.iter().map(|&lp| (-lp - self.target_entropy) as f64).sum::<f64>() / n as f64;
            let grad = [(alpha as f64 * bracket) as f32];
            let mut la = [self.log_alpha];
            self.alpha_opt.step(&mut la, &grad);
            self.log_alpha = la[0];
        }
        if self.updates.is_multiple_of(self.cfg.critic_target_update_every) {
            let tau = self.cfg.critic_tau as f32;
            polyak(&mut self.q1_target.params, &self.q1.params, tau);
            polyak(&mut self.q2_target.params, &self.q2.params, tau);
        }
        self.updates += 1;
        Ok(stats)
    }

    /// A stochastic action per observation row.
    pub fn act(&mut self, obs: &[f32], rng: &mut impl Rng) -> Vec<f32> {
        let n = obs.len() / self.obs_dim;
        let eps = roved_nn::randn_vec(rng, n * self.act_dim);
        let out = self.actor.predict(obs, n);
        let (mut action, mut lp) = (Vec::new(), Vec::new());
        self.squash.sample(&out, &eps, &mut action, &mut lp);
        action
    }

    /// Parameters (named as [`super::candle::CandleSac::tensors`]) and the
    /// optimizers' state (`adam.*`).
    pub fn tensors(&self) -> Result<HashMap<String, Tensor>> {
        let mut out: HashMap<String, Tensor> = HashMap::new();
        out.extend(self.actor.tensors("actor.")?);
        out.extend(self.q1.tensors("critic.q1.")?);
        out.extend(self.q2.tensors("critic.q2.")?);
        out.extend(self.q1_target.tensors("target.q1.")?);
        out.extend(self.q2_target.tensors("target.q2.")?);
        out.insert("log_alpha".into(), Tensor::new(&[self.log_alpha], &candle_core::Device::Cpu)?);
        for (name, opt) in self.optimizers() {
            out.extend(opt.tensors(&format!("adam.{name}."))?);
        }
        Ok(out)
    }

    fn optimizers(&self) -> [(&'static str, &Adam); 4] {
        [("actor", &self.actor_opt), ("q1", &self.q1_opt), ("q2", &self.q2_opt), ("alpha", &self.alpha_opt)]
    }

    /// Sets the parameters from [`FusedSac::tensors`]' names, and the
    /// optimizers' state when present (a checkpoint of engine `candle` has
    /// none: the moments then start afresh). Returns whether the optimizer
    /// state was restored.
    pub fn set_tensors(&mut self, t: &HashMap<String, Tensor>) -> Result<bool> {
        let mut next = (self.actor.clone(), self.q1.clone(), self.q2.clone(), self.q1_target.clone(), self.q2_target.clone());
        next.0.set_tensors("actor.", t)?;
        next.1.set_tensors("critic.q1.", t)?;
        next.2.set_tensors("critic.q2.", t)?;
        next.3.set_tensors("target.q1.", t)?;
        next.4.set_tensors("target.q2.", t)?;
        let la = t.get("log_alpha").ok_or_else(|| candle_core::Error::Msg("no tensor log_alpha".into()))?;
        let la = la.flatten_all()?.to_vec1::<f32>()?;
        (self.actor, self.q1, self.q2, self.q1_target, self.q2_target) = next;
        self.log_alpha = la[0];
        if !t.contains_key("adam.actor.m") {
            return Ok(false);
        }
        for (name, opt) in [("actor", &mut self.actor_opt), ("q1", &mut self.q1_opt), ("q2", &mut self.q2_opt), ("alpha", &mut self.alpha_opt)] {
            opt.set_tensors(&format!("adam.{name}."), t)?;
        }
        Ok(true)
    }
}
