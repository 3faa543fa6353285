//! The oracle gateway's library: the oracles it can ask ([`backend`]; the
//! scripted teacher is [`teacher`], Gemini [`gemini`], a person on the
//! labelling page [`human`]), the limits in
//! front of them ([`limiter`]), the ground-truth reward store it reads
//! segment returns from ([`store`]), the simulator states an image oracle's
//! frames are rendered from ([`frames`], [`render`]), the answer cache
//! ([`cache`]) and the durable budget ledger ([`ledger`]). [`Gateway`] puts
//! them together: [`Gateway::plan`] decides under its lock what to ask, the
//! backend judges without it, [`Gateway::record`] charges each answer
//! as it comes, [`Gateway::commit`] builds the reply.

pub mod backend;
pub mod cache;
pub mod frames;
pub mod gemini;
pub mod human;
pub mod ledger;
pub mod limiter;
pub mod render;
pub mod store;
pub mod teacher;

use backend::Backend;
use frames::{FrameStore, StateRefusal};
use ledger::{Ledger, LedgerKey};
use roved_proto::StateBatch;
use roved_proto::{
    GtLogReply, GtLogRequest, OracleAnswer, OracleOutcome, OracleReply, OracleRequest, TransitionBatch, TruthReply, TruthRequest, MAX_GT_LOG_STEPS,
};
use roved_runtime::metrics::Export;
use roved_sim::SimSnapshot;
use std::collections::HashSet;
use std::sync::Arc;
use store::{GtStore, Refusal};
use teacher::ScriptedTeacher;

/// Answers oracle requests within the budget, recording every query.
/// The gateway's heartbeat figures on `/metrics` (its queries, budget and
/// latency are counted as they happen).
pub const EXPORTS: &[Export] = &[
    Export::counter("unavailable", "oracle_unavailable_pairs_total", "Pairs not asked because a segment's ground truth is unknown (free)"),
    Export::gauge("exhausted", "oracle_exhausted", "1 once the oracle can answer nothing more (a per-day quota spent)"),
    Export::gauge("frames_held", "oracle_frames_held", "Simulator states held for rendering the oracle's frames"),
];

/// Answers oracle requests within the budget, recording every query.
pub struct Gateway {
    backend: Arc<Backend>,
    ledger: Ledger,
    store: GtStore,
    /// The states an image oracle's frames come from (none for the
    /// scripted teacher), and how many frames it sees per segment.
    frames: Option<FrameStore>,
    frames_per_segment: usize,
    budget: u64,
    segment_len: u32,
    segment_scale: f64,
    /// Comparisons being judged (planned, not yet committed): asked by a
    /// repeated request meanwhile, they are unavailable, never judged or
    /// charged twice; and they count against the budget.
    in_flight: HashSet<LedgerKey>,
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

/// One comparison the gateway has decided to pay for: the pair, its
/// segments' per-step rewards and true returns, the teacher's margin.
#[derive(Debug, Clone)]
pub struct Ask {
    pub pair_id: u64,
    pub key: LedgerKey,
    pub left: Vec<f32>,
    pub right: Vec<f32>,
    pub returns: [f32; 2],
    pub margin: f64,
    /// The frames that show each segment (image oracles only).
    pub frames: Option<[Vec<SimSnapshot>; 2]>,
    /// Where its answer goes in the reply.
    index: usize,
}

/// An outcome as [`Gateway::record`] left it: charged in the ledger if it
/// is an answer or a skip. Only `record` makes one, so a reply cannot carry
/// an answer that was not charged.
#[derive(Debug, Clone, Copy)]
pub struct Recorded(OracleOutcome);

/// A request as far as the gateway decides it without the oracle: the
/// reply's answers in request order (those of [`Plan::asks`] still to
/// come), the comparisons to ask (within the budget), the pairs dropped.
#[derive(Debug)]
pub struct Plan {
    request_id: u64,
    answers: Vec<OracleAnswer>,
    pub asks: Vec<Ask>,
    fresh: Vec<OracleOutcome>,
    dropped: Vec<(u64, &'static str)>,
}

impl Gateway {
    /// `segment_len` is the run's segment length (a pair of other lengths
    /// is not asked); `segment_scale` is segment length / episode length,
    /// used to turn the mean episode return into the teacher's margin
    /// (B-Pref).
    pub fn new(teacher: ScriptedTeacher, ledger: Ledger, store: GtStore, budget: u64, segment_len: u32, segment_scale: f64) -> Self {
        Gateway {
            backend: Arc::new(Backend::Scripted(teacher)),
            ledger,
            store,
            frames: None,
            frames_per_segment: 1,
            in_flight: HashSet::new(),
            budget,
            segment_len,
            segment_scale,
            unavailable: 0,
            fetched_steps: 0,
        }
    }

