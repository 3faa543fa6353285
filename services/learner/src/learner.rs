//! The learner's algorithm as a state machine, free of any messaging:
//! PEBBLE (Lee et al. 2021) step by step, or SAC on the ground-truth reward.
//!
//! The wiring feeds it transitions and labels and calls [`Learner::poll`]
//! for the next piece of work. Env step `s` is processed once transition
//! `s` has arrived, exactly as B-Pref's training loop would at that step:
//!
//! 1. `s < num_seed_steps`: nothing (the actor acts at random);
//! 2. PEBBLE, `s < seed + unsup`: one SAC update on the k-NN state-entropy
//!    reward ([`crate::entropy`]);
//! 3. PEBBLE, `s == seed + unsup`: the first feedback round (uniform pairs),
//!    reward training, relabelling, critic reset and `reset_updates` updates;
//! 4. PEBBLE, later: every `feedback.every` steps while budget is left, a
//!    round of `pairs_per_round` pairs; then one SAC update on the learned
//!    reward;
//! 5. `sac-gt`, `s >= seed`: one SAC update on the simulator's reward.

use crate::pairs;
use crate::replay::{ReplayBuffer, Segment};
use crate::reward_model::{PreferenceBuffer, RewardEnsemble, RewardTrainStats};
use crate::sac::{Sac, UpdateStats};
use crate::entropy::{intrinsic_reward, RunningMeanStd};
use candle_core::Result;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use roved_proto::{LabelBatch, LabelRequest, SegmentPair, TransitionBatch};
use roved_runtime::config::{Method, PairSampling, RunConfig};
use std::collections::HashMap;
use std::time::{Duration, Instant};

/// What the wiring should do next.
#[derive(Debug)]
pub enum Work {
    /// Nothing to do until more transitions (or the pending labels) arrive.
    Idle,
    /// Ask the router to label these pairs, then call [`Learner::apply_labels`].
    Query(LabelRequest),
    /// One env step was processed (with `updates` SAC updates).
    Stepped { updates: u64 },
    /// All `total_env_steps` are processed.
    Finished,
}

/// Where the learner's time went.
#[derive(Debug, Clone, Copy, Default)]
pub struct Timing {
    pub sac: Duration,
    pub reward_train: Duration,
    pub relabel: Duration,
    pub pair_sampling: Duration,
}

struct Pending {
    request_id: u64,
    pairs: HashMap<u64, (Segment, Segment)>,
    first: bool,
}

pub struct Learner {
    cfg: RunConfig,
    pub replay: ReplayBuffer,
    pub sac: Sac,
    pub reward: RewardEnsemble,
    pub prefs: PreferenceBuffer,
    entropy_stats: RunningMeanStd,
    rng: ChaCha8Rng,
    received: u64,
    processed: u64,
    interact: u64,
    feedback_at: Option<u64>,
    reward_trained: bool,
    pending: Option<Pending>,
    next_pair_id: u64,
    next_request_id: u64,
    pub oracle_used: u64,
    pub oracle_budget: u64,
    pub timing: Timing,
    pub reward_history: Vec<RewardTrainStats>,
    pub last_update: UpdateStats,
    pub rejected_transitions: u64,
}

impl Learner {
    pub fn new(cfg: &RunConfig, obs_dim: usize, act_dim: usize) -> Result<Self> {
        let row = obs_dim + act_dim;
        Ok(Learner {
            replay: ReplayBuffer::new(obs_dim, act_dim, cfg.sac.replay_capacity),
            sac: Sac::new(&cfg.sac, obs_dim, act_dim)?,
            reward: RewardEnsemble::new(&cfg.reward, row)?,
            prefs: PreferenceBuffer::new(row, cfg.reward.segment_len as usize),
            entropy_stats: RunningMeanStd::default(),
            rng: ChaCha8Rng::seed_from_u64(cfg.run.seed ^ 0x1ea2_4e20),
            received: 0,
            processed: 0,
            interact: 0,
            feedback_at: None,
            reward_trained: false,
            pending: None,
            next_pair_id: 0,
            next_request_id: 0,
            oracle_used: 0,
            oracle_budget: cfg.oracle.budget,
            timing: Timing::default(),
            reward_history: Vec::new(),
            last_update: UpdateStats::default(),
            rejected_transitions: 0,
            cfg: cfg.clone(),
        })
    }

