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
//! 5. `sac-gt`, `s >= seed`: one SAC update on the simulator's reward;
//!    `vle-reward`, likewise on the frozen VLE's reward (Eq. 3).
//!
//! ROVED and its ablations follow PEBBLE's schedule; from the second round
//! on, a round's N pairs are labelled by the VLE and sent with the filter's
//! evidence, and the router decides which of them the oracle sees
//! ([`crate::roved`]).

use crate::embeddings::EmbeddingJoin;
use crate::entropy::{intrinsic_reward, RunningMeanStd};
use crate::epochs::Epochs;
use crate::feedback::Feedback;
use crate::pairs;
use crate::replay::{ReplayBuffer, Segment};
use crate::reward_model::{PreferenceBuffer, RewardEnsemble, RewardTrainStats};
use crate::roved::{OraclePair, Roved, VlePair};
use crate::sac::Sac;
use crate::stats::Stats;
use crate::LearnerError;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use roved_proto::{FilterEvidence, FrameEmbeddings, LabelBatch, LabelRequest, LabelSource, ModelKind, SegmentPair, TransitionBatch, WeightSnapshot};
use roved_runtime::config::{AdaptConfig, Method, OnExhausted, PairSampling, RunConfig};
use roved_vle::adapters::AdaptStats;
use std::collections::HashMap;
use std::time::Instant;

type Result<T> = std::result::Result<T, LearnerError>;

const RNG_SALT: u64 = 0x1ea2_4e20;

/// What the wiring should do next.
#[derive(Debug)]
pub enum Work {
    /// Nothing to do until more transitions (or the pending labels) arrive.
    Idle,
    /// Ask the router to label these pairs, then call [`Learner::apply_labels`]
    /// with the answer (or [`Learner::abandon_labels`]).
    Query(LabelRequest),
    /// One env step was processed (with `updates` SAC updates).
    Stepped { updates: u64 },
    /// All `total_env_steps` are processed.
    Finished,
}

/// The learner's algorithm: its networks and buffers, with the feedback
/// rounds ([`Feedback`]), the embedding join ([`EmbeddingJoin`]) and its
/// statistics ([`Stats`]) as parts of their own.
pub struct Learner {
    cfg: RunConfig,
    pub(crate) replay: ReplayBuffer,
    pub(crate) sac: Sac,
    pub(crate) reward: RewardEnsemble,
    pub(crate) prefs: PreferenceBuffer,
    pub(crate) entropy_stats: RunningMeanStd,
    pub(crate) rng: ChaCha8Rng,
    /// Transitions stored (the next expected `seq`).
    pub(crate) received: u64,
    /// Env steps processed by the schedule.
    pub(crate) processed: u64,
    pub(crate) reward_trained: bool,
    pub(crate) feedback: Feedback,
    pub(crate) roved: Roved,
    embeddings: EmbeddingJoin,
    /// The learner epoch each step was made for.
    pub(crate) epochs: Epochs,
    stats: Stats,
    /// Since when a due ROVED round waits for frame embeddings.
    frame_wait: Option<Instant>,
}

/// How far ahead of the newest transition received a frame embedding may
/// arrive: the actor leads the learner by at most `actor.max_lead` steps
/// plus a batch in flight; four times that leaves room for timing.
fn embeddings_ahead(cfg: &RunConfig) -> u64 {
    4 * (cfg.actor.max_lead + cfg.actor.transition_batch as u64)
}

impl Learner {
    pub fn new(cfg: &RunConfig, obs_dim: usize, act_dim: usize) -> Result<Self> {
        let row = obs_dim + act_dim;
        Ok(Learner {
            replay: ReplayBuffer::new(obs_dim, act_dim, cfg.sac.replay_capacity),
            sac: Sac::new(&cfg.sac, &cfg.compute, obs_dim, act_dim)?,
            reward: RewardEnsemble::new(&cfg.reward, &cfg.compute, row)?,
            prefs: PreferenceBuffer::new(row, cfg.reward.segment_len as usize),
            entropy_stats: RunningMeanStd::default(),
            rng: ChaCha8Rng::seed_from_u64(cfg.run.seed ^ RNG_SALT),
            received: 0,
            processed: 0,
            reward_trained: false,
            feedback: Feedback::new(&cfg.feedback, cfg.oracle.budget),
            roved: Roved::new(cfg.run.method, &cfg.filter, &cfg.adapt, crate::roved::adapter_engine(cfg.compute.engine)),
            embeddings: EmbeddingJoin::new(cfg.actor.count, embeddings_ahead(cfg)),
            epochs: Epochs::default(),
            stats: Stats::default(),
            frame_wait: None,
            cfg: cfg.clone(),
        })
    }

    pub(crate) fn rng_seed(&self) -> u64 {
        self.cfg.run.seed ^ RNG_SALT
    }

    pub fn config(&self) -> &RunConfig {
        &self.cfg
    }

    pub fn received(&self) -> u64 {
        self.received
    }

    pub fn processed(&self) -> u64 {
        self.processed
    }

    pub fn replay(&self) -> &ReplayBuffer {
        &self.replay
    }

    pub fn prefs(&self) -> &PreferenceBuffer {
        &self.prefs
    }

    pub fn sac(&self) -> &Sac {
        &self.sac
    }

    pub fn reward(&self) -> &RewardEnsemble {
        &self.reward
    }

    pub fn feedback(&self) -> &Feedback {
        &self.feedback
    }

    pub fn embeddings(&self) -> &EmbeddingJoin {
        &self.embeddings
    }

    pub fn stats(&self) -> &Stats {
        &self.stats
    }

    /// ROVED's state (VLE labels, filter, adapters).
    pub fn roved(&self) -> &Roved {
        &self.roved
    }

    /// Whether the method needs the task sentence's embedding F_L(l) (see
    /// [`Learner::set_instruction`]) before it runs.
    pub fn needs_instruction(&self) -> bool {
        self.cfg.run.method.needs_frames()
    }

    /// Fixes the frame embeddings' size to the configured backbone's
    /// (`dim`): from then on an embedding of another size is refused,
    /// whoever sends it first. Without this no frame embedding is stored.
    pub fn expect_frame_embeddings(&mut self, dim: usize) -> Result<()> {
        if dim == 0 || dim > crate::roved::MAX_EMBED_DIM || !self.replay.fix_emb_dim(dim) {
            return Err(LearnerError::Instruction(format!("frame embeddings of {dim} values expected, the replay buffer holds {}", self.replay.emb_dim())));
        }
        Ok(())
    }

