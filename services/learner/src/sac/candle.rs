//! SAC on candle's autograd and optimizer (engine `candle`): the reference
//! implementation, and the one that runs on a GPU. The losses are written
//! as tensor formulas and tested by hand below.

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use rand::Rng;
use roved_nn::{snapshot, Activation, GaussianPolicy, Mlp};
use roved_runtime::config::SacConfig;
use std::collections::HashMap;

use super::UpdateStats;
use crate::replay::Batch;

/// Two Q networks over `[obs, action]`.
pub struct DoubleQ {
    q1: Mlp,
    q2: Mlp,
}

impl DoubleQ {
    fn new(vb: VarBuilder, obs_dim: usize, act_dim: usize, cfg: &SacConfig) -> Result<Self> {
        let mk = |p: &str| Mlp::new(vb.pp(p), obs_dim + act_dim, cfg.hidden, cfg.layers, 1, Activation::Relu, Activation::Identity);
        Ok(DoubleQ { q1: mk("q1")?, q2: mk("q2")? })
    }

    pub fn forward(&self, obs: &Tensor, action: &Tensor) -> Result<(Tensor, Tensor)> {
        let x = Tensor::cat(&[obs, action], 1)?;
        Ok((self.q1.forward(&x)?, self.q2.forward(&x)?))
    }
}

/// The soft TD target `r + gamma * not_done * (min(Q1', Q2') - alpha log pi(a'|s'))`.
pub fn td_target(reward: &Tensor, not_done: &Tensor, q1: &Tensor, q2: &Tensor, log_prob: &Tensor, alpha: f64, gamma: f64) -> Result<Tensor> {
    let v = (q1.minimum(q2)? - (log_prob * alpha)?)?;
    reward + ((not_done * v)? * gamma)?
}

/// `MSE(Q1, y) + MSE(Q2, y)`.
pub fn critic_loss(q1: &Tensor, q2: &Tensor, target: &Tensor) -> Result<Tensor> {
    (q1 - target)?.sqr()?.mean_all()? + (q2 - target)?.sqr()?.mean_all()?
}

/// `mean(alpha log pi(a|s) - min(Q1, Q2)(s, a))`.
pub fn actor_loss(log_prob: &Tensor, q1: &Tensor, q2: &Tensor, alpha: f64) -> Result<Tensor> {
    ((log_prob * alpha)? - q1.minimum(q2)?)?.mean_all()
}

/// `mean(alpha * (-log pi - target_entropy))` with the bracket detached
/// (B-Pref's temperature loss; alpha = exp(log_alpha)).
pub fn alpha_loss(log_alpha: &Tensor, log_prob: &Tensor, target_entropy: f64) -> Result<Tensor> {
    let bracket = ((log_prob.detach() * -1.0)? - target_entropy)?;
    log_alpha.exp()?.broadcast_mul(&bracket)?.mean_all()
}

pub struct CandleSac {
    cfg: SacConfig,
    device: Device,
    obs_dim: usize,
    act_dim: usize,
    pub actor_vars: VarMap,
    pub actor: GaussianPolicy,
    pub critic_vars: VarMap,
    critic: DoubleQ,
    pub(crate) target_vars: VarMap,
    target: DoubleQ,
    pub(crate) log_alpha: Var,
    actor_opt: AdamW,
    critic_opt: AdamW,
    alpha_opt: AdamW,
    target_entropy: f64,
    pub updates: u64,
}

fn adam(vars: Vec<Var>, lr: f64) -> Result<AdamW> {
    // Adam (PyTorch defaults) = AdamW without weight decay.
    AdamW::new(vars, ParamsAdamW { lr, weight_decay: 0.0, ..Default::default() })
}

impl CandleSac {
    pub fn new(cfg: &SacConfig, obs_dim: usize, act_dim: usize, device: &Device) -> Result<Self> {
        let dev = device.clone();
        let actor_vars = VarMap::new();
        let actor = GaussianPolicy::new(
            VarBuilder::from_varmap(&actor_vars, DType::F32, &dev),
            obs_dim,
            act_dim,
            cfg.hidden,
            cfg.layers,
            cfg.log_std_min,
            cfg.log_std_max,
        )?;
        let (critic_vars, critic, target_vars, target, critic_opt) = Self::fresh_critic(cfg, obs_dim, act_dim, &dev)?;
        let log_alpha = Var::from_tensor(&Tensor::new(&[cfg.init_alpha.ln() as f32], &dev)?)?;
        Ok(CandleSac {
            device: dev,
            actor_opt: adam(actor_vars.all_vars(), cfg.actor_lr)?,
            alpha_opt: adam(vec![log_alpha.clone()], cfg.alpha_lr)?,
            cfg: cfg.clone(),
            obs_dim,
            act_dim,
            actor_vars,
            actor,
            critic_vars,
            critic,
            target_vars,
            target,
            log_alpha,
            critic_opt,
            target_entropy: -(act_dim as f64),
            updates: 0,
        })
    }