    pub fn received(&self) -> u64 {
        self.received
    }

    pub fn processed(&self) -> u64 {
        self.processed
    }

    pub fn awaiting_labels(&self) -> bool {
        self.pending.is_some()
    }

    /// The actor may step while its count is below this (flow control).
    pub fn allowed_env_steps(&self) -> u64 {
        (self.processed + self.cfg.actor.max_lead).min(self.cfg.run.total_env_steps)
    }

    /// Stores a batch. The ground-truth reward is stored only for `sac-gt`;
    /// PEBBLE stores the learned reward (0 until the model is trained).
    /// Transitions out of order or of the wrong size are counted and dropped.
    pub fn add_transitions(&mut self, batch: &TransitionBatch) -> Result<()> {
        let accepted: Vec<_> = batch
            .transitions
            .iter()
            .filter(|t| {
                let ok = t.seq == self.received;
                if ok {
                    self.received += 1;
                } else {
                    self.rejected_transitions += 1;
                }
                ok
            })
            .collect();
        let rewards: Vec<f32> = match self.cfg.run.method {
            Method::SacGt => accepted.iter().map(|t| t.gt_reward).collect(),
            Method::Pebble if self.reward_trained => {
                let mut rows = Vec::with_capacity(accepted.len() * self.replay.row_dim());
                for t in &accepted {
                    rows.extend_from_slice(&t.obs.0);
                    rows.extend_from_slice(&t.action.0);
                }
                if rows.len() == accepted.len() * self.replay.row_dim() {
                    self.reward.predict(&rows, accepted.len())?
                } else {
                    vec![0.0; accepted.len()]
                }
            }
            Method::Pebble => vec![0.0; accepted.len()],
        };
        for (t, r) in accepted.iter().zip(rewards) {
            if !self.replay.push(batch.actor, t, r) {
                self.rejected_transitions += 1;
            }
        }
        Ok(())
    }

    fn warmup_end(&self) -> u64 {
        self.cfg.actor.num_seed_steps + self.cfg.unsup.steps
    }

    fn budget_left(&self) -> u64 {
        self.oracle_budget.saturating_sub(self.oracle_used)
    }

    /// The next piece of work; see the module docs for the schedule.
    pub fn poll(&mut self) -> Result<Work> {
        if self.pending.is_some() {
            return Ok(Work::Idle);
        }
        if self.processed >= self.cfg.run.total_env_steps {
            return Ok(Work::Finished);
        }
        if self.processed >= self.received {
            return Ok(Work::Idle);
        }
        let s = self.processed;
        let seed = self.cfg.actor.num_seed_steps;
        let mut updates = 0;
        match self.cfg.run.method {
            Method::SacGt => {
                if s >= seed {
                    updates += self.sac_updates(RewardSource::Stored)?;
                }
            }
            Method::Pebble => {
                let warm = self.warmup_end();
                if s >= warm && self.feedback_at != Some(s) {
                    let first = s == warm;
                    let due = first || (self.interact >= self.cfg.feedback.every && self.budget_left() > 0);
                    if due {
                        self.feedback_at = Some(s);
                        if let Some(req) = self.start_round(first)? {
                            return Ok(Work::Query(req));
                        }
                    }
                }
                if s >= warm {
                    updates += self.sac_updates(RewardSource::Stored)?;
                } else if s >= seed {
                    updates += self.sac_updates(RewardSource::Entropy)?;
                }
            }
        }
        self.interact += 1;
        self.processed += 1;
        Ok(Work::Stepped { updates })
    }

    fn sac_updates(&mut self, source: RewardSource) -> Result<u64> {
        if self.replay.len() < 2 {
            return Ok(0);
        }
        let start = Instant::now();
        for _ in 0..self.cfg.sac.updates_per_step {
            self.one_update(source)?;
        }
        self.timing.sac += start.elapsed();
        Ok(self.cfg.sac.updates_per_step)
    }

    fn one_update(&mut self, source: RewardSource) -> Result<()> {
        let batch = self.replay.sample(&mut self.rng, self.cfg.sac.batch_size)?;
        let reward = match source {
            RewardSource::Stored => batch.reward.clone(),
            RewardSource::Entropy => {
                let obs: Vec<f32> = batch.obs.flatten_all()?.to_vec1()?;
                let d = batch.obs.dim(1)?;
                let k = self.cfg.unsup.k.min(self.replay.len() - 1);
                intrinsic_reward(&obs, self.replay.all_obs(), d, k, &mut self.entropy_stats)?
            }
        };
        self.last_update = self.sac.update(&batch, &reward, &mut self.rng)?;
        Ok(())
    }