    /// Takes F_L(l), the task sentence's embedding from a labeller, and
    /// makes the adapters (from `adapt.init_from` when set).
    /// Frame embeddings of another size than the sentence's are refused
    /// from then on (counted as malformed), whoever sends them first.
    pub fn set_instruction(&mut self, text: Vec<f32>, backbone: &str) -> Result<()> {
        let (act_dim, dim) = (self.replay.row_dim() - self.replay.obs_dim(), text.len());
        self.roved.set_instruction(text, backbone, act_dim)?;
        if !self.replay.fix_emb_dim(dim) {
            return Err(LearnerError::Instruction(format!(
                "the task sentence's embedding has {dim} values, the stored frame embeddings {}",
                self.replay.emb_dim()
            )));
        }
        Ok(())
    }

    /// A run's adapter training (Sec. IV-B) redone on the data this learner
    /// holds now (a finished run's last checkpoint: its oracle pairs and replay):
    /// fresh adapters with the `adapt` settings, trained `rounds` times for
    /// `adapt.steps_per_round` steps on all of those oracle pairs at once,
    /// without the oracle's "equal" answers when `without_ties`. It tells
    /// what the adapters' settings do from what a run's data does. Returns
    /// the oracle pairs kept for the preference loss (those whose frames
    /// the replay still holds are trained on) and the last step's losses.
    pub fn refit_adapters(&mut self, adapt: &AdaptConfig, rounds: u64, without_ties: bool) -> Result<(usize, AdaptStats)> {
        let act_dim = self.replay.row_dim() - self.replay.obs_dim();
        let pairs = self.roved.restart_adapters(adapt, act_dim, without_ties)?;
        let mut stats = AdaptStats::default();
        for _ in 0..rounds {
            stats = self.roved.train_adapters(&self.replay, &mut self.rng)?.unwrap_or_default();
        }
        Ok((pairs, stats))
    }

    /// Whether a round's labels are outstanding.
    pub fn awaiting_labels(&self) -> bool {
        self.feedback.pending().is_some()
    }

    /// The outstanding round's request (asked again after a lost reply, or
    /// after a resume from a checkpoint taken while it was outstanding).
    pub fn pending_request(&self) -> Option<&LabelRequest> {
        self.feedback.pending()
    }

    /// The actor may step while its count is below this (flow control).
    /// How far the actor may go. While a round recovered from the label
    /// journal is asked again, not at all: its segments' steps are being
    /// taken again by a new actor, and the oracle must answer it from the
    /// steps it saw before the crash.
    pub fn allowed_env_steps(&self) -> u64 {
        if self.feedback.recovered() {
            return self.received.min(self.cfg.run.total_env_steps);
        }
        (self.processed + self.cfg.actor.max_lead).min(self.cfg.run.total_env_steps)
    }