    /// The gateway asking `backend`, an oracle that judges frames rendered
    /// from the states `frames` keeps, `per_segment` frames a segment.
    pub fn with_image_oracle(mut self, backend: Backend, frames: FrameStore, per_segment: usize) -> Self {
        self.backend = Arc::new(backend);
        self.frames = Some(frames);
        self.frames_per_segment = per_segment.max(1);
        self
    }

    /// Keeps a state batch's simulator states for an image oracle (none
    /// are kept for the scripted teacher), or refuses all of it.
    pub fn observe_states(&mut self, batch: &StateBatch) -> Result<(), StateRefusal> {
        match &mut self.frames {
            Some(f) => f.observe(batch),
            None => Ok(()),
        }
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
            ("frames_held".into(), self.frames.as_ref().map_or(0, |f| f.held()) as f64),
            ("exhausted".into(), f64::from(u8::from(self.backend.exhausted()))),
        ]
    }

    /// The oracle this gateway asks.
    pub fn backend(&self) -> Arc<Backend> {
        self.backend.clone()
    }

    /// Decides each pair of `req` once: a comparison already in the ledger
    /// gets its recorded answer (free); a new one is to be asked only while
    /// `used` and the asks so far stay below the budget, and only if both
    /// segments' rewards are known (else `Unavailable`, free). A pair whose
    /// id or segments appeared earlier in the same request, or whose
    /// segments are not of the run's length, is dropped from the reply,
    /// never charged.
    pub fn plan(&mut self, req: &OracleRequest) -> Plan {
        let margin = self.store.mean_episode_return() * self.segment_scale;
        let mut plan =
            Plan { request_id: req.request_id, answers: Vec::with_capacity(req.pairs.len()), asks: Vec::new(), fresh: Vec::new(), dropped: Vec::new() };
        let (mut ids, mut comparisons) = (HashSet::new(), HashSet::new());
        for pair in &req.pairs {
            if pair.left.len != self.segment_len || pair.right.len != self.segment_len {
                plan.dropped.push((pair.pair_id, "segment_length"));
                continue;
            }
            let sides = if (pair.left.actor, pair.left.start_seq) <= (pair.right.actor, pair.right.start_seq) {
                (pair.left, pair.right)
            } else {
                (pair.right, pair.left)
            };
            if !ids.insert(pair.pair_id) || !comparisons.insert(sides) {
                plan.dropped.push((pair.pair_id, "duplicate_pair"));
                continue;
            }
            let key = LedgerKey::of(pair);
            let (left, right) = (self.store.segment(&pair.left), self.store.segment(&pair.right));
            let returns = left.as_ref().zip(right.as_ref()).map(|(l, r)| [l.iter().sum::<f32>(), r.iter().sum::<f32>()]);
            let mut outcome = match self.ledger.recorded(&key, returns) {
                Some(recorded) => {
                    plan.answers.push(OracleAnswer { pair_id: pair.pair_id, outcome: recorded });
                    continue;
                }
                None => OracleOutcome::Unavailable,
            };
            if self.in_flight.contains(&key) {
                // Being judged for an earlier request: its answer is
                // recorded when it comes (this one is not charged).
            } else if self.ledger.used() + self.in_flight.len() as u64 >= self.budget {
                outcome = OracleOutcome::RefusedOverBudget;
            } else if let (Some(left), Some(right), Some(returns)) = (left, right, returns) {
                // An image oracle needs both segments' frames; without them
                // the pair is unavailable, unpaid.
                let frames = match &self.frames {
                    None => Some(None),
                    Some(f) => {
                        let n = self.frames_per_segment;
                        f.segment_frames(&pair.left, n).zip(f.segment_frames(&pair.right, n)).map(|(l, r)| Some([l, r]))
                    }
                };
                if let Some(frames) = frames {
                    let index = plan.answers.len();
                    self.in_flight.insert(key);
                    plan.asks.push(Ask { pair_id: pair.pair_id, key, left, right, returns, margin, frames, index });
                    outcome = OracleOutcome::NotAsked;
                }
            }
            if outcome != OracleOutcome::NotAsked {
                self.unavailable += u64::from(outcome == OracleOutcome::Unavailable);
                plan.fresh.push(outcome);
            }
            plan.answers.push(OracleAnswer { pair_id: pair.pair_id, outcome });
        }
        plan
    }

