//! Soft Actor-Critic (Haarnoja et al.), as PEBBLE/B-Pref run it: double Q
//! critics with a Polyak-averaged target, a tanh-Gaussian actor and a
//! learned temperature with target entropy `-|A|`.
//!
//! Two engines compute the same update (`compute.engine`):
//! [`fused::FusedSac`] (hand-fused CPU passes, the default) and
//! [`candle::CandleSac`] (candle autograd, CPU or GPU). The tests below run
//! both from the same weights on the same batches and noise and compare.

pub mod candle;
pub mod fused;

use crate::replay::Batch;
use ::candle_core::{Device, Result, Tensor};
use rand::Rng;
use roved_proto::{Floats, NamedTensor};
use roved_runtime::config::{ComputeSection, Engine, SacConfig};
use std::collections::HashMap;

#[derive(Debug, Clone, Copy, Default)]
pub struct UpdateStats {
    pub critic_loss: f32,
    pub actor_loss: f32,
    pub alpha: f32,
}

#[allow(clippy::large_enum_variant)] // one per learner: boxing would buy nothing
pub enum Sac {
    Fused(fused::FusedSac),
    Candle(candle::CandleSac),
}

/// The compute device of `compute` (an error names the fix when CUDA is
/// asked for but not compiled in).
pub fn device(compute: &ComputeSection) -> Result<Device> {
    match compute.cuda_ordinal().map_err(|e| ::candle_core::Error::Msg(e.to_string()))? {
        None => Ok(Device::Cpu),
        Some(i) => Device::new_cuda(i).map_err(|e| {
            ::candle_core::Error::Msg(format!(
                "compute.device = {:?}: {e} (build the learner with `cargo build --release -p roved-learner --features cuda` on a machine with the CUDA toolkit)",
                compute.device
            ))
        }),
    }
}

impl Sac {
    pub fn new(cfg: &SacConfig, compute: &ComputeSection, obs_dim: usize, act_dim: usize) -> Result<Self> {
        Ok(match compute.engine {
            Engine::Fused => Sac::Fused(fused::FusedSac::new(cfg, obs_dim, act_dim)?),
            Engine::Candle => Sac::Candle(candle::CandleSac::new(cfg, obs_dim, act_dim, &device(compute)?)?),
        })
    }

    /// One SAC update on `batch`, with `reward` (`batch.n` values) as the reward.
    pub fn update(&mut self, batch: &Batch, reward: &[f32], rng: &mut impl Rng) -> Result<UpdateStats> {
        match self {
            Sac::Fused(s) => s.update(batch, reward, rng),
            Sac::Candle(s) => s.update(batch, reward, rng),
        }
    }

    /// Updates done so far (the policy's version number).
    pub fn updates(&self) -> u64 {
        match self {
            Sac::Fused(s) => s.updates,
            Sac::Candle(s) => s.updates,
        }
    }

    pub fn set_updates(&mut self, n: u64) {
        match self {
            Sac::Fused(s) => s.updates = n,
            Sac::Candle(s) => s.updates = n,
        }
    }

    /// Fresh critics (PEBBLE, when the unsupervised phase ends).
    pub fn reset_critic(&mut self) -> Result<()> {
        match self {
            Sac::Fused(s) => s.reset_critic(),
            Sac::Candle(s) => s.reset_critic(),
        }
    }

    pub fn alpha(&self) -> Result<f64> {
        match self {
            Sac::Fused(s) => Ok(s.alpha()),
            Sac::Candle(s) => s.alpha(),
        }
    }

    /// Every parameter (`actor.*`, `critic.*`, `target.*`, `log_alpha`) and,
    /// for the fused engine, the optimizer state (`adam.*`).
    pub fn tensors(&self) -> Result<HashMap<String, Tensor>> {
        match self {
            Sac::Fused(s) => s.tensors(),
            Sac::Candle(s) => s.tensors(),
        }
    }

    /// Restores [`Sac::tensors`] (also across engines: what one engine
    /// lacks, the other starts afresh).
    pub fn set_tensors(&mut self, t: &HashMap<String, Tensor>) -> Result<()> {
        match self {
            Sac::Fused(s) => s.set_tensors(t).map(|_| ()),
            Sac::Candle(s) => s.set_tensors(t),
        }
    }