    /// Stores a batch. The ground-truth reward is stored only for `sac-gt`;
    /// PEBBLE stores the learned reward (0 until the model is trained).
    /// Transitions out of order or of the wrong size are counted and dropped.
    pub fn add_transitions(&mut self, batch: &TransitionBatch) -> Result<()> {
        // Steps made for another learner (an actor that has not seen this
        // one take over yet) are not this learner's steps of those numbers.
        if batch.learner_epoch != self.epochs.current() {
            self.stats.foreign_epoch_steps += batch.transitions.len() as u64;
            return Ok(());
        }
        let mut accepted = Vec::with_capacity(batch.transitions.len());
        let (o, a) = (self.replay.obs_dim(), self.replay.row_dim() - self.replay.obs_dim());
        let fits = |t: &roved_proto::Transition| t.obs.0.len() == o && t.next_obs.0.len() == o && t.action.0.len() == a;
        for t in &batch.transitions {
            // Only the next step, whole, of one of the run's actors moves the
            // stream on: a malformed one must not take the real one's place.
            if t.seq == self.received && fits(t) && self.cfg.actor.known(batch.actor) {
                self.received += 1;
                accepted.push(t);
            } else {
                self.stats.rejected_transitions += 1;
            }
        }
        let rewards: Vec<f32> = match self.cfg.run.method {
            Method::SacGt => accepted.iter().map(|t| t.gt_reward).collect(),
            m if m.learns_reward() && self.reward_trained => {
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
            _ => vec![0.0; accepted.len()],
        };
        for (t, r) in accepted.iter().zip(rewards) {
            if !self.replay.push(batch.actor, t, r) {
                self.stats.rejected_transitions += 1;
            }
        }
        self.embeddings.release(self.received, &mut self.replay);
        Ok(())
    }

    /// Stores a labeller's frame embeddings F_I(o_t) with their transitions
    /// ([`EmbeddingJoin::offer`]).
    pub fn add_embeddings(&mut self, e: &FrameEmbeddings) {
        self.embeddings.offer(e, self.received, &self.epochs, &mut self.replay);
    }

    /// Names this learner process: steps from the next one on are taken
    /// only with `epoch` ([`crate::epochs`]). Called once at start, after
    /// a checkpoint is loaded.
    pub fn begin_epoch(&mut self, epoch: u64) {
        let oldest = self.replay.oldest_seq().unwrap_or(self.received);
        self.epochs.begin(self.received, epoch, oldest);
        self.replay.waive_missing_embeddings();
    }

    /// This learner's epoch (0 until [`Learner::begin_epoch`]).
    pub fn epoch(&self) -> u64 {
        self.epochs.current()
    }

    /// Stored transitions of this learner's epoch still waiting for their
    /// frame embedding. Steps a resumed learner took from its checkpoint
    /// are not waited for: their frames may have been lost with a router
    /// that stopped too, and they are stored whenever they still come.
    pub fn missing_embeddings(&self) -> usize {
        self.replay.awaited_embeddings()
    }

    fn warmup_end(&self) -> u64 {
        self.cfg.actor.num_seed_steps + self.cfg.unsup.steps
    }

    /// The next piece of work; see the module docs for the schedule. While
    /// a round's labels are outstanding the schedule waits (B-Pref), unless
    /// `feedback.train_while_waiting`.
    pub fn poll(&mut self) -> Result<Work> {
        if self.awaiting_labels() && !self.cfg.feedback.train_while_waiting {
            return Ok(Work::Idle);
        }
        if self.processed >= self.cfg.run.total_env_steps {
            return Ok(Work::Finished);
        }
        if self.feedback.exhausted() && self.cfg.oracle.on_exhausted == OnExhausted::Stop {
            tracing::warn!(steps = self.processed, "the oracle is exhausted and oracle.on_exhausted = \"stop\": the run ends here (resume it later)");
            return Ok(Work::Finished);
        }
        if self.processed >= self.received {
            return Ok(Work::Idle);
        }
        let s = self.processed;
        let seed = self.cfg.actor.num_seed_steps;
        let mut updates = 0;
        match self.cfg.run.method {
            Method::SacGt | Method::VleReward => {
                let source = if self.cfg.run.method == Method::SacGt { RewardSource::Stored } else { RewardSource::Vle };
                if s >= seed {
                    updates += self.sac_updates(source)?;
                }
            }
            _ => {
                let warm = self.warmup_end();
                let room = self.prefs.len() < self.cfg.filter.total_prefs;
                if let Some(first) = self.feedback.due(s, warm).filter(|_| room) {
                    if !self.frames_ready() {
                        return Ok(Work::Idle);
                    }
                    if let Some(req) = self.start_round(s, first)? {
                        // Waiting, step s is done once the labels are in;
                        // training on, it is done now.
                        if self.cfg.feedback.train_while_waiting {
                            self.pebble_step(s, warm, seed)?;
                        }
                        return Ok(Work::Query(req));
                    }
                }
                updates += self.pebble_step(s, warm, seed)?;
                return Ok(Work::Stepped { updates });
            }
        }
        self.feedback.step();
        self.processed += 1;
        Ok(Work::Stepped { updates })
    }

    /// Whether a due round may start: always without VLE labels; with them,
    /// once every stored step has its frame embedding (the labellers lag
    /// the actor a little), or after waiting `vle.drain_timeout_s`, when
    /// the round samples among the steps embedded by then (counted in
    /// `frame_wait_timeouts`).
    fn frames_ready(&mut self) -> bool {
        if !self.cfg.run.method.vle_labels() {
            return true;
        }
        let since = *self.frame_wait.get_or_insert_with(Instant::now);
        let complete = self.missing_embeddings() == 0;
        let ready = complete || since.elapsed().as_secs_f64() >= self.cfg.vle.drain_timeout_s;
        if ready {
            self.stats.frame_wait_timeouts += u64::from(!complete);
            self.stats.timing.frame_wait += since.elapsed();
            self.frame_wait = None;
        }
        ready
    }

    /// PEBBLE's update(s) of step `s` (entropy reward during the
    /// unsupervised phase, the learned reward after it) and the step's end.
    fn pebble_step(&mut self, s: u64, warm: u64, seed: u64) -> Result<u64> {
        let updates = if s >= warm {
            self.sac_updates(RewardSource::Stored)?
        } else if s >= seed {
            self.sac_updates(RewardSource::Entropy)?
        } else {
            0
        };
        self.feedback.step();
        self.processed += 1;
        Ok(updates)
    }

    fn sac_updates(&mut self, source: RewardSource) -> Result<u64> {
        if self.replay.len() < 2 {
            return Ok(0);
        }
        for _ in 0..self.cfg.sac.updates_per_step {
            self.one_update(source)?;
        }
        Ok(self.cfg.sac.updates_per_step)
    }

    fn one_update(&mut self, source: RewardSource) -> Result<()> {
        let idx: Vec<usize> = (0..self.cfg.sac.batch_size).map(|_| self.rng.gen_range(0..self.replay.len())).collect();
        let batch = self.replay.batch(&idx);
        let (entropy_reward, vle_reward);
        let reward = match source {
            RewardSource::Stored => &batch.reward,
            RewardSource::Vle => {
                vle_reward = self.vle_rewards(&idx)?;
                &vle_reward
            }
            RewardSource::Entropy => {
                let start = Instant::now();
                let d = self.replay.obs_dim();
                let k = self.cfg.unsup.k.min(self.replay.len() - 1);
                entropy_reward = intrinsic_reward(&batch.obs, self.replay.all_obs(), d, k, &mut self.entropy_stats)?;
                self.stats.timing.entropy += start.elapsed();
                &entropy_reward
            }
        };
        let scale = self.cfg.sac.reward_scale as f32;
        let scaled: Vec<f32>;
        let reward = if scale == 1.0 {
            reward
        } else {
            scaled = reward.iter().map(|r| r * scale).collect();
            &scaled
        };
        self.stats.last_batch_reward = reward.iter().sum::<f32>() / reward.len().max(1) as f32;
        let start = Instant::now();
        self.stats.last_update = self.sac.update(&batch, reward, &mut self.rng)?;
        self.stats.timing.sac += start.elapsed();
        Ok(())
    }

    /// The frozen VLE's reward (Eq. 3) of replay slots `idx`; 0 for a step
    /// whose frame is not embedded yet.
    pub(crate) fn vle_rewards(&self, idx: &[usize]) -> Result<Vec<f32>> {
        let mut out = vec![0.0; idx.len()];
        let (mut rows, mut at) = (Vec::new(), Vec::new());
        for (k, &i) in idx.iter().enumerate() {
            if let Some(e) = self.replay.embedding(i) {
                rows.extend_from_slice(e);
                at.push(k);
            }
        }
        if let Some(r) = self.roved.frame_rewards(&rows)? {
            for (k, r) in at.into_iter().zip(r) {
                out[k] = r;
            }
        }
        Ok(out)
    }

    /// Samples the pairs of the round of step `s` from the newest
    /// `feedback.query_window_episodes` episodes; `None` if there are none
    /// to ask. With ROVED, segments must have their frame embeddings; after
    /// the first round a round has N pairs (within `filter.total_prefs`) and
    /// carries the VLE's evidence on each.
    fn start_round(&mut self, s: u64, first: bool) -> Result<Option<LabelRequest>> {
        let start = Instant::now();
        let method = self.cfg.run.method;
        let vle_round = method.vle_labels() && !first;
        let n = if vle_round {
            self.cfg.feedback.pairs_per_round.min(self.cfg.filter.total_prefs.saturating_sub(self.prefs.len()))
        } else {
            self.feedback.wanted(first)
        };
        let (len, window) = (self.cfg.reward.segment_len as usize, self.cfg.feedback.query_window_episodes);
        let replay = &self.replay;
        let needs_frames = method.vle_labels();
        let keep = |seg: &Segment| !needs_frames || replay.segment_embedded(&seg.at);
        let uniform = first || self.cfg.feedback.sampling == PairSampling::Uniform || method == Method::RovedRandomOracle;
        let draw = pairs::Draw { len, window, keep: &keep };
        let chosen = if uniform {
            pairs::uniform_where(replay, n, &draw, &mut self.rng)
        } else {
            pairs::by_disagreement(replay, &self.reward, n, self.cfg.feedback.candidate_factor, &draw, &mut self.rng)?
        };
        let evidence = if vle_round {
            let pairs: Vec<(SegmentPair, &[f32], &[f32])> = chosen
                .iter()
                .enumerate()
                .map(|(k, (l, r))| (SegmentPair { pair_id: self.feedback.next_pair_id() + k as u64, left: l.at, right: r.at }, &l.rows[..], &r.rows[..]))
                .collect();
            let (e, label_time) = self.roved.evidence(self.feedback.rounds(), &pairs, &self.replay, &self.reward)?;
            self.stats.timing.vle_label += label_time;
            self.stats.vle_pairs_labelled += pairs.len() as u64;
            Some(e)
        } else {
            None
        };
        self.stats.timing.pair_sampling += start.elapsed();
        Ok(self.feedback.open(s, first, chosen, evidence))
    }

    /// Takes the labels of the pending round: stores the labelled pairs,
    /// trains the reward model, relabels the replay buffer, and after the
    /// first round resets the critic. Returns the reward-training stats, or
    /// `None` if the batch was not for the pending request.
    /// The pending round `batch` answers, as the label journal keeps it.
    pub fn journal_round(&self, batch: &LabelBatch) -> Option<crate::feedback::JournaledRound> {
        self.feedback.journaled(batch)
    }

    /// The pending round as the journal keeps it before it is asked.
    pub fn journal_asked(&self) -> Option<crate::feedback::JournaledRound> {
        self.feedback.journaled_asked()
    }

    /// Takes a journaled round again (a resumed learner, for a round
    /// asked after its checkpoint): the round becomes the pending one,
    /// with its segments as they were, and its labels, if it was answered,
    /// are applied. A round asked and never answered stays pending, to be
    /// asked again (what the oracle charged for it then is answered from
    /// its ledger). False for a round the checkpoint already holds.
    pub fn replay_round(&mut self, r: &crate::feedback::JournaledRound) -> Result<bool> {
        if !self.feedback.reopen(r) {
            return Ok(false);
        }
        match &r.batch {
            Some(batch) => Ok(self.apply_labels(batch)?.is_some()),
            None => Ok(true),
        }
    }

    pub fn apply_labels(&mut self, batch: &LabelBatch) -> Result<Option<RewardTrainStats>> {
        let Some(pending) = self.feedback.close(batch) else { return Ok(None) };
        let keep_oracle_pairs = self.cfg.run.method.trains_adapters();
        let mut seen = std::collections::HashSet::new();
        match &pending.request.filter {
            Some(evidence) => self.take_filtered(&pending, evidence, batch)?,
            None => {
                for label in &batch.labels {
                    if let (Some(pref), Some((l, r))) = (label.preference, pending.segments.get(&label.pair_id)) {
                        if seen.insert(label.pair_id) {
                            self.prefs.push(&l.rows, &r.rows, pref.right_mass());
                            if keep_oracle_pairs {
                                self.roved.add_oracle_pair(OraclePair { left: l.at, right: r.at, right_mass: pref.right_mass() });
                            }
                        }
                    }
                }
            }
        }
        let start = Instant::now();
        let stats = self.train_reward()?;
        self.stats.timing.reward_train += start.elapsed();
        self.reward_trained = !self.prefs.is_empty();
        self.stats.reward_history.push(stats);
        if self.cfg.run.method.trains_adapters() {
            let start = Instant::now();
            if let Some(a) = self.roved.train_adapters(&self.replay, &mut self.rng)? {
                tracing::info!(pref_loss = a.pref_loss, invdyn_loss = a.invdyn_loss, steps = a.steps, "adapters trained");
            }
            self.stats.timing.adapt += start.elapsed();
        }
        self.relabel()?;
        if pending.first {
            self.sac.reset_critic()?;
            for _ in 0..self.cfg.sac.reset_updates {
                self.one_update(RewardSource::Stored)?;
            }
        }
        Ok(Some(stats))
    }

    /// The round's reward update (Eq. 2), `reward.steps_per_update` steps;
    /// with VLE labels re-filtering the buffer as it goes
    /// ([`crate::roved::Roved::train_reward`]).
    fn train_reward(&mut self) -> Result<RewardTrainStats> {
        let steps = self.cfg.reward.steps_per_update;
        if self.cfg.run.method.vle_labels() {
            return self.roved.train_reward(&mut self.prefs, &mut self.reward, steps, self.cfg.filter.refilter_every, &mut self.rng);
        }
        let stats = self.reward.train(&self.prefs, steps, &mut self.rng)?;
        self.roved.reward_trained(steps);
        Ok(stats)
    }

    /// Stores a ROVED round's labels: each pair the router labelled from the
    /// VLE (trusted, flipped, or left uncertain) enters the buffer as a VLE
    /// pair with the VLE's own label, each oracle-labelled pair with the
    /// oracle's; a label that contradicts the learner's evidence (a "vle"
    /// label other than the VLE's, a flip that is not one) is counted and
    /// dropped. Then every VLE pair of the buffer is filtered with the
    /// round's thresholds.
    fn take_filtered(&mut self, pending: &crate::feedback::Pending, evidence: &FilterEvidence, batch: &LabelBatch) -> Result<()> {
        let by_id: HashMap<u64, &roved_proto::PairEvidence> = evidence.pairs.iter().map(|e| (e.pair_id, e)).collect();
        let mut seen = std::collections::HashSet::new();
        let mut known = HashMap::new();
        for label in &batch.labels {
            let (Some((l, r)), Some(ev)) = (pending.segments.get(&label.pair_id), by_id.get(&label.pair_id)) else {
                self.roved.counts_mut().rejected_labels += 1;
                continue;
            };
            if !seen.insert(label.pair_id) {
                self.roved.counts_mut().rejected_labels += 1;
                continue;
            }
            let y = ev.vle_label;
            let mass = label.preference.map(|p| p.right_mass());
            let counts = self.roved.counts_mut();
            match (label.source, mass) {
                (LabelSource::Oracle(_), Some(m)) => {
                    counts.oracle += 1;
                    self.prefs.push(&l.rows, &r.rows, m);
                    self.roved.add_oracle_pair(OraclePair { left: l.at, right: r.at, right_mass: m });
                    continue;
                }
                (LabelSource::Vle, Some(m)) if m == y => counts.trusted += 1,
                (LabelSource::VleFlipped, Some(m)) if m == 1.0 - y => counts.flipped += 1,
                // Uncertain and not asked, or the oracle had no answer.
                (LabelSource::Vle, None) | (LabelSource::Oracle(_), None) => counts.uncertain += 1,
                _ => {
                    counts.rejected_labels += 1;
                    continue;
                }
            }
            known.insert(self.prefs.len(), ev.loss);
            self.roved.add_vle_pair(VlePair { pref: self.prefs.len(), left: l.at, right: r.at, label: y });
            self.prefs.push(&l.rows, &r.rows, y);
        }
        self.roved.refilter(&mut self.prefs, &self.reward, &evidence.thresholds, &known)
    }

    /// Gives up on the pending round (no labels came): training goes on and
    /// the next round is due `feedback.every` steps after this one started.
    pub fn abandon_labels(&mut self) -> bool {
        self.feedback.abandon()
    }

    fn relabel(&mut self) -> Result<()> {
        if !self.reward_trained {
            return Ok(());
        }
        let start = Instant::now();
        let reward = &self.reward;
        self.replay.relabel(10_000, |rows, n| reward.predict(rows, n))?;
        self.stats.timing.relabel += start.elapsed();
        Ok(())
    }

    /// The current policy as a weight snapshot (version: SAC updates).
    pub fn policy_snapshot(&self) -> Result<WeightSnapshot> {
        Ok(WeightSnapshot { kind: ModelKind::Policy, version: self.sac.updates(), env_steps: self.processed, tensors: self.sac.actor_snapshot()? })
    }

    /// Every figure the heartbeat reports about the algorithm.
    pub fn figures(&self) -> Vec<(String, f64)> {
        let mut v = vec![
            ("env_steps".to_string(), self.processed as f64),
            ("received".into(), self.received as f64),
            ("updates".into(), self.sac.updates() as f64),
            ("prefs".into(), self.prefs.len() as f64),
        ];
        v.extend(self.feedback.figures());
        if self.cfg.run.method.vle_labels() {
            v.extend(self.roved.figures());
        }
        v.extend(self.stats.figures());
        v.extend(self.embeddings.figures(&self.replay));
        // Frames of the checkpoint's steps that never came (lost with a
        // router stopped with the learner): rounds do not wait for them.
        v.push(("embedding_missing_before_resume".into(), self.replay.waived_embeddings() as f64));
        v
    }

    /// Every network's parameters (and the fused engine's optimizer state):
    /// [`Sac::tensors`] and [`RewardEnsemble::tensors`] in one map.
    pub fn network_tensors(&self) -> Result<HashMap<String, candle_core::Tensor>> {
        let mut all = self.sac.tensors()?;
        all.extend(self.reward.tensors()?);
        if let Some(a) = self.roved.adapters() {
            all.extend(a.tensors()?);
        }
        Ok(all)
    }

    /// Saves actor, critic and reward-model weights into `dir`, one
    /// safetensors file per network with [`roved_nn::Mlp`]'s names
    /// (`actor`, `critic` with `q1.`/`q2.`, `reward-{i}`).
    pub fn save_weights(&self, dir: &std::path::Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| LearnerError::io(dir, e))?;
        let all = self.network_tensors()?;
        let mut files = vec![("actor.".to_string(), "actor.safetensors".to_string()), ("critic.".into(), "critic.safetensors".into())];
        files.extend((0..self.cfg.reward.ensemble).map(|i| (format!("reward.{i}."), format!("reward-{i}.safetensors"))));
        for (prefix, file) in files {
            let part: HashMap<String, candle_core::Tensor> =
                all.iter().filter_map(|(k, t)| k.strip_prefix(prefix.as_str()).map(|name| (name.to_string(), t.clone()))).collect();
            candle_core::safetensors::save(&part, dir.join(file))?;
        }
        if let Some(a) = self.roved.adapters() {
            a.save(dir).map_err(|e| LearnerError::Instruction(e.to_string()))?;
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy)]
enum RewardSource {
    Stored,
    Entropy,
    /// The frozen VLE's reward of each step (`vle-reward`).
    Vle,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::embeddings::EmbeddingCounts;
    use crate::testing::{figure, steps, tiny_config};
    use roved_proto::{Floats, Label, LabelSource, OracleBackend, OracleOutcome, Preference};

