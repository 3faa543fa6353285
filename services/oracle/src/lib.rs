//! The oracle gateway's library: the scripted teacher ([`teacher`]), the
//! ground-truth reward store it reads segment returns from ([`store`]) and
//! the durable budget ledger ([`ledger`]). [`Gateway`] puts them together.

pub mod ledger;
pub mod store;
pub mod teacher;

use ledger::{Ledger, LedgerKey};
use roved_proto::{
    GtLogReply, GtLogRequest, OracleAnswer, OracleBackend, OracleOutcome, OracleReply, OracleRequest, TransitionBatch, TruthReply, TruthRequest,
    MAX_GT_LOG_STEPS,
};
use std::collections::HashSet;
use store::{GtStore, Refusal};
use teacher::{ScriptedTeacher, TeacherLabel};

/// Answers oracle requests within the budget, recording every query.
pub struct Gateway {
    teacher: ScriptedTeacher,
    ledger: Ledger,
    store: GtStore,
    budget: u64,
    segment_len: u32,
    segment_scale: f64,
    /// Pairs answered `Unavailable` since start, and steps fetched from
    /// actors' logs (heartbeat figures).
    unavailable: u64,
    fetched_steps: u64,
}

/// A request's answer: the reply, the outcomes of the queries newly made
/// or refused (for the metrics), and the pairs dropped from the reply
/// with the reason (a metric label).
#[derive(Debug)]
pub struct Answered {
    pub reply: OracleReply,
    pub fresh: Vec<OracleOutcome>,
    pub dropped: Vec<(u64, &'static str)>,
}

impl Gateway {
    /// `segment_len` is the run's segment length (a pair of other lengths
    /// is not asked); `segment_scale` is segment length / episode length,
    /// used to turn the mean episode return into the teacher's margin
    /// (B-Pref).
    pub fn new(teacher: ScriptedTeacher, ledger: Ledger, store: GtStore, budget: u64, segment_len: u32, segment_scale: f64) -> Self {
        Gateway { teacher, ledger, store, budget, segment_len, segment_scale, unavailable: 0, fetched_steps: 0 }
    }

    pub fn used(&self) -> u64 {
        self.ledger.used()
    }

    pub fn budget(&self) -> u64 {
        self.budget
    }

    /// Stores a transition batch's ground truth, or refuses all of it.
    pub fn observe(&mut self, batch: &TransitionBatch) -> Result<(), Refusal> {
        self.store.observe(batch)
    }

    /// What to fetch from the actors' logs before `req` can be answered:
    /// the unknown steps of the segments of its pairs not yet in the
    /// ledger, merged per actor, in requests of at most
    /// [`MAX_GT_LOG_STEPS`] steps, and at most [`MAX_GT_FETCHES`] of them.
    pub fn missing(&self, req: &OracleRequest) -> Vec<(u32, GtLogRequest)> {
        let mut ranges: Vec<(u32, u64, u64)> = Vec::new();
        for pair in req.pairs.iter().filter(|p| p.left.len == self.segment_len && p.right.len == self.segment_len) {
            if self.ledger.recorded(&LedgerKey::of(pair), None).is_some() {
                continue;
            }
            for s in [&pair.left, &pair.right] {
                if let Some((from, len)) = self.store.missing(s) {
                    ranges.push((s.actor, from, from + u64::from(len)));
                }
            }
        }
        ranges.sort_unstable();
        let mut merged: Vec<(u32, u64, u64)> = Vec::new();
        for (actor, from, to) in ranges {
            match merged.last_mut() {
                Some(last) if last.0 == actor && from <= last.2 && to - last.1 <= u64::from(MAX_GT_LOG_STEPS) => last.2 = last.2.max(to),
                _ => merged.push((actor, from, to)),
            }
        }
        merged.into_iter().take(MAX_GT_FETCHES).map(|(actor, from, to)| (actor, GtLogRequest { from_seq: from, len: (to - from) as u32 })).collect()
    }

    /// Takes an actor's log reply to `asked` (see [`GtStore::fill`]).
    pub fn fill(&mut self, actor: u32, asked: &GtLogRequest, reply: &GtLogReply) -> Result<usize, Refusal> {
        let n = self.store.fill(actor, asked, reply)?;
        self.fetched_steps += n as u64;
        Ok(n)
    }