    /// The policy's weights as the actor loads them (`l{i}.weight` /
    /// `l{i}.bias` of [`roved_nn::GaussianPolicy`]'s trunk), sorted by name.
    pub fn actor_snapshot(&self) -> Result<Vec<NamedTensor>> {
        let all = self.tensors()?;
        let mut out: Vec<NamedTensor> = all
            .iter()
            .filter_map(|(k, t)| k.strip_prefix("actor.").map(|name| (name, t)))
            .map(|(name, t)| {
                Ok(NamedTensor {
                    name: name.to_string(),
                    shape: t.dims().iter().map(|&d| d as u32).collect(),
                    data: Floats(t.flatten_all()?.to_vec1::<f32>()?),
                })
            })
            .collect::<Result<_>>()?;
        out.sort_by(|a, b| a.name.cmp(&b.name));
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use roved_nn::GaussianPolicy;

    fn small_cfg() -> SacConfig {
        SacConfig { hidden: 32, layers: 2, actor_lr: 3e-3, critic_lr: 3e-3, alpha_lr: 3e-3, ..Default::default() }
    }

    fn engines(cfg: &SacConfig, obs: usize, act: usize) -> (Sac, Sac) {
        let f = Sac::new(cfg, &ComputeSection { engine: Engine::Fused, ..Default::default() }, obs, act).unwrap();
        let mut c = Sac::new(cfg, &ComputeSection { engine: Engine::Candle, ..Default::default() }, obs, act).unwrap();
        c.set_tensors(&f.tensors().unwrap()).unwrap();
        (f, c)
    }

    fn random_batch(rng: &mut impl Rng, n: usize, obs: usize, act: usize) -> Batch {
        let mut v = |k: usize| (0..k).map(|_| rng.gen_range(-1.0f32..1.0)).collect::<Vec<_>>();
        Batch { n, obs: v(n * obs), action: v(n * act), reward: v(n), next_obs: v(n * obs), not_done: (0..n).map(|i| (i % 7 != 0) as u8 as f32).collect() }
    }

    fn max_rel_diff(a: &HashMap<String, Tensor>, b: &HashMap<String, Tensor>) -> (f32, String) {
        let mut worst = (0f32, String::new());
        for (k, ta) in a.iter().filter(|(k, _)| !k.starts_with("adam.")) {
            let x: Vec<f32> = ta.flatten_all().unwrap().to_vec1().unwrap();
            let y: Vec<f32> = b[k].flatten_all().unwrap().to_vec1().unwrap();
            let scale = y.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-3);
            let d = x.iter().zip(&y).fold(0f32, |m, (p, q)| m.max((p - q).abs())) / scale;
            if d > worst.0 {
                worst = (d, k.clone());
            }
        }
        worst
    }

    /// The fused engine reproduces candle's update: same losses step by step
    /// and the same parameters after a short seeded run of the paper's
    /// network shape (3 hidden layers) at reduced width. Bound: relative
    /// 1e-3 on losses and parameters after 30 updates (f32, different
    /// summation orders; Adam's first steps amplify differences of
    /// near-zero gradients, hence not 1e-5).
    #[test]
    fn fused_and_candle_engines_agree_over_a_seeded_run() {
        let cfg = SacConfig { hidden: 64, layers: 3, critic_target_update_every: 2, ..Default::default() };
        let (obs, act, n) = (9, 3, 256);
        let (mut f, mut c) = engines(&cfg, obs, act);
        assert_eq!(max_rel_diff(&f.tensors().unwrap(), &c.tensors().unwrap()).0, 0.0);
        let mut data_rng = ChaCha8Rng::seed_from_u64(7);
        let (mut rf, mut rc) = (ChaCha8Rng::seed_from_u64(8), ChaCha8Rng::seed_from_u64(8));
        for step in 0..30 {
            let b = random_batch(&mut data_rng, n, obs, act);
            let sf = f.update(&b, &b.reward, &mut rf).unwrap();
            let sc = c.update(&b, &b.reward, &mut rc).unwrap();
            for (what, x, y) in [("critic", sf.critic_loss, sc.critic_loss), ("actor", sf.actor_loss, sc.actor_loss), ("alpha", sf.alpha, sc.alpha)] {
                assert!((x - y).abs() <= 1e-3 * y.abs().max(1e-2), "update {step}: {what} loss fused {x} vs candle {y}");
            }
        }
        let (d, name) = max_rel_diff(&f.tensors().unwrap(), &c.tensors().unwrap());
        assert!(d < 1e-3, "after 30 updates {name} differs by {d} (relative)");
        assert_eq!(f.updates(), 30);
    }