    fn cfg(method: Method) -> RunConfig {
        tiny_config(method)
    }

    fn feed(l: &mut Learner, from: u64, to: u64) {
        l.add_transitions(&steps(from, to)).unwrap();
    }

    /// Drives the learner to the end, answering every query "right wins".
    /// Returns (step of each query, pairs asked).
    /// The scripted oracle's answer to `req`: `pref` for every pair.
    fn answer(req: &LabelRequest, pref: Preference, used: u64) -> LabelBatch {
        let labels = req
            .pairs
            .iter()
            .map(|p| Label {
                pair_id: p.pair_id,
                preference: Some(pref),
                source: LabelSource::Oracle(OracleBackend::Scripted),
                outcome: OracleOutcome::Answered(pref),
            })
            .collect();
        LabelBatch { request_id: req.request_id, labels, oracle_used: used, oracle_budget: 30, oracle_exhausted: false }
    }

    fn drive(l: &mut Learner) -> Vec<(u64, usize)> {
        let mut queries = Vec::new();
        let mut used = 0;
        loop {
            match l.poll().unwrap() {
                Work::Finished => return queries,
                Work::Idle => {
                    let r = l.received();
                    assert!(r < 1000, "idle with everything received");
                    feed(l, r, (r + 37).min(l.allowed_env_steps()).min(1000));
                }
                Work::Query(req) => {
                    queries.push((l.processed(), req.pairs.len()));
                    assert!(req.pairs.iter().all(|p| p.left.len == 5 && p.right.len == 5));
                    used += req.pairs.len() as u64;
                    let batch = answer(&req, Preference::Right, used);
                    assert!(l.apply_labels(&batch).unwrap().is_some());
                    assert!(l.apply_labels(&batch).unwrap().is_none(), "a batch applies once");
                }
                Work::Stepped { .. } => {
                    assert!(l.allowed_env_steps() <= l.processed() + 50);
                }
            }
        }
    }