    /// The heartbeat's figures.
    pub fn figures(&self) -> Vec<(String, f64)> {
        vec![
            ("oracle_used".into(), self.used() as f64),
            ("oracle_budget".into(), self.budget as f64),
            ("unavailable".into(), self.unavailable as f64),
            ("gt_fetched_steps".into(), self.fetched_steps as f64),
        ]
    }

    /// Answers each pair once: a comparison already in the ledger gets its
    /// recorded answer (free); a new one is asked only while `used <
    /// budget`, and is written to the ledger (and synced) before the reply
    /// leaves. A pair whose id or segments appeared earlier in the same
    /// request, or whose segments are not of the run's length, is dropped
    /// from the reply, never charged.
    pub fn answer(&mut self, req: &OracleRequest) -> std::io::Result<Answered> {
        let margin = self.store.mean_episode_return() * self.segment_scale;
        let mut answers = Vec::with_capacity(req.pairs.len());
        let (mut fresh, mut records, mut dropped) = (Vec::new(), Vec::new(), Vec::new());
        let (mut ids, mut comparisons) = (HashSet::new(), HashSet::new());
        for pair in &req.pairs {
            if pair.left.len != self.segment_len || pair.right.len != self.segment_len {
                dropped.push((pair.pair_id, "segment_length"));
                continue;
            }
            let sides = if (pair.left.actor, pair.left.start_seq) <= (pair.right.actor, pair.right.start_seq) {
                (pair.left, pair.right)
            } else {
                (pair.right, pair.left)
            };
            if !ids.insert(pair.pair_id) || !comparisons.insert(sides) {
                dropped.push((pair.pair_id, "duplicate_pair"));
                continue;
            }
            let key = LedgerKey::of(pair);
            let (left, right) = (self.store.segment(&pair.left), self.store.segment(&pair.right));
            let returns = left.as_ref().zip(right.as_ref()).map(|(l, r)| [l.iter().sum::<f32>(), r.iter().sum::<f32>()]);
            if let Some(outcome) = self.ledger.recorded(&key, returns) {
                answers.push(OracleAnswer { pair_id: pair.pair_id, outcome });
                continue;
            }
            let outcome = match (left, right) {
                _ if self.ledger.used() + records.len() as u64 >= self.budget => OracleOutcome::RefusedOverBudget,
                (Some(l), Some(r)) => match self.teacher.label(pair.pair_id, &l, &r, margin) {
                    TeacherLabel::Skip => OracleOutcome::Skipped,
                    TeacherLabel::Prefer(p) => OracleOutcome::Answered(p),
                },
                _ => OracleOutcome::Unavailable,
            };
            if matches!(outcome, OracleOutcome::Answered(_) | OracleOutcome::Skipped) {
                records.push((key, outcome, returns));
            }
            self.unavailable += u64::from(outcome == OracleOutcome::Unavailable);
            fresh.push(outcome);
            answers.push(OracleAnswer { pair_id: pair.pair_id, outcome });
        }
        self.ledger.append(req.request_id, &records)?;
        let reply = OracleReply { request_id: req.request_id, backend: OracleBackend::Scripted, answers, used: self.used(), budget: self.budget };
        Ok(Answered { reply, fresh, dropped })
    }
}

impl Gateway {
    /// The true segment returns of each pair (diagnostics for the decision
    /// log): never charged, never in the ledger; at most
    /// [`MAX_TRUTH_PAIRS`] pairs are answered.
    pub fn truth(&self, req: &TruthRequest) -> TruthReply {
        let ret = |s| self.store.segment(s).map(|r| r.iter().sum::<f32>());
        TruthReply { returns: req.pairs.iter().take(MAX_TRUTH_PAIRS).map(|p| Some([ret(&p.left)?, ret(&p.right)?])).collect() }
    }
}

/// The most actor-log fetches one oracle request may cause.
pub const MAX_GT_FETCHES: usize = 64;

/// The most pairs one truth request is answered for.
pub const MAX_TRUTH_PAIRS: usize = 4096;

/// The metric label of an outcome.
pub fn outcome_label(o: OracleOutcome) -> &'static str {
    match o {
        OracleOutcome::Answered(roved_proto::Preference::Equal) => "equal",
        OracleOutcome::Answered(_) => "answered",
        OracleOutcome::Skipped => "skipped",
        OracleOutcome::RefusedOverBudget => "refused_over_budget",
        OracleOutcome::Unavailable => "unavailable",
        OracleOutcome::NotAsked => "not_asked",
    }
}

#[cfg(test)]
mod tests;
