//! The actor loop, free of messaging: steps an [`Env`] with random actions
//! for the seed steps, then with the latest policy; honours the learner's
//! step allowance; evaluates every `eval_every` steps.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use roved_nn::{snapshot, GaussianPolicy};
use roved_proto::{Doubles, EpisodeResult, EvalResult, Floats, FrameState, ModelKind, RunControl, StateBatch, Transition, TransitionBatch, WeightSnapshot};
use roved_runtime::config::RunConfig;
use roved_sim::{Env, EnvError};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Duration;

/// What the learner told the actor, filled in by the wiring.
#[derive(Default)]
pub struct Controls {
    pub allowed_env_steps: AtomicU64,
    /// Where a resumed run starts (the learner's next step and episode).
    pub start_seq: AtomicU64,
    pub start_episode: AtomicU64,
    pub stop: AtomicBool,
    pub weights: Mutex<Option<WeightSnapshot>>,
    /// The epoch of the learner this actor works for (0: none seen yet).
    pub learner_epoch: AtomicU64,
    /// A learner of another epoch has taken over: this actor stops, so that
    /// one started anew takes the steps from that learner's start.
    pub superseded: AtomicBool,
}

impl Controls {
    /// Takes a (valid) run control; one from a learner other than the one
    /// this actor started for marks the actor superseded and stopped.
    pub fn take(&self, rc: &RunControl) -> Take {
        let first = self.learner_epoch.compare_exchange(0, rc.learner_epoch, Ordering::Relaxed, Ordering::Relaxed);
        if first.is_err_and(|epoch| epoch != rc.learner_epoch) {
            self.stop.store(true, Ordering::Relaxed);
            return if self.superseded.swap(true, Ordering::Relaxed) { Take::Superseded } else { Take::NowSuperseded };
        }
        self.allowed_env_steps.fetch_max(rc.allowed_env_steps, Ordering::Relaxed);
        self.start_seq.store(rc.start_seq, Ordering::Relaxed);
        self.start_episode.store(rc.start_episode, Ordering::Relaxed);
        if rc.stop {
            self.stop.store(true, Ordering::Relaxed);
        }
        Take::Taken
    }
}