    /// Samples the pairs of a feedback round; `None` if there are none to ask.
    fn start_round(&mut self, first: bool) -> Result<Option<LabelRequest>> {
        let start = Instant::now();
        let wanted = if first { self.cfg.feedback.initial_pairs } else { self.cfg.feedback.pairs_per_round };
        let n = (wanted as u64).min(self.budget_left()) as usize;
        let len = self.cfg.reward.segment_len as usize;
        let chosen = if first || self.cfg.feedback.sampling == PairSampling::Uniform {
            pairs::uniform(&self.replay, n, len, &mut self.rng)
        } else {
            pairs::by_disagreement(&self.replay, &self.reward, n, self.cfg.feedback.candidate_factor, len, &mut self.rng)?
        };
        self.timing.pair_sampling += start.elapsed();
        if chosen.is_empty() {
            return Ok(None);
        }
        let mut wire = Vec::with_capacity(chosen.len());
        let mut kept = HashMap::with_capacity(chosen.len());
        for (l, r) in chosen {
            let pair_id = self.next_pair_id;
            self.next_pair_id += 1;
            wire.push(SegmentPair { pair_id, left: l.at, right: r.at });
            kept.insert(pair_id, (l, r));
        }
        let request_id = self.next_request_id;
        self.next_request_id += 1;
        self.pending = Some(Pending { request_id, pairs: kept, first });
        Ok(Some(LabelRequest { request_id, pairs: wire }))
    }

    /// Takes the labels of the pending round: stores the labelled pairs,
    /// trains the reward model, relabels the replay buffer, and after the
    /// first round resets the critic. Returns the reward-training stats, or
    /// `None` if the batch was not for the pending request.
    pub fn apply_labels(&mut self, batch: &LabelBatch) -> Result<Option<RewardTrainStats>> {
        match &self.pending {
            Some(p) if p.request_id == batch.request_id => {}
            _ => return Ok(None),
        }
        let pending = self.pending.take().expect("checked above");
        self.oracle_used = batch.oracle_used;
        self.oracle_budget = batch.oracle_budget;
        for label in &batch.labels {
            if let (Some(pref), Some((l, r))) = (label.preference, pending.pairs.get(&label.pair_id)) {
                self.prefs.push(&l.rows, &r.rows, pref.right_mass());
            }
        }
        let start = Instant::now();
        let stats = self.reward.train(&self.prefs, self.cfg.reward.steps_per_update, &mut self.rng)?;
        self.timing.reward_train += start.elapsed();
        self.reward_trained = !self.prefs.is_empty();
        self.reward_history.push(stats);
        self.relabel()?;
        if pending.first {
            self.sac.reset_critic()?;
            let start = Instant::now();
            for _ in 0..self.cfg.sac.reset_updates {
                self.one_update(RewardSource::Stored)?;
            }
            self.timing.sac += start.elapsed();
        }
        self.interact = 0;
        Ok(Some(stats))
    }

    /// Gives up on the pending round (no labels came): training goes on and
    /// the next round is tried `feedback.every` steps later.
    pub fn abandon_labels(&mut self) {
        if self.pending.take().is_some() {
            self.interact = 0;
        }
    }

    fn relabel(&mut self) -> Result<()> {
        if !self.reward_trained {
            return Ok(());
        }
        let start = Instant::now();
        let reward = &self.reward;
        self.replay.relabel(10_000, |rows, n| reward.predict(rows, n))?;
        self.timing.relabel += start.elapsed();
        Ok(())
    }

    /// Saves actor, critic and reward-model weights (safetensors) into `dir`.
    pub fn save_weights(&self, dir: &std::path::Path) -> Result<()> {
        std::fs::create_dir_all(dir)?;
        self.sac.actor_vars.save(dir.join("actor.safetensors"))?;
        self.sac.critic_vars.save(dir.join("critic.safetensors"))?;
        for (i, vm) in self.reward.vars().iter().enumerate() {
            vm.save(dir.join(format!("reward-{i}.safetensors")))?;
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy)]
enum RewardSource {
    Stored,
    Entropy,
}