    #[test]
    fn sac_learns_a_one_step_bandit_with_either_engine() {
        // Reward = -(a - 0.5)^2 on a 1-d action, no bootstrapping: the mean
        // action should move towards 0.5 and the critic loss should fall.
        for engine in [Engine::Fused, Engine::Candle] {
            let mut sac = Sac::new(&small_cfg(), &ComputeSection { engine, ..Default::default() }, 2, 1).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(1);
            let n = 128;
            let obs = vec![1.0f32; n * 2];
            let (mut first, mut last) = (None, 0.0);
            let mut policy_rng = ChaCha8Rng::seed_from_u64(2);
            for _ in 0..400 {
                // Sample actions from the current policy as the actor would.
                let policy = actor_of(&sac);
                let noise = roved_nn::randn(&mut policy_rng, n, 1).unwrap();
                let action: Vec<f32> =
                    policy.sample(&roved_nn::matrix(obs.clone(), n, 2).unwrap(), &noise).unwrap().action.flatten_all().unwrap().to_vec1().unwrap();
                let reward: Vec<f32> = action.iter().map(|a| -(a - 0.5) * (a - 0.5)).collect();
                let batch = Batch { n, obs: obs.clone(), action, reward: reward.clone(), next_obs: obs.clone(), not_done: vec![0.0; n] };
                let s = sac.update(&batch, &reward, &mut rng).unwrap();
                first.get_or_insert(s.critic_loss);
                last = s.critic_loss;
            }
            let mean: f32 = actor_of(&sac).mean_action(&roved_nn::matrix(vec![1.0, 1.0], 1, 2).unwrap()).unwrap().flatten_all().unwrap().to_vec1().unwrap()[0];
            assert!((mean - 0.5).abs() < 0.15, "{engine:?}: mean action {mean}");
            assert!(last < first.unwrap(), "{engine:?}: critic loss {first:?} -> {last}");
        }
    }

    /// The policy as the actor service would load it from a snapshot.
    fn actor_of(sac: &Sac) -> GaussianPolicy {
        let vm = candle_nn::VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&vm, ::candle_core::DType::F32, &Device::Cpu);
        let cfg = small_cfg();
        let p = GaussianPolicy::new(vb, 2, 1, cfg.hidden, cfg.layers, cfg.log_std_min, cfg.log_std_max).unwrap();
        roved_nn::snapshot::import(&vm, &sac.actor_snapshot().unwrap()).unwrap();
        p
    }

    #[test]
    fn fused_checkpoint_state_restores_optimizer_moments() {
        let cfg = small_cfg();
        let (mut f, _) = engines(&cfg, 4, 2);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let b = random_batch(&mut rng, 64, 4, 2);
        f.update(&b, &b.reward, &mut rng).unwrap();
        let saved = f.tensors().unwrap();
        let mut g = Sac::new(&cfg, &ComputeSection::default(), 4, 2).unwrap();
        g.set_tensors(&saved).unwrap();
        g.set_updates(f.updates());
        // Same next update from the same state: Adam's moments came along.
        let (mut r1, mut r2) = (ChaCha8Rng::seed_from_u64(4), ChaCha8Rng::seed_from_u64(4));
        let s1 = f.update(&b, &b.reward, &mut r1).unwrap();
        let s2 = g.update(&b, &b.reward, &mut r2).unwrap();
        assert_eq!(s1.critic_loss, s2.critic_loss);
        let (d, name) = max_rel_diff(&f.tensors().unwrap(), &g.tensors().unwrap());
        assert_eq!(d, 0.0, "{name}");
    }
}