impl Controls {
    /// Waits until a run control shows that the learner has received
    /// `steps` steps, or the run has stopped, or `shutdown` says so, for at
    /// most `timeout`: an actor whose session closed on batches still
    /// queued for sending would leave the learner short of its last steps.
    /// Returns whether the learner has them.
    pub fn wait_received(&self, steps: u64, timeout: Duration, shutdown: &dyn Fn() -> bool) -> bool {
        let end = std::time::Instant::now() + timeout;
        loop {
            let received = self.start_seq.load(Ordering::Relaxed) >= steps;
            if received || self.stop.load(Ordering::Relaxed) || shutdown() || std::time::Instant::now() >= end {
                return received;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// What [`Controls::take`] did with a run control.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Take {
    Taken,
    /// The first control of a new learner.
    NowSuperseded,
    /// Another control of the new learner.
    Superseded,
}

/// What the actor sends out.
pub enum Outgoing {
    Transitions(TransitionBatch),
    /// The simulator states of the transitions just sent (runs that render
    /// frames only).
    States(StateBatch),
    Episode(EpisodeResult),
    Eval(EvalResult),
}

#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error("policy: {0}")]
    Policy(String),
}

impl From<candle_core::Error> for ActorError {
    fn from(e: candle_core::Error) -> Self {
        ActorError::Policy(e.to_string())
    }
}

/// What a policy snapshot must be for the actor to take it: of the policy
/// kind, with exactly the network's tensor names and shapes and the data
/// they need, and a version (the learner's SAC update count) the run can
/// reach and the learner can have reached by now (it has taken at most
/// the steps it allowed the actor), so that no snapshot can win for ever
/// by a version from the future.
pub struct SnapshotCheck {
    shapes: HashMap<String, Vec<usize>>,
    updates_per_step: u64,
    extra_updates: u64,
    max_version: u64,
}

impl SnapshotCheck {
    pub fn new(cfg: &RunConfig, obs_dim: usize, act_dim: usize) -> Result<Self, ActorError> {
        let shapes = PolicyHolder::new(cfg, obs_dim, act_dim)?.shapes();
        let (updates_per_step, extra_updates) = (cfg.sac.updates_per_step, cfg.sac.reset_updates + 1);
        let max_version = cfg.run.total_env_steps.saturating_mul(updates_per_step).saturating_add(extra_updates);
        Ok(SnapshotCheck { shapes, updates_per_step, extra_updates, max_version })
    }

    /// Why `s` is refused (a metric reason), if it is, while the learner
    /// has allowed the actor `allowed` steps.
    pub fn refusal(&self, s: &WeightSnapshot, allowed: u64) -> Option<&'static str> {
        if s.kind != ModelKind::Policy {
            return Some("wrong_kind");
        }
        if s.version > self.max_version {
            return Some("version_beyond_horizon");
        }
        if s.version > allowed.saturating_mul(self.updates_per_step).saturating_add(self.extra_updates) {
            return Some("version_ahead_of_run");
        }
        let names: std::collections::HashSet<&str> = s.tensors.iter().map(|t| t.name.as_str()).collect();
        if s.tensors.len() != self.shapes.len() || names.len() != s.tensors.len() {
            return Some("tensor_names");
        }
        for t in &s.tensors {
            let Some(want) = self.shapes.get(&t.name) else { return Some("tensor_names") };
            if t.shape.len() != want.len() || t.shape.iter().zip(want).any(|(&g, &w)| g as usize != w) {
                return Some("tensor_shape");
            }
            if t.data.0.len() != want.iter().product::<usize>() || t.data.0.iter().any(|x| !x.is_finite()) {
                return Some("tensor_data");
            }
        }
        None
    }
}

/// What a [`RunControl`] must be for the actor to obey it: no allowance,
/// start step or start episode beyond the run's length (an episode is at
/// least one step), so that no message can send the actor past the run.
/// Who may send one at all is Zenoh's access control (`roved_runtime::access`).
pub struct ControlCheck {
    horizon: u64,
}

impl ControlCheck {
    pub fn new(cfg: &RunConfig) -> Self {
        ControlCheck { horizon: cfg.run.total_env_steps }
    }

    /// Why `c` is refused (a metric reason), if it is.
    pub fn refusal(&self, c: &RunControl) -> Option<&'static str> {
        (c.allowed_env_steps > self.horizon || c.start_seq > self.horizon || c.start_episode > self.horizon).then_some("beyond_horizon")
    }
}

/// The current policy, hot-swapped by snapshot version.
pub struct PolicyHolder {
    vars: VarMap,
    policy: GaussianPolicy,
    version: Option<u64>,
}

impl PolicyHolder {
    pub fn new(cfg: &RunConfig, obs_dim: usize, act_dim: usize) -> Result<Self, ActorError> {
        let vars = VarMap::new();
        let s = &cfg.sac;
        let policy =
            GaussianPolicy::new(VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu), obs_dim, act_dim, s.hidden, s.layers, s.log_std_min, s.log_std_max)?;
        Ok(PolicyHolder { vars, policy, version: None })
    }

    pub fn version(&self) -> Option<u64> {
        self.version
    }

    /// The names and shapes a snapshot of this policy has.
    pub fn shapes(&self) -> HashMap<String, Vec<usize>> {
        self.vars.data().lock().unwrap_or_else(std::sync::PoisonError::into_inner).iter().map(|(k, v)| (k.clone(), v.dims().to_vec())).collect()
    }

    /// Loads a newer snapshot; an older or equal one is ignored.
    pub fn offer(&mut self, snap: &WeightSnapshot) -> Result<bool, ActorError> {
        if self.version.is_some_and(|v| snap.version <= v) {
            return Ok(false);
        }
        snapshot::import(&self.vars, &snap.tensors).map_err(|e| ActorError::Policy(e.to_string()))?;
        self.version = Some(snap.version);
        Ok(true)
    }

    fn obs(obs: &[f32]) -> candle_core::Result<Tensor> {
        Tensor::from_vec(obs.to_vec(), (1, obs.len()), &Device::Cpu)
    }

    pub fn sample(&self, obs: &[f32], rng: &mut impl Rng) -> Result<Vec<f32>, ActorError> {
        let noise = roved_nn::randn(rng, 1, self.policy.action_dim())?;
        Ok(self.policy.sample(&Self::obs(obs)?, &noise)?.action.flatten_all()?.to_vec1()?)
    }

    pub fn mean(&self, obs: &[f32]) -> Result<Vec<f32>, ActorError> {
        Ok(self.policy.mean_action(&Self::obs(obs)?)?.flatten_all()?.to_vec1()?)
    }
}

