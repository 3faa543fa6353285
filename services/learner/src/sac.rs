//! Soft Actor-Critic (Haarnoja et al.), as PEBBLE/B-Pref run it: double Q
//! critics with a Polyak-averaged target, a tanh-Gaussian actor and a
//! learned temperature with target entropy `-|A|`.

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use rand::Rng;
use roved_nn::{Activation, GaussianPolicy, Mlp};
use roved_runtime::config::SacConfig;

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

#[derive(Debug, Clone, Copy, Default)]
pub struct UpdateStats {
    pub critic_loss: f32,
    pub actor_loss: f32,
    pub alpha: f32,
}

pub struct Sac {
    cfg: SacConfig,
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

impl Sac {
    pub fn new(cfg: &SacConfig, obs_dim: usize, act_dim: usize) -> Result<Self> {
        let dev = Device::Cpu;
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
        let (critic_vars, critic, target_vars, target, critic_opt) = Self::fresh_critic(cfg, obs_dim, act_dim)?;
        let log_alpha = Var::from_tensor(&Tensor::new(&[cfg.init_alpha.ln() as f32], &dev)?)?;
        Ok(Sac {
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
    fn fresh_critic(cfg: &SacConfig, obs_dim: usize, act_dim: usize) -> Result<(VarMap, DoubleQ, VarMap, DoubleQ, AdamW)> {
        let dev = Device::Cpu;
        let critic_vars = VarMap::new();
        let critic = DoubleQ::new(VarBuilder::from_varmap(&critic_vars, DType::F32, &dev), obs_dim, act_dim, cfg)?;
        let target_vars = VarMap::new();
        let target = DoubleQ::new(VarBuilder::from_varmap(&target_vars, DType::F32, &dev), obs_dim, act_dim, cfg)?;
        polyak(&target_vars, &critic_vars, 1.0)?;
        let opt = adam(critic_vars.all_vars(), cfg.critic_lr)?;
        Ok((critic_vars, critic, target_vars, target, opt))
    }

    /// Fresh critics and critic optimizer (PEBBLE does this when the
    /// unsupervised phase ends, since its Q values were for the entropy
    /// reward).
    pub fn reset_critic(&mut self) -> Result<()> {
        let (cv, c, tv, t, opt) = Self::fresh_critic(&self.cfg, self.obs_dim, self.act_dim)?;
        (self.critic_vars, self.critic, self.target_vars, self.target, self.critic_opt) = (cv, c, tv, t, opt);
        Ok(())
    }

    pub fn alpha(&self) -> Result<f64> {
        Ok(self.log_alpha.as_tensor().exp()?.to_vec1::<f32>()?[0] as f64)
    }

    /// One SAC update on `batch`, with `reward` (`[batch, 1]`) as the reward.
    pub fn update(&mut self, batch: &Batch, reward: &Tensor, rng: &mut impl Rng) -> Result<UpdateStats> {
        let n = batch.obs.dim(0)?;
        let alpha = self.alpha()?;
        // Critic.
        let next = self.actor.sample(&batch.next_obs, &roved_nn::randn(rng, n, self.act_dim)?)?;
        let (tq1, tq2) = self.target.forward(&batch.next_obs, &next.action)?;
        let y = td_target(reward, &batch.not_done, &tq1, &tq2, &next.log_prob, alpha, self.cfg.gamma)?.detach();
        let (q1, q2) = self.critic.forward(&batch.obs, &batch.action)?;
        let closs = critic_loss(&q1, &q2, &y)?;
        self.critic_opt.backward_step(&closs)?;
        let mut stats = UpdateStats { critic_loss: closs.to_scalar()?, alpha: alpha as f32, ..Default::default() };
        // Actor and temperature.
        if self.updates % self.cfg.actor_update_every == 0 {
            let s = self.actor.sample(&batch.obs, &roved_nn::randn(rng, n, self.act_dim)?)?;
            let (q1, q2) = self.critic.forward(&batch.obs, &s.action)?;
            let aloss = actor_loss(&s.log_prob, &q1, &q2, alpha)?;
            // Only the actor's variables are stepped; the critic's gradients
            // from this loss are discarded.
            self.actor_opt.backward_step(&aloss)?;
            let tloss = alpha_loss(self.log_alpha.as_tensor(), &s.log_prob, self.target_entropy)?;
            self.alpha_opt.backward_step(&tloss)?;
            stats.actor_loss = aloss.to_scalar()?;
        }
        if self.updates % self.cfg.critic_target_update_every == 0 {
            polyak(&self.target_vars, &self.critic_vars, self.cfg.critic_tau)?;
        }
        self.updates += 1;
        Ok(stats)
    }

    /// A stochastic action for each observation row (used in tests).
    pub fn act(&self, obs: &Tensor, rng: &mut impl Rng) -> Result<Tensor> {
        let n = obs.dim(0)?;
        Ok(self.actor.sample(obs, &roved_nn::randn(rng, n, self.act_dim)?)?.action)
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
    use rand::SeedableRng;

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
    fn sac_learns_a_one_step_bandit() {
        // Reward = -(a - 0.5)^2 on a 1-d action, no bootstrapping: the mean
        // action should move towards 0.5 and the critic loss should fall.
        let cfg = SacConfig { hidden: 32, layers: 2, actor_lr: 3e-3, critic_lr: 3e-3, alpha_lr: 3e-3, ..Default::default() };
        let mut sac = Sac::new(&cfg, 2, 1).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let n = 128;
        let obs = Tensor::ones((n, 2), DType::F32, &Device::Cpu).unwrap();
        let mut first = None;
        let mut last = 0.0;
        for _ in 0..400 {
            let action = sac.act(&obs, &mut rng).unwrap().detach();
            let reward = ((&action - 0.5).unwrap().sqr().unwrap() * -1.0).unwrap();
            let batch = Batch {
                obs: obs.clone(),
                action,
                reward: reward.clone(),
                next_obs: obs.clone(),
                not_done: Tensor::zeros((n, 1), DType::F32, &Device::Cpu).unwrap(),
            };
            let s = sac.update(&batch, &reward, &mut rng).unwrap();
            first.get_or_insert(s.critic_loss);
            last = s.critic_loss;
        }
        let mean: f32 = sac.actor.mean_action(&obs.narrow(0, 0, 1).unwrap()).unwrap().flatten_all().unwrap().to_vec1().unwrap()[0];
        assert!((mean - 0.5).abs() < 0.15, "mean action {mean}");
        assert!(last < first.unwrap(), "critic loss {first:?} -> {last}");
    }
}
