//! Feedback rounds (PEBBLE's schedule, paper Sec. V-A): when a round of
//! label requests starts, the one round in flight, and the oracle budget as
//! the router last reported it. Plain bookkeeping; the learner samples the
//! pairs and trains on the answers.

use crate::replay::{ReplayBuffer, Segment};
use roved_proto::{FilterEvidence, LabelBatch, LabelRequest, SegmentPair};
use roved_runtime::config::FeedbackConfig;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// The round whose labels are outstanding.
pub struct Pending {
    pub request: LabelRequest,
    /// Each pair's segments, by pair id.
    pub segments: HashMap<u64, (Segment, Segment)>,
    /// The first round (after it the critic is reset).
    pub first: bool,
    /// Taken from the label journal unanswered: asked before a crash, so
    /// its pairs may be paid for already; asked again before anything else.
    pub recovered: bool,
}

pub struct Feedback {
    cfg: FeedbackConfig,
    counts: Counts,
    pending: Option<Pending>,
}

/// The round schedule's counters: what a checkpoint keeps besides the
/// pending round.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
struct Counts {
    /// Env steps processed since the last round started.
    interact: u64,
    /// The step at which the last round started (a step holds one round).
    last_round_at: Option<u64>,
    next_pair_id: u64,
    next_request_id: u64,
    oracle_used: u64,
    oracle_budget: u64,
    /// The oracle said it can answer no more (a per-day quota spent).
    #[serde(default)]
    oracle_exhausted: bool,
    rounds: u64,
    abandoned: u64,
}

/// What a checkpoint keeps of [`Feedback`]; a pending round is kept as its
/// request and found again in the replay buffer on resume.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeedbackState {
    #[serde(flatten)]
    counts: Counts,
    pending: Option<(LabelRequest, bool)>,
}

/// A round as the label journal keeps it, so that a learner resumed from
/// an older checkpoint can take its labels again instead of buying new
/// ones: the schedule's counters while it was asked, the request with its
/// pairs' segments (their rows, which the resumed replay buffer may not
/// hold), and the answer. A round is journaled twice: when it is asked
/// (no answer yet) and when it is answered.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JournaledRound {
    counts: Counts,
    request: LabelRequest,
    first: bool,
    segments: Vec<(u64, Segment, Segment)>,
    /// `None`: asked, not answered (yet).
    pub batch: Option<LabelBatch>,
}

impl JournaledRound {
    pub fn request_id(&self) -> u64 {
        self.request.request_id
    }
}

impl Feedback {
    pub fn new(cfg: &FeedbackConfig, oracle_budget: u64) -> Self {
        Feedback { cfg: cfg.clone(), counts: Counts { oracle_budget, ..Counts::default() }, pending: None }
    }

    /// Whether a round starts at step `s`, given the step `warm` at which
    /// the warm-up ends: `Some(true)` for the first round (at `warm`),
    /// `Some(false)` for a later one (`feedback.every` steps after the last,
    /// while budget is left), `None` otherwise or while a round is pending.
    pub fn due(&self, s: u64, warm: u64) -> Option<bool> {
        if self.pending.is_some() || s < warm || self.counts.last_round_at == Some(s) {
            return None;
        }
        let first = s == warm;
        (first || (self.counts.interact >= self.cfg.every && self.budget_left() > 0)).then_some(first)
    }

    /// Pairs to ask in a round: the configured number, within the budget.
    pub fn wanted(&self, first: bool) -> usize {
        let n = if first { self.cfg.initial_pairs } else { self.cfg.pairs_per_round };
        (n as u64).min(self.budget_left()) as usize
    }

    /// The id the next pair will get.
    pub fn next_pair_id(&self) -> u64 {
        self.counts.next_pair_id
    }

    /// Rounds answered so far (the next round's number).
    pub fn rounds(&self) -> u64 {
        self.counts.rounds
    }

    /// Starts the round of step `s` with `chosen` pairs (their ids counted
    /// from [`Feedback::next_pair_id`], the ids `filter` names); `None` (and
    /// no round until the next is due) when there are none.
    pub fn open(&mut self, s: u64, first: bool, chosen: Vec<(Segment, Segment)>, filter: Option<FilterEvidence>) -> Option<LabelRequest> {
        self.counts.last_round_at = Some(s);
        self.counts.interact = 0;
        if chosen.is_empty() {
            return None;
        }
        let mut pairs = Vec::with_capacity(chosen.len());
        let mut segments = HashMap::with_capacity(chosen.len());
        for (l, r) in chosen {
            let pair_id = self.counts.next_pair_id;
            self.counts.next_pair_id += 1;
            pairs.push(SegmentPair { pair_id, left: l.at, right: r.at });
            segments.insert(pair_id, (l, r));
        }
        let request = LabelRequest { request_id: self.counts.next_request_id, pairs, filter };
        self.counts.next_request_id += 1;
        self.pending = Some(Pending { request: request.clone(), segments, first, recovered: false });
        Some(request)
    }