    /// Records what the oracle said of some of a request's asks as soon as
    /// it says it, in one append synced to disk before this returns:
    /// answers and skips are charged, an oracle that could not answer is
    /// not. Answers are charged as they come, not once the whole request is
    /// judged, so a gateway that dies while the rest of its request is
    /// still with the oracle has charged every answer it was given, and
    /// answers them from the ledger when they are asked again.
    pub fn record(&mut self, request_id: u64, judged: &[(&Ask, OracleOutcome)]) -> std::io::Result<Vec<Recorded>> {
        let charged: Vec<_> = judged
            .iter()
            .filter(|(_, o)| matches!(o, OracleOutcome::Answered(_) | OracleOutcome::Skipped))
            .map(|(ask, o)| (ask.key, *o, Some(ask.returns)))
            .collect();
        self.ledger.append(request_id, &charged)?;
        for (ask, _) in judged {
            self.in_flight.remove(&ask.key);
        }
        Ok(judged.iter().map(|&(_, o)| Recorded(o)).collect())
    }

    /// The reply to `plan`'s request, from what was recorded of each of
    /// its asks (in order; `None`: the call failed, the pair is
    /// unavailable and not charged). Asks never recorded stop counting as
    /// in flight.
    pub fn commit(&mut self, mut plan: Plan, judged: Vec<Option<Recorded>>) -> Answered {
        for ask in &plan.asks {
            self.in_flight.remove(&ask.key);
        }
        for (i, ask) in plan.asks.iter().enumerate() {
            let outcome = judged.get(i).copied().flatten().map_or(OracleOutcome::Unavailable, |r| r.0);
            self.unavailable += u64::from(outcome == OracleOutcome::Unavailable);
            plan.fresh.push(outcome);
            plan.answers[ask.index].outcome = outcome;
        }
        let reply = OracleReply {
            request_id: plan.request_id,
            backend: self.backend.kind(),
            answers: plan.answers,
            used: self.used(),
            budget: self.budget,
            exhausted: self.backend.exhausted(),
        };
        Answered { reply, fresh: plan.fresh, dropped: plan.dropped }
    }

    /// [`Gateway::plan`], the scripted teacher's judgements, then
    /// [`Gateway::commit`]: the whole answer at once, for tests.
    #[cfg(test)]
    pub fn answer(&mut self, req: &OracleRequest) -> std::io::Result<Answered> {
        let plan = self.plan(req);
        let judged: Vec<_> = plan.asks.iter().map(|a| (a, self.backend.judge_at_once(a).expect("a scripted gateway"))).collect();
        let recorded = self.record(plan.request_id, &judged)?;
        Ok(self.commit(plan, recorded.into_iter().map(Some).collect()))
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
