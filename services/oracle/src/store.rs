//! Ground-truth rewards the gateway saw on the transition stream, by actor
//! and step, and the recent episode returns (the teacher's margin).
//!
//! A batch is checked against what the run allows before it touches the
//! store: its actor must be one of the run's ids and every step below the
//! run's length (the horizon), so a hostile or broken sender cannot make
//! the store allocate beyond `actors x horizon` rewards or open more than
//! one file per actor.
//!
//! With a directory, each step seen is appended to `gt-steps-<actor>.bin`
//! as a 12-byte record (little-endian u64 step, f32 reward) and read back on
//! start, so a restarted gateway (or a resumed run) still labels the old
//! segments, and a step it never saw stays unknown: a query on it is
//! answered `Unavailable`, never from a zero. Steps sent while the gateway
//! was down are fetched from the actor's own log ([`GtStore::missing`],
//! [`GtStore::fill`]) before a query on them is answered.

use roved_proto::{GtLogReply, GtLogRequest, SegmentRef, TransitionBatch};
use std::collections::{HashMap, VecDeque};
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Bytes of one persisted step.
const RECORD: usize = 12;

/// What the run allows a transition batch to name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StoreLimits {
    /// Actor ids are `0..actors`.
    pub actors: u32,
    /// Steps are `0..horizon` (the run's length in env steps).
    pub horizon: u64,
}

/// Why a batch was refused (the metric's reason label).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    UnknownActor,
    SeqBeyondHorizon,
    /// An actor's log reply for other steps than were asked.
    ReplyMismatch,
    NonFiniteReward,
    /// Made for an older learner than a batch of the same actor seen
    /// before (an actor stepping on after a new learner took over): its
    /// steps would overwrite the new actor's of the same numbers.
    StaleEpoch,
    /// Names a learner that cannot have started yet
    /// ([`roved_proto::epoch_from_the_future`]).
    EpochFromTheFuture,
}

impl Refusal {
    pub fn reason(self) -> &'static str {
        match self {
            Refusal::UnknownActor => "unknown_actor",
            Refusal::SeqBeyondHorizon => "seq_beyond_horizon",
            Refusal::ReplyMismatch => "reply_mismatch",
            Refusal::NonFiniteReward => "non_finite_reward",
            Refusal::StaleEpoch => "stale_epoch",
            Refusal::EpochFromTheFuture => "epoch_from_the_future",
        }
    }
}

#[derive(Default)]
struct ActorLog {
    /// Reward of step `seq`; NaN where the step never arrived.
    rewards: Vec<f32>,
    episode_return: f64,
    file: Option<File>,
    /// The newest learner epoch of the actor's batches.
    epoch: u64,
}

impl ActorLog {
    /// Appends encoded records to the actor's file, if it has one; a write
    /// that fails is logged (those steps are then unknown after a restart).
    fn persist(&mut self, bytes: &[u8]) {
        if let Some(f) = &mut self.file {
            if let Err(e) = f.write_all(bytes) {
                tracing::warn!(error = %e, "cannot persist ground-truth rewards");
            }
        }
    }
}

/// One persisted step: little-endian u64 step, f32 reward.
fn push_record(bytes: &mut Vec<u8>, seq: u64, reward: f32) {
    bytes.extend_from_slice(&seq.to_le_bytes());
    bytes.extend_from_slice(&reward.to_le_bytes());
}

pub struct GtStore {
    limits: StoreLimits,
    actors: HashMap<u32, ActorLog>,
    /// Returns of the last 10 finished episodes (B-Pref's window).
    recent_returns: VecDeque<f64>,
    dir: Option<PathBuf>,
}

impl GtStore {
    /// An empty store kept in memory only.
    pub fn new(limits: StoreLimits) -> Self {
        GtStore { limits, actors: HashMap::new(), recent_returns: VecDeque::new(), dir: None }
    }