    #[allow(clippy::type_complexity)]
    fn fresh_critic(cfg: &SacConfig, obs_dim: usize, act_dim: usize, dev: &Device) -> Result<(VarMap, DoubleQ, VarMap, DoubleQ, AdamW)> {
        let critic_vars = VarMap::new();
        let critic = DoubleQ::new(VarBuilder::from_varmap(&critic_vars, DType::F32, dev), obs_dim, act_dim, cfg)?;
        let target_vars = VarMap::new();
        let target = DoubleQ::new(VarBuilder::from_varmap(&target_vars, DType::F32, dev), obs_dim, act_dim, cfg)?;
        polyak(&target_vars, &critic_vars, 1.0)?;
        let opt = adam(critic_vars.all_vars(), cfg.critic_lr)?;
        Ok((critic_vars, critic, target_vars, target, opt))
    }

    /// Fresh critics and critic optimizer (PEBBLE does this when the
    /// unsupervised phase ends, since its Q values were for the entropy
    /// reward).
    pub fn reset_critic(&mut self) -> Result<()> {
        let (cv, c, tv, t, opt) = Self::fresh_critic(&self.cfg, self.obs_dim, self.act_dim, &self.device)?;
        (self.critic_vars, self.critic, self.target_vars, self.target, self.critic_opt) = (cv, c, tv, t, opt);
        Ok(())
    }

    pub fn alpha(&self) -> Result<f64> {
        Ok(self.log_alpha.as_tensor().exp()?.to_vec1::<f32>()?[0] as f64)
    }

    fn matrix(&self, data: &[f32], rows: usize, cols: usize) -> Result<Tensor> {
        Tensor::from_slice(data, (rows, cols), &self.device)
    }

    fn noise(&self, rng: &mut impl Rng, n: usize) -> Result<Tensor> {
        self.matrix(&roved_nn::randn_vec(rng, n * self.act_dim), n, self.act_dim)
    }

    /// One SAC update on `batch`, with `reward` (`n` values) as the reward.
    pub fn update(&mut self, batch: &Batch, reward: &[f32], rng: &mut impl Rng) -> Result<UpdateStats> {
        let n = batch.n;
        let obs = self.matrix(&batch.obs, n, self.obs_dim)?;
        let next_obs = self.matrix(&batch.next_obs, n, self.obs_dim)?;
        let action = self.matrix(&batch.action, n, self.act_dim)?;
        let not_done = self.matrix(&batch.not_done, n, 1)?;
        let reward = self.matrix(reward, n, 1)?;
        let alpha = self.alpha()?;
        // Critic.
        let next = self.actor.sample(&next_obs, &self.noise(rng, n)?)?;
        let (tq1, tq2) = self.target.forward(&next_obs, &next.action)?;
        let y = td_target(&reward, &not_done, &tq1, &tq2, &next.log_prob, alpha, self.cfg.gamma)?.detach();
        let (q1, q2) = self.critic.forward(&obs, &action)?;
        let closs = critic_loss(&q1, &q2, &y)?;
        self.critic_opt.backward_step(&closs)?;
        let mut stats = UpdateStats { critic_loss: closs.to_scalar()?, alpha: alpha as f32, ..Default::default() };
        // Actor and temperature.
        if self.updates.is_multiple_of(self.cfg.actor_update_every) {
            let s = self.actor.sample(&obs, &self.noise(rng, n)?)?;
            let (q1, q2) = self.critic.forward(&obs, &s.action)?;
            let aloss = actor_loss(&s.log_prob, &q1, &q2, alpha)?;
            // Only the actor's variables are stepped; the critic's gradients
            // from this loss are discarded.
            self.actor_opt.backward_step(&aloss)?;
            let tloss = alpha_loss(self.log_alpha.as_tensor(), &s.log_prob, self.target_entropy)?;
            self.alpha_opt.backward_step(&tloss)?;
            stats.actor_loss = aloss.to_scalar()?;
        }
        if self.updates.is_multiple_of(self.cfg.critic_target_update_every) {
            polyak(&self.target_vars, &self.critic_vars, self.cfg.critic_tau)?;
        }
        self.updates += 1;
        Ok(stats)
    }

    /// Every parameter: `actor.*`, `critic.*`, `target.*` and `log_alpha`.
    pub fn tensors(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for (prefix, vm) in self.var_maps() {
            snapshot::insert_prefixed(vm, prefix, &mut out)?;
        }
        out.insert("log_alpha".into(), self.log_alpha.as_tensor().to_device(&Device::Cpu)?);
        Ok(out)
    }