    /// The request of the round in flight.
    pub fn pending(&self) -> Option<&LabelRequest> {
        self.pending.as_ref().map(|p| &p.request)
    }

    /// Ends the pending round with `batch`, if it answers it; the budget
    /// becomes the one the batch reports.
    pub fn close(&mut self, batch: &LabelBatch) -> Option<Pending> {
        if self.pending.as_ref().is_none_or(|p| p.request.request_id != batch.request_id) {
            return None;
        }
        self.counts.oracle_used = batch.oracle_used;
        self.counts.oracle_budget = batch.oracle_budget;
        self.counts.oracle_exhausted = batch.oracle_exhausted;
        self.counts.rounds += 1;
        self.pending.take()
    }

    /// The pending round with `batch`, its answer, as the journal keeps it;
    /// `None` if `batch` answers no pending round.
    pub fn journaled(&self, batch: &LabelBatch) -> Option<JournaledRound> {
        self.pending.as_ref().filter(|p| p.request.request_id == batch.request_id)?;
        self.journaled_asked().map(|r| JournaledRound { batch: Some(batch.clone()), ..r })
    }

    /// The pending round as the journal keeps it before it is asked.
    pub fn journaled_asked(&self) -> Option<JournaledRound> {
        let p = self.pending.as_ref()?;
        let mut segments: Vec<(u64, Segment, Segment)> = p.segments.iter().map(|(id, (l, r))| (*id, l.clone(), r.clone())).collect();
        segments.sort_by_key(|s| s.0);
        Some(JournaledRound { counts: self.counts.clone(), request: p.request.clone(), first: p.first, segments, batch: None })
    }

    /// Whether the pending round came from the journal unanswered.
    pub fn recovered(&self) -> bool {
        self.pending.as_ref().is_some_and(|p| p.recovered)
    }

    /// Makes a journaled round the pending one again, with the counters it
    /// had, if it comes after what this holds (a round asked after the
    /// checkpoint this was restored from); then its batch closes it.
    pub fn reopen(&mut self, r: &JournaledRound) -> bool {
        let next = self.pending.as_ref().map_or(self.counts.next_request_id, |p| p.request.request_id);
        if r.request.request_id < next {
            return false;
        }
        let segments = r.segments.iter().map(|(id, l, rr)| (*id, (l.clone(), rr.clone()))).collect();
        self.counts = r.counts.clone();
        self.pending = Some(Pending { request: r.request.clone(), segments, first: r.first, recovered: r.batch.is_none() });
        true
    }

    /// Gives up on the pending round; the next is due `feedback.every`
    /// steps after it started.
    pub fn abandon(&mut self) -> bool {
        let had = self.pending.take().is_some();
        self.counts.abandoned += u64::from(had);
        had
    }

    /// One env step processed.
    pub fn step(&mut self) {
        self.counts.interact += 1;
    }

    /// Oracle queries left: none once the oracle is exhausted.
    pub fn budget_left(&self) -> u64 {
        if self.counts.oracle_exhausted {
            return 0;
        }
        self.counts.oracle_budget.saturating_sub(self.counts.oracle_used)
    }

    /// Whether the oracle said it can answer no more.
    pub fn exhausted(&self) -> bool {
        self.counts.oracle_exhausted
    }

    pub fn oracle_used(&self) -> u64 {
        self.counts.oracle_used
    }

    pub fn figures(&self) -> Vec<(String, f64)> {
        vec![
            ("oracle_used".into(), self.counts.oracle_used as f64),
            ("oracle_budget".into(), self.counts.oracle_budget as f64),
            ("label_rounds".into(), self.counts.rounds as f64),
            ("label_rounds_abandoned".into(), self.counts.abandoned as f64),
            ("labels_pending".into(), self.pending.as_ref().map_or(0, |p| p.request.pairs.len()) as f64),
        ]
    }

    pub fn state(&self) -> FeedbackState {
        FeedbackState { counts: self.counts.clone(), pending: self.pending.as_ref().map(|p| (p.request.clone(), p.first)) }
    }