pub struct Actor<'a> {
    cfg: &'a RunConfig,
    actor_id: u32,
    controls: &'a Controls,
    shutdown: &'a dyn Fn() -> bool,
    policy: PolicyHolder,
    rng: ChaCha8Rng,
}

impl<'a> Actor<'a> {
    pub fn new(
        cfg: &'a RunConfig,
        actor_id: u32,
        obs_dim: usize,
        act_dim: usize,
        controls: &'a Controls,
        shutdown: &'a dyn Fn() -> bool,
    ) -> Result<Self, ActorError> {
        Ok(Actor {
            cfg,
            actor_id,
            controls,
            shutdown,
            policy: PolicyHolder::new(cfg, obs_dim, act_dim)?,
            rng: ChaCha8Rng::seed_from_u64(cfg.run.seed ^ 0xac70_0000),
        })
    }

    /// Takes the newest snapshot offered; one the policy cannot load is
    /// logged and dropped (the wiring checks snapshots before offering).
    fn swap_weights(&mut self) -> Result<(), ActorError> {
        let snap = self.controls.weights.lock().unwrap_or_else(std::sync::PoisonError::into_inner).take();
        if let Some(s) = snap {
            match self.policy.offer(&s) {
                Ok(true) => tracing::debug!(version = s.version, "policy weights swapped in"),
                Ok(false) => {}
                Err(e) => tracing::warn!(version = s.version, error = %e, "dropped a policy snapshot that does not fit the network"),
            }
        }
        Ok(())
    }

    fn stopped(&self) -> bool {
        (self.shutdown)() || self.controls.stop.load(Ordering::Relaxed)
    }

    /// Runs `total_env_steps` steps (or until stopped) on `env`, evaluating
    /// on `eval_env`. Returns the number of steps taken.
    pub fn run(&mut self, env: &mut dyn Env, eval_env: &mut dyn Env, out: &mut dyn FnMut(Outgoing)) -> Result<u64, ActorError> {
        let (cfg, total) = (self.cfg, self.cfg.run.total_env_steps);
        let act_dim = env.action_dim();
        let mut obs = env.reset()?;
        let mut seq = self.controls.start_seq.load(Ordering::Relaxed);
        let mut episode = self.controls.start_episode.load(Ordering::Relaxed);
        let mut t = 0u32;
        let (mut ep_return, mut ep_success) = (0f32, false);
        // The learner this actor steps for, from its first run control.
        let learner_epoch = self.controls.learner_epoch.load(Ordering::Relaxed);
        let mut batch =
            Batch { actor: self.actor_id, learner_epoch, transitions: Vec::with_capacity(cfg.actor.transition_batch), states: Vec::new(), scene: None };
        // With frames to render, the state of each transition's obs goes out
        // too, with its episode's scene (batches end at episode ends).
        let states = cfg.sends_states();
        if states {
            batch.scene = Some(env.snapshot()?.scene);
        }
        while seq < total && !self.stopped() {
            if seq >= self.controls.allowed_env_steps.load(Ordering::Relaxed) {
                // The learner must see every step before it lets us go on.
                batch.flush(out);
                std::thread::sleep(Duration::from_millis(1));
                continue;
            }
            self.swap_weights()?;
            let action: Vec<f32> = if seq < cfg.actor.num_seed_steps || self.policy.version().is_none() {
                (0..act_dim).map(|_| self.rng.gen_range(-1.0f32..=1.0)).collect()
            } else {
                self.policy.sample(&obs, &mut self.rng)?
            };
            if states {
                batch.states.push(FrameState { seq, state: Doubles(env.sim_state()?) });
            }
            let step = env.step(&action)?;
            batch.transitions.push(Transition {
                seq,
                episode,
                t,
                obs: Floats(std::mem::replace(&mut obs, step.obs.clone())),
                action: Floats(action),
                next_obs: Floats(step.obs),
                terminated: step.terminated,
                truncated: step.truncated,
                gt_reward: step.reward,
                success: step.success,
            });
            ep_return += step.reward;
            ep_success |= step.success;
            seq += 1;
            t += 1;
            if batch.transitions.len() >= cfg.actor.transition_batch {
                batch.flush(out);
            }
            if step.terminated || step.truncated {
                batch.flush(out);
                out(Outgoing::Episode(EpisodeResult { actor: self.actor_id, episode, env_steps: seq, length: t, gt_return: ep_return, success: ep_success }));
                obs = env.reset()?;
                if states {
                    batch.scene = Some(env.snapshot()?.scene);
                }
                (episode, t, ep_return, ep_success) = (episode + 1, 0, 0.0, false);
            }
            if seq.is_multiple_of(cfg.actor.eval_every) {
                batch.flush(out);
                out(Outgoing::Eval(self.evaluate(eval_env, seq)?));
            }
        }
        batch.flush(out);
        if seq == total && !seq.is_multiple_of(cfg.actor.eval_every) && !(self.shutdown)() {
            out(Outgoing::Eval(self.evaluate(eval_env, seq)?));
        }
        Ok(seq)
    }