    /// Sets every parameter from [`CandleSac::tensors`]' names (other names
    /// are ignored); a missing name or a wrong shape is an error.
    pub fn set_tensors(&mut self, t: &HashMap<String, Tensor>) -> Result<()> {
        let log_alpha = t.get("log_alpha").ok_or_else(|| candle_core::Error::Msg("no tensor log_alpha".into()))?;
        let mut staged = Vec::new();
        for (prefix, vm) in self.var_maps() {
            staged.extend(snapshot::stage_prefixed(vm, prefix, t, &self.device)?);
        }
        for (var, src) in staged {
            var.set(&src)?;
        }
        self.log_alpha.set(&log_alpha.to_device(&self.device)?)
    }

    fn var_maps(&self) -> [(&'static str, &VarMap); 3] {
        [("actor.", &self.actor_vars), ("critic.", &self.critic_vars), ("target.", &self.target_vars)]
    }
}

/// `target <- tau * source + (1 - tau) * target`, variable by variable.
pub fn polyak(target: &VarMap, source: &VarMap, tau: f64) -> Result<()> {
    let t = target.data().lock().expect("varmap lock");
    let s = source.data().lock().expect("varmap lock");
    for (name, tv) in t.iter() {
        let sv = &s[name];
        let mixed = ((sv.as_tensor() * tau)? + (tv.as_tensor() * (1.0 - tau))?)?;
        tv.set(&mixed)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(v: &[f32]) -> Tensor {
        Tensor::from_vec(v.to_vec(), (v.len(), 1), &Device::Cpu).unwrap()
    }
    fn vals(x: &Tensor) -> Vec<f32> {
        x.flatten_all().unwrap().to_vec1().unwrap()
    }

    #[test]
    fn td_target_by_hand() {
        // r=1, Q'=(2, 3), logp=-1, alpha=0.1, gamma=0.99 -> 1 + 0.99*(2 + 0.1) = 3.079
        // not_done = 0 -> just r.
        let y = td_target(&t(&[1.0, 1.0]), &t(&[1.0, 0.0]), &t(&[2.0, 2.0]), &t(&[3.0, 3.0]), &t(&[-1.0, -1.0]), 0.1, 0.99).unwrap();
        let y = vals(&y);
        assert!((y[0] - 3.079).abs() < 1e-5 && (y[1] - 1.0).abs() < 1e-6, "{y:?}");
    }

    #[test]
    fn losses_by_hand() {
        let c: f32 = critic_loss(&t(&[1.0, 2.0]), &t(&[0.0, 0.0]), &t(&[0.0, 1.0])).unwrap().to_scalar().unwrap();
        // q1: ((1)^2 + (1)^2)/2 = 1 ; q2: (0 + 1)/2 = 0.5
        assert!((c - 1.5).abs() < 1e-6);
        let a: f32 = actor_loss(&t(&[-2.0, 0.0]), &t(&[1.0, 5.0]), &t(&[3.0, 4.0]), 0.5).unwrap().to_scalar().unwrap();
        // ((-1 - 1) + (0 - 4)) / 2 = -3
        assert!((a + 3.0).abs() < 1e-6);
        let la = Tensor::new(&[0.1f32.ln()], &Device::Cpu).unwrap();
        let l: f32 = alpha_loss(&la, &t(&[-1.0, -3.0]), -4.0).unwrap().to_scalar().unwrap();
        // 0.1 * mean(1 + 4, 3 + 4) = 0.6
        assert!((l - 0.6).abs() < 1e-5, "{l}");
    }

    #[test]
    fn polyak_mixes() {
        let (a, b) = (VarMap::new(), VarMap::new());
        let dev = Device::Cpu;
        a.get((1, 2), "w", candle_nn::Init::Const(1.0), DType::F32, &dev).unwrap();
        b.get((1, 2), "w", candle_nn::Init::Const(3.0), DType::F32, &dev).unwrap();
        polyak(&a, &b, 0.25).unwrap();
        let w = a.data().lock().unwrap()["w"].as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(w, vec![1.5, 1.5]);
    }

    #[test]
    fn tensors_round_trip() {
        let cfg = SacConfig { hidden: 8, layers: 2, ..Default::default() };
        let a = CandleSac::new(&cfg, 3, 2, &Device::Cpu).unwrap();
        let mut b = CandleSac::new(&cfg, 3, 2, &Device::Cpu).unwrap();
        b.set_tensors(&a.tensors().unwrap()).unwrap();
        let (ta, tb) = (a.tensors().unwrap(), b.tensors().unwrap());
        assert_eq!(ta.len(), tb.len());
        for (k, v) in &ta {
            assert_eq!(v.flatten_all().unwrap().to_vec1::<f32>().unwrap(), tb[k].flatten_all().unwrap().to_vec1::<f32>().unwrap(), "{k}");
        }
        let mut partial = ta.clone();
        partial.remove("critic.q2.l1.bias");
        assert!(b.set_tensors(&partial).unwrap_err().to_string().contains("critic.q2.l1.bias"));
    }
}