    #[test]
    fn pebble_schedule_initial_round_then_every_n_until_budget() {
        let mut l = Learner::new(&cfg(Method::Pebble), 3, 2).unwrap();
        let q = drive(&mut l);
        // Warm-up ends at 100 + 100; then every 300 steps; 10 + 8 + 8 + 4 = 30.
        assert_eq!(q, vec![(200, 10), (500, 8), (800, 8)], "then the budget (30) allows only 4 more but no round is due before 1000");
        assert_eq!(l.prefs.len(), 26);
        // Updates: none in the seed steps, one per step afterwards, plus
        // the updates right after the critic reset.
        assert_eq!(l.sac.updates(), 900 + 2);
        assert_eq!(l.stats().reward_history().len(), 3);
        // The replay was relabelled with the learned reward, never the 7.0 ground truth.
        assert!(l.replay.rewards().iter().all(|&r| r != 7.0 && r.abs() <= 1.0));
    }

    #[test]
    fn an_exhausted_oracle_ends_the_rounds_and_with_on_exhausted_stop_the_run() {
        for stop in [false, true] {
            let mut c = cfg(Method::Pebble);
            c.oracle.on_exhausted = if stop { OnExhausted::Stop } else { OnExhausted::Continue };
            let mut l = Learner::new(&c, 3, 2).unwrap();
            let req = next_round(&mut l, u64::MAX).expect("the first round");
            l.apply_labels(&LabelBatch { oracle_exhausted: true, ..answer(&req, Preference::Left, 5) }).unwrap();
            let at = l.processed();
            let mut rounds = 0;
            let finished = loop {
                match l.poll().unwrap() {
                    Work::Idle => {
                        let (r, allowed) = (l.received(), l.allowed_env_steps());
                        if r >= c.run.total_env_steps {
                            break false;
                        }
                        feed(&mut l, r, (r + 37).min(allowed));
                    }
                    Work::Query(_) => rounds += 1,
                    Work::Finished => break true,
                    _ => {}
                }
            };
            assert_eq!(rounds, 0, "no round after the oracle said it is exhausted");
            if stop {
                assert!(finished && l.processed() == at, "stop: the run ends where the oracle ran out");
            } else {
                assert!(l.processed() > at, "continue: training goes on");
            }
        }
    }