    /// A store persisted in `dir` (created if needed), with what it holds.
    /// Records outside `limits` (a file of another run's size) are skipped.
    pub fn open(dir: &Path, limits: StoreLimits) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let mut store = GtStore { dir: Some(dir.to_path_buf()), ..GtStore::new(limits) };
        for entry in std::fs::read_dir(dir)? {
            let path = entry?.path();
            let Some(actor) = path
                .file_name()
                .and_then(|n| n.to_str())
                .and_then(|n| n.strip_prefix("gt-steps-"))
                .and_then(|n| n.strip_suffix(".bin"))
                .and_then(|n| n.parse::<u32>().ok())
                .filter(|&a| a < limits.actors)
            else {
                continue;
            };
            let bytes = std::fs::read(&path)?;
            let mut log = ActorLog::default();
            // A record cut short by a crash mid-write is the one step lost.
            for r in bytes.chunks_exact(RECORD) {
                let seq = u64::from_le_bytes(r[..8].try_into().expect("8 bytes"));
                let reward = f32::from_le_bytes(r[8..].try_into().expect("4 bytes"));
                if seq < limits.horizon {
                    set(&mut log.rewards, seq as usize, reward);
                }
            }
            log.file = Some(std::fs::OpenOptions::new().append(true).open(&path)?);
            store.actors.insert(actor, log);
        }
        Ok(store)
    }

    /// Checks a batch against the limits; nothing is stored unless every
    /// transition passes.
    pub fn check(&self, batch: &TransitionBatch) -> Result<(), Refusal> {
        if batch.actor >= self.limits.actors {
            return Err(Refusal::UnknownActor);
        }
        if batch.transitions.iter().any(|t| t.seq >= self.limits.horizon) {
            return Err(Refusal::SeqBeyondHorizon);
        }
        if roved_proto::epoch_from_the_future(batch.learner_epoch) {
            return Err(Refusal::EpochFromTheFuture);
        }
        if self.actors.get(&batch.actor).is_some_and(|log| batch.learner_epoch < log.epoch) {
            return Err(Refusal::StaleEpoch);
        }
        Ok(())
    }

    fn log(&mut self, actor: u32) -> &mut ActorLog {
        let dir = self.dir.clone();
        self.actors.entry(actor).or_insert_with(|| ActorLog {
            file: dir.and_then(|d| std::fs::OpenOptions::new().create(true).append(true).open(d.join(format!("gt-steps-{actor}.bin"))).ok()),
            ..Default::default()
        })
    }

    /// Stores a batch's ground-truth rewards, or refuses the whole batch.
    pub fn observe(&mut self, batch: &TransitionBatch) -> Result<(), Refusal> {
        self.check(batch)?;
        let mut finished = Vec::new();
        let log = self.log(batch.actor);
        log.epoch = batch.learner_epoch;
        let mut bytes = Vec::with_capacity(batch.transitions.len() * RECORD);
        for t in &batch.transitions {
            set(&mut log.rewards, t.seq as usize, t.gt_reward);
            push_record(&mut bytes, t.seq, t.gt_reward);
            log.episode_return += t.gt_reward as f64;
            if t.truncated || t.terminated {
                finished.push(log.episode_return);
                log.episode_return = 0.0;
            }
        }
        log.persist(&bytes);
        for r in finished {
            self.recent_returns.push_back(r);
            if self.recent_returns.len() > 10 {
                self.recent_returns.pop_front();
            }
        }
        Ok(())
    }

    /// The steps of `s` this store does not know, as one range (from the
    /// first unknown step to the last), if there are any; `None` also for a
    /// segment outside the limits.
    pub fn missing(&self, s: &SegmentRef) -> Option<(u64, u32)> {
        let end = s.start_seq.checked_add(u64::from(s.len))?;
        if s.actor >= self.limits.actors || end > self.limits.horizon {
            return None;
        }
        let known = |seq: u64| self.actors.get(&s.actor).and_then(|l| l.rewards.get(seq as usize)).is_some_and(|r| !r.is_nan());
        let first = (s.start_seq..end).find(|&q| !known(q))?;
        let last = (first..end).rev().find(|&q| !known(q))?;
        Some((first, (last - first + 1) as u32))
    }

    /// Takes the steps of an actor's log reply to `asked` that this store
    /// does not know (persisted like observed steps); known steps are kept.
    /// Refused whole if it answers other steps than were asked or holds a
    /// non-finite reward. Returns how many steps it filled.
    pub fn fill(&mut self, actor: u32, asked: &GtLogRequest, reply: &GtLogReply) -> Result<usize, Refusal> {
        if actor >= self.limits.actors {
            return Err(Refusal::UnknownActor);
        }
        if reply.actor != actor || reply.from_seq != asked.from_seq || reply.rewards.len() > asked.len as usize {
            return Err(Refusal::ReplyMismatch);
        }
        if asked.from_seq.saturating_add(u64::from(asked.len)) > self.limits.horizon {
            return Err(Refusal::SeqBeyondHorizon);
        }
        if reply.rewards.iter().flatten().any(|r| !r.is_finite()) {
            return Err(Refusal::NonFiniteReward);
        }
        let log = self.log(actor);
        let mut bytes = Vec::new();
        for (seq, r) in (reply.from_seq..).zip(&reply.rewards) {
            let Some(r) = *r else { continue };
            if log.rewards.get(seq as usize).is_some_and(|x| !x.is_nan()) {
                continue;
            }
            set(&mut log.rewards, seq as usize, r);
            push_record(&mut bytes, seq, r);
        }
        log.persist(&bytes);
        Ok(bytes.len() / RECORD)
    }

    /// The per-step rewards of a segment, if every step is known.
    pub fn segment(&self, s: &SegmentRef) -> Option<Vec<f32>> {
        let log = self.actors.get(&s.actor)?;
        let a = usize::try_from(s.start_seq).ok()?;
        let b = a.checked_add(s.len as usize)?;
        let r = log.rewards.get(a..b)?;
        (!r.iter().any(|x| x.is_nan())).then(|| r.to_vec())
    }

    /// Mean of the recent episode returns (0 before any episode ended).
    pub fn mean_episode_return(&self) -> f64 {
        if self.recent_returns.is_empty() {
            0.0
        } else {
            self.recent_returns.iter().sum::<f64>() / self.recent_returns.len() as f64
        }
    }
}

/// `rewards[i] = r`, growing the log with unknown (NaN) steps; `i` is
/// below the horizon, which bounds the growth.
fn set(rewards: &mut Vec<f32>, i: usize, r: f32) {
    if rewards.len() <= i {
        rewards.resize(i + 1, f32::NAN);
    }
    rewards[i] = r;
}