    /// Restores a [`FeedbackState`]; a pending round's segments are taken
    /// from `replay` (a pair whose steps are gone is dropped from it).
    pub fn restore(&mut self, s: FeedbackState, replay: &ReplayBuffer) {
        self.counts = s.counts;
        self.pending = s.pending.map(|(mut request, first)| {
            let mut segments = HashMap::new();
            request.pairs.retain(|p| match (replay.segment(&p.left), replay.segment(&p.right)) {
                (Some(l), Some(r)) => {
                    segments.insert(p.pair_id, (l, r));
                    true
                }
                _ => false,
            });
            Pending { request, segments, first, recovered: false }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use roved_proto::{Floats, Transition, TransitionBatch};

    fn cfg() -> FeedbackConfig {
        FeedbackConfig { initial_pairs: 4, every: 10, pairs_per_round: 3, ..FeedbackConfig::default() }
    }

    fn replay(steps: u64) -> ReplayBuffer {
        let mut r = ReplayBuffer::new(1, 1, 64);
        let b = TransitionBatch {
            actor: 0,
            transitions: (0..steps)
                .map(|seq| Transition {
                    seq,
                    episode: seq / 20,
                    obs: Floats(vec![seq as f32]),
                    action: Floats(vec![0.0]),
                    next_obs: Floats(vec![0.0]),
                    ..Default::default()
                })
                .collect(),
            learner_epoch: 0,
        };
        for t in &b.transitions {
            r.push(0, t, 0.0);
        }
        r
    }

    fn pairs(r: &ReplayBuffer, n: usize) -> Vec<(Segment, Segment)> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        crate::pairs::uniform(r, n, 2, 0, &mut rng)
    }

    fn batch(req: &LabelRequest, used: u64) -> LabelBatch {
        LabelBatch { request_id: req.request_id, labels: vec![], oracle_used: used, oracle_budget: 8, oracle_exhausted: false }
    }

    #[test]
    fn an_exhausted_oracle_ends_the_rounds_with_budget_left() {
        let r = replay(40);
        let mut f = Feedback::new(&cfg(), 8);
        let req = f.open(6, true, pairs(&r, f.wanted(true)), None).unwrap();
        f.close(&LabelBatch { oracle_exhausted: true, ..batch(&req, 2) });
        (0..10).for_each(|_| f.step());
        assert!(f.exhausted());
        assert_eq!((f.budget_left(), f.due(16, 6), f.wanted(false)), (0, None, 0), "6 of 8 left, none asked");
    }

    #[test]
    fn the_first_round_comes_at_the_end_of_the_warm_up_then_every_n_steps_while_budget_lasts() {
        let r = replay(40);
        let mut f = Feedback::new(&cfg(), 8);
        assert_eq!(f.due(5, 6), None, "still warming up");
        assert_eq!(f.due(6, 6), Some(true));
        let req = f.open(6, true, pairs(&r, f.wanted(true)), None).unwrap();
        assert_eq!((req.request_id, req.pairs.len()), (0, 4));
        assert_eq!(f.due(7, 6), None, "one round at a time");
        assert!(f.close(&batch(&req, 4)).is_some_and(|p| p.first));
        for _ in 0..9 {
            f.step();
        }
        assert_eq!(f.due(15, 6), None, "9 steps since the last round");
        f.step();
        assert_eq!(f.due(16, 6), Some(false));
        assert_eq!(f.wanted(false), 3);
        let req = f.open(16, false, pairs(&r, 3), None).unwrap();
        assert_eq!(req.pairs.iter().map(|p| p.pair_id).collect::<Vec<_>>(), vec![4, 5, 6], "pair ids never repeat");
        f.close(&batch(&req, 7));
        assert_eq!(f.wanted(false), 1, "the last label of the budget");
        (0..10).for_each(|_| f.step());
        let last = f.open(26, false, pairs(&r, 1), None).unwrap();
        assert!(f.abandon());
        assert_eq!(f.budget_left(), 1, "an abandoned round spends nothing");
        assert!(f.close(&batch(&last, 8)).is_none(), "a late answer to it is not taken");
        (0..10).for_each(|_| f.step());
        let last = f.open(36, false, pairs(&r, 1), None).unwrap();
        f.close(&batch(&last, 8));
        (0..10).for_each(|_| f.step());
        assert_eq!(f.due(46, 6), None, "the budget is spent");
    }

    #[test]
    fn only_the_pending_request_closes_the_round() {
        let r = replay(40);
        let mut f = Feedback::new(&cfg(), 8);
        let req = f.open(6, true, pairs(&r, 4), None).unwrap();
        assert!(f.close(&LabelBatch { request_id: 9, ..batch(&req, 4) }).is_none());
        assert_eq!(f.oracle_used(), 0, "a stray batch changes nothing");
        assert!(f.close(&batch(&req, 4)).is_some());
        assert!(f.close(&batch(&req, 4)).is_none(), "a batch closes its round once");
        assert!(f.open(7, false, vec![], None).is_none(), "no pairs: no request");
        assert!(f.pending().is_none());
    }

    #[test]
    fn a_pending_round_survives_a_checkpoint_minus_the_pairs_whose_steps_are_gone() {
        let r = replay(40);
        let mut f = Feedback::new(&cfg(), 8);
        let req = f.open(6, true, pairs(&r, 4), None).unwrap();
        let state = f.state();
        let mut back = Feedback::new(&cfg(), 8);
        back.restore(state.clone(), &r);
        assert_eq!(back.pending(), Some(&req));
        assert_eq!(back.state(), state);
        // A buffer that no longer holds the first pair's steps.
        let mut gone = req.clone();
        gone.pairs[0].left.start_seq = 1000;
        let mut s = state;
        s.pending = Some((gone.clone(), true));
        back.restore(s, &r);
        assert_eq!(back.pending().unwrap().pairs, gone.pairs[1..].to_vec());
    }
}