    #[test]
    fn budget_caps_the_last_round() {
        let mut c = cfg(Method::Pebble);
        c.feedback.every = 200;
        let mut l = Learner::new(&c, 3, 2).unwrap();
        let q = drive(&mut l);
        assert_eq!(q, vec![(200, 10), (400, 8), (600, 8), (800, 4)]);
    }

    #[test]
    fn sac_gt_trains_on_the_ground_truth_and_never_queries() {
        let mut l = Learner::new(&cfg(Method::SacGt), 3, 2).unwrap();
        assert!(drive(&mut l).is_empty());
        assert_eq!(l.sac.updates(), 900);
        assert!(l.replay.rewards().iter().all(|&r| r == 7.0));
    }

    #[test]
    fn sac_trains_on_the_reward_times_its_scale_and_the_buffer_keeps_it_unscaled() {
        for (scale, seen) in [(1.0, 7.0), (0.25, 1.75)] {
            let mut c = cfg(Method::SacGt);
            c.sac.reward_scale = scale;
            let mut l = Learner::new(&c, 3, 2).unwrap();
            drive(&mut l);
            assert_eq!(figure(&l, "sac_batch_reward"), seen);
            assert!(l.replay.rewards().iter().all(|&r| r == 7.0));
        }
    }

    #[test]
    fn embeddings_wait_for_their_transitions_and_are_stored_once() {
        let mut l = Learner::new(&cfg(Method::SacGt), 3, 2).unwrap();
        l.expect_frame_embeddings(2).unwrap();
        let emb = |seqs: Vec<u64>| {
            let data = seqs.iter().flat_map(|&s| [s as f32, 1.0]).collect();
            FrameEmbeddings { job_id: 0, actor: 0, seqs, dim: 2, data: Floats(data), replica: "r".into(), backbone: "b".into(), learner_epoch: 0 }
        };
        feed(&mut l, 0, 10);
        // Steps 8..12: two stored now, two wait for their transitions.
        l.add_embeddings(&emb(vec![8, 9, 10, 11]));
        assert_eq!((l.replay.embedded(), l.missing_embeddings()), (2, 8));
        feed(&mut l, 10, 12);
        assert_eq!((l.replay.embedded(), l.missing_embeddings()), (4, 8));
        let i = l.replay.slot_of(0, 11).unwrap();
        assert_eq!(l.replay.embedding(i), Some(&[11.0, 1.0][..]));
        // Again for 9: counted, not stored over the first.
        l.add_embeddings(&FrameEmbeddings { data: Floats(vec![-1.0, -1.0]), ..emb(vec![9]) });
        assert_eq!(l.replay.embedding(l.replay.slot_of(0, 9).unwrap()), Some(&[9.0, 1.0][..]));
        // Inconsistent sizes are refused whole.
        l.add_embeddings(&FrameEmbeddings { dim: 3, ..emb(vec![0, 1]) });
        assert_eq!(l.embeddings().counts(), EmbeddingCounts { stored: 4, duplicates: 1, unknown: 0, malformed: 1, out_of_range: 0, foreign_epoch: 0 });
        l.add_embeddings(&emb((0..8).collect()));
        assert_eq!(l.missing_embeddings(), 0);
    }