    /// B-Pref evaluation: `eval_episodes` episodes with the mean action;
    /// an episode succeeds if `info['success']` was ever 1.
    pub fn evaluate(&mut self, env: &mut dyn Env, env_steps: u64) -> Result<EvalResult, ActorError> {
        self.swap_weights()?;
        let n = self.cfg.actor.eval_episodes;
        let (mut successes, mut returns) = (0u32, 0f64);
        for _ in 0..n {
            let mut obs = env.reset()?;
            let mut success = false;
            loop {
                let action = match self.policy.version() {
                    Some(_) => self.policy.mean(&obs)?,
                    None => (0..env.action_dim()).map(|_| self.rng.gen_range(-1.0f32..=1.0)).collect(),
                };
                let s = env.step(&action)?;
                returns += s.reward as f64;
                success |= s.success;
                obs = s.obs;
                if s.terminated || s.truncated {
                    break;
                }
            }
            successes += u32::from(success);
        }
        let r = EvalResult {
            actor: self.actor_id,
            env_steps,
            policy_version: self.policy.version().unwrap_or(0),
            episodes: n,
            success_rate: successes as f32 / n.max(1) as f32,
            mean_return: (returns / n.max(1) as f64) as f32,
        };
        tracing::info!(env_steps, success_rate = r.success_rate, mean_return = r.mean_return, policy_version = r.policy_version, "evaluation");
        Ok(r)
    }
}

/// The transitions (and their states) not sent yet: steps of one episode.
struct Batch {
    actor: u32,
    learner_epoch: u64,
    transitions: Vec<Transition>,
    states: Vec<FrameState>,
    /// The current episode's scene, when the run renders frames.
    scene: Option<Vec<f64>>,
}

impl Batch {
    fn flush(&mut self, out: &mut dyn FnMut(Outgoing)) {
        let Some(first) = self.transitions.first() else { return };
        let episode = first.episode;
        let (actor, learner_epoch) = (self.actor, self.learner_epoch);
        out(Outgoing::Transitions(TransitionBatch { actor, transitions: std::mem::take(&mut self.transitions), learner_epoch }));
        if let Some(scene) = &self.scene {
            let frames = std::mem::take(&mut self.states);
            out(Outgoing::States(StateBatch { actor, episode, scene: Doubles(scene.clone()), frames, learner_epoch }));
        }
    }
}

#[cfg(test)]
mod tests;