    #[test]
    fn a_resumed_learner_takes_steps_of_its_own_epoch_and_late_embeddings_of_its_checkpoints_steps() {
        let c = cfg(Method::SacGt);
        let mut l = Learner::new(&c, 3, 2).unwrap();
        l.expect_frame_embeddings(2).unwrap();
        l.begin_epoch(100);
        let stamped = |from, to, epoch| TransitionBatch { learner_epoch: epoch, ..steps(from, to) };
        let emb = |seqs: Vec<u64>, epoch| {
            let data = seqs.iter().flat_map(|&s| [s as f32, 1.0]).collect();
            FrameEmbeddings { job_id: 0, actor: 0, seqs, dim: 2, data: Floats(data), replica: "r".into(), backbone: "b".into(), learner_epoch: epoch }
        };
        l.add_transitions(&stamped(0, 20, 100)).unwrap();
        l.add_embeddings(&emb((0..10).collect(), 100));
        let root = std::env::temp_dir().join(format!("roved-epoch-test-{}", std::process::id()));
        l.save_checkpoint(&root.join("latest")).unwrap();
        // The old learner went on to step 30 before it died; its actor's
        // steps 20..30 and their frames are still on their way.
        let mut back = Learner::new(&c, 3, 2).unwrap();
        back.expect_frame_embeddings(2).unwrap();
        back.load_checkpoint(&root.join("latest")).unwrap();
        back.begin_epoch(200);
        assert_eq!((back.epoch(), back.received()), (200, 20));
        back.add_transitions(&stamped(20, 30, 100)).unwrap();
        assert_eq!(back.received(), 20, "the old actor's steps are not the new one's");
        // The checkpoint's steps 10..20 lack frames, which a stopped router
        // may have lost: no round waits for them ...
        assert_eq!(back.missing_embeddings(), 0);
        // ... and they are stored if they still come; the old actor's
        // frames of steps the new learner takes again are not.
        back.add_embeddings(&emb((15..25).collect(), 100));
        assert_eq!(back.replay.embedded(), 15);
        assert_eq!(back.embeddings().counts().foreign_epoch, 5);
        back.add_transitions(&stamped(20, 30, 200)).unwrap();
        assert_eq!((back.received(), back.missing_embeddings()), (30, 10));
        back.add_embeddings(&emb((20..30).collect(), 200));
        assert_eq!((back.replay.embedded(), back.missing_embeddings()), (25, 0));
        let i = back.replay.slot_of(0, 22).unwrap();
        assert_eq!(back.replay.embedding(i), Some(&[22.0, 1.0][..]));
        assert_eq!(figure(&back, "foreign_epoch_steps"), 10.0);
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn a_malformed_or_foreign_next_step_does_not_take_the_real_ones_place() {
        let mut l = Learner::new(&cfg(Method::SacGt), 3, 2).unwrap();
        feed(&mut l, 0, 10);
        let mut bad = steps(10, 11);
        bad.transitions[0].obs = Floats(vec![0.0; 7]);
        l.add_transitions(&bad).unwrap();
        let foreign = TransitionBatch { actor: 5, ..steps(10, 11) };
        l.add_transitions(&foreign).unwrap();
        assert_eq!(l.received(), 10, "neither moved the stream on");
        feed(&mut l, 10, 12);
        assert_eq!(l.received(), 12);
        assert_eq!(l.stats.rejected_transitions, 2);
    }

    #[test]
    fn hostile_embeddings_cannot_grow_the_waiting_room() {
        let mut l = Learner::new(&cfg(Method::SacGt), 3, 2).unwrap();
        l.expect_frame_embeddings(2).unwrap();
        feed(&mut l, 0, 10);
        let emb = |actor: u32, seqs: Vec<u64>| {
            let data = seqs.iter().flat_map(|&s| [s as f32, 1.0]).collect();
            FrameEmbeddings { job_id: 0, actor, seqs, dim: 2, data: Floats(data), replica: "r".into(), backbone: "b".into(), learner_epoch: 0 }
        };
        // The far future, an actor not in the run, and a huge size.
        l.add_embeddings(&emb(0, vec![u64::MAX, 1_000_000]));
        l.add_embeddings(&emb(7, vec![10, 11]));
        l.add_embeddings(&FrameEmbeddings { dim: 100_000, data: Floats(vec![0.0; 100_000]), ..emb(0, vec![12]) });
        let c = l.embeddings().counts();
        assert_eq!((c.out_of_range, c.malformed, l.embeddings().waiting()), (4, 1, 0));
        assert_eq!(l.replay.emb_dim(), 2, "the size stays the configured one");
        // Within reach of the actor's lead they wait, as before.
        l.add_embeddings(&emb(0, vec![10, 11]));
        assert_eq!(l.embeddings().waiting(), 2);
    }

    #[test]
    fn without_an_expected_size_no_frame_embedding_is_stored() {
        let mut l = Learner::new(&cfg(Method::SacGt), 3, 2).unwrap();
        feed(&mut l, 0, 10);
        let e = FrameEmbeddings {
            job_id: 0,
            actor: 0,
            seqs: vec![1],
            dim: 100_000,
            data: Floats(vec![0.0; 100_000]),
            replica: "r".into(),
            backbone: "b".into(),
            learner_epoch: 0,
        };
        l.add_embeddings(&e);
        assert_eq!((l.replay.emb_dim(), l.replay.embedded(), l.embeddings().counts().malformed), (0, 0, 1));
        assert!(l.expect_frame_embeddings(100_000).is_err(), "beyond any backbone's size");
    }

    /// Runs `l` until `until` steps are processed, answering every round
    /// (all Left) and handing each answered round to `journal` first.
    fn run_until(l: &mut Learner, until: u64, used: &mut u64, journal: &mut Vec<crate::feedback::JournaledRound>) {
        while let Some(req) = next_round(l, until) {
            journal.push(l.journal_asked().expect("a round is pending"));
            *used += req.pairs.len() as u64;
            let batch = answer(&req, Preference::Left, *used);
            journal.push(l.journal_round(&batch).expect("it answers the pending round"));
            l.apply_labels(&batch).unwrap();
        }
    }

    /// Feeds `l` steps as it allows them until it asks for a round (that
    /// round), or has processed `until` steps (`None`).
    fn next_round(l: &mut Learner, until: u64) -> Option<LabelRequest> {
        while l.processed() < until {
            match l.poll().unwrap() {
                Work::Idle => {
                    let (r, allowed) = (l.received(), l.allowed_env_steps());
                    feed(l, r, (r + 37).min(allowed));
                }
                Work::Query(req) => return Some(req),
                _ => {}
            }
        }
        None
    }

    #[test]
    fn a_resumed_learner_takes_the_journaled_labels_after_its_checkpoint_and_buys_none_again() {
        let c = cfg(Method::Pebble);
        let mut l = Learner::new(&c, 3, 2).unwrap();
        let (mut used, mut journal) = (0, Vec::new());
        // The first round (step 200) is in the checkpoint ...
        run_until(&mut l, 300, &mut used, &mut journal);
        let root = std::env::temp_dir().join(format!("roved-journal-test-{}", std::process::id()));
        l.save_checkpoint(&root.join("latest")).unwrap();
        let in_checkpoint = journal.len();
        // ... the round at 500 only in the journal, through its file.
        run_until(&mut l, 650, &mut used, &mut journal);
        assert_eq!((in_checkpoint, journal.len()), (2, 4), "each round asked, then answered");
        let path = root.join("labels.journal");
        {
            let (mut j, old) = crate::journal::Journal::open(&path).unwrap();
            assert!(old.is_empty());
            for r in &journal {
                j.append(r).unwrap();
            }
        }
        let (_, rounds) = crate::journal::Journal::open(&path).unwrap();
        assert_eq!(rounds, journal);

        let mut back = Learner::new(&c, 3, 2).unwrap();
        back.load_checkpoint(&root.join("latest")).unwrap();
        assert_eq!(back.prefs.len(), 10, "the checkpoint's: the first round");
        let taken: Vec<bool> = rounds.iter().map(|r| back.replay_round(r).unwrap()).collect();
        assert_eq!(taken, vec![false, false, true, true], "the round the checkpoint holds is not taken twice");
        assert_eq!((back.prefs.len(), back.feedback().oracle_used()), (l.prefs.len(), l.feedback().oracle_used()), "no paid label lost");
        // Going on, the resumed learner asks only for rounds it never had.
        let mut more = Vec::new();
        run_until(&mut back, 1000, &mut used, &mut more);
        assert!(more.iter().all(|r| r.request_id() > journal[3].request_id()), "no round asked again");
        assert!(back.feedback().oracle_used() <= 30);
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn a_round_asked_but_unanswered_at_a_crash_is_asked_again_first_with_the_same_pairs_and_the_actor_held() {
        let c = cfg(Method::Pebble);
        let mut l = Learner::new(&c, 3, 2).unwrap();
        let (mut used, mut journal) = (0, Vec::new());
        run_until(&mut l, 300, &mut used, &mut journal);
        let root = std::env::temp_dir().join(format!("roved-journal-asked-{}", std::process::id()));
        l.save_checkpoint(&root.join("latest")).unwrap();
        journal.clear();
        // The next round is asked (and journaled), then the learner dies.
        let asked = next_round(&mut l, u64::MAX).expect("another round");
        journal.push(l.journal_asked().unwrap());

        let mut back = Learner::new(&c, 3, 2).unwrap();
        back.load_checkpoint(&root.join("latest")).unwrap();
        let before = back.prefs.len();
        assert_eq!(journal.iter().map(|r| back.replay_round(r).unwrap()).collect::<Vec<_>>(), vec![true]);
        assert_eq!(back.pending_request(), Some(&asked), "the same request, pairs and ids");
        assert_eq!(back.allowed_env_steps(), back.received(), "the new actor waits for the answer");
        let batch = answer(&asked, Preference::Left, used + asked.pairs.len() as u64);
        assert!(back.apply_labels(&batch).unwrap().is_some());
        assert_eq!(back.prefs.len(), before + asked.pairs.len(), "every pair of the lost answer is kept");
        assert!(back.allowed_env_steps() > back.received(), "then the actor goes on");
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn a_journal_record_cut_short_by_a_crash_is_dropped_and_the_rest_kept() {
        let c = cfg(Method::Pebble);
        let mut l = Learner::new(&c, 3, 2).unwrap();
        let (mut used, mut journal) = (0, Vec::new());
        run_until(&mut l, 650, &mut used, &mut journal);
        let path = std::env::temp_dir().join(format!("roved-journal-torn-{}", std::process::id())).join("labels.journal");
        let _ = std::fs::remove_file(&path);
        {
            let (mut j, _) = crate::journal::Journal::open(&path).unwrap();
            j.append(&journal[0]).unwrap();
            j.append(&journal[1]).unwrap();
        }
        let whole = std::fs::metadata(&path).unwrap().len();
        let f = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
        f.set_len(whole - 7).unwrap();
        let (mut j, rounds) = crate::journal::Journal::open(&path).unwrap();
        assert_eq!(rounds, vec![journal[0].clone()]);
        j.append(&journal[1]).unwrap();
        assert_eq!(crate::journal::Journal::open(&path).unwrap().1, journal[..2].to_vec(), "a new record follows the last whole one");
        j.clear().unwrap();
        assert!(crate::journal::Journal::open(&path).unwrap().1.is_empty());
        std::fs::remove_dir_all(path.parent().unwrap()).unwrap();
    }

    #[test]
    fn a_checkpoint_restores_the_run_where_it_stopped() {
        let c = cfg(Method::Pebble);
        let mut l = Learner::new(&c, 3, 2).unwrap();
        // Run to step 600 (past the first round at 200 and one at 500).
        run_until(&mut l, 600, &mut 0, &mut Vec::new());
        let root = std::env::temp_dir().join(format!("roved-ckpt-test-{}", std::process::id()));
        let dir = root.join("latest");
        l.save_checkpoint(&dir).unwrap();
        let mut back = Learner::new(&c, 3, 2).unwrap();
        back.load_checkpoint(&dir).unwrap();
        assert_eq!((back.processed(), back.received(), back.sac.updates(), back.feedback().oracle_used()), (l.processed(), l.received(), l.sac.updates(), 18));
        assert_eq!(back.prefs.len(), 18);
        assert_eq!(back.replay.rewards(), l.replay.rewards());
        assert_eq!(back.next_episode(), l.received().div_ceil(50));
        let (ta, tb) = (l.network_tensors().unwrap(), back.network_tensors().unwrap());
        assert_eq!(ta.len(), tb.len());
        for (k, t) in &ta {
            let v = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_dtype(candle_core::DType::F64).unwrap().to_vec1::<f64>().unwrap();
            assert_eq!(v(t), v(&tb[k]), "{k} (networks and optimizer state)");
        }
        assert_eq!(back.reward.predict(&[0.1, 0.2, 0.3, 0.5, 0.5], 1).unwrap(), l.reward.predict(&[0.1, 0.2, 0.3, 0.5, 0.5], 1).unwrap());
        // The resumed learner goes on with the schedule: the next round is at 800.
        let q = drive(&mut back);
        assert_eq!(q.iter().map(|x| x.0).collect::<Vec<_>>(), vec![800]);
        assert!(Learner::new(&c, 3, 2).unwrap().load_checkpoint(&dir.join("nope")).unwrap_err().to_string().contains("state.json"));
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn out_of_order_transitions_are_rejected() {
        let mut l = Learner::new(&cfg(Method::Pebble), 3, 2).unwrap();
        feed(&mut l, 0, 10);
        feed(&mut l, 20, 30);
        feed(&mut l, 10, 12);
        assert_eq!((l.received(), l.stats().rejected_transitions()), (12, 10));
    }
}
