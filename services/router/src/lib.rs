//! Routing decisions: for each segment pair, trust the VLE's label, flip
//! it, or send it to the oracle within budget (paper Sec. IV-C).
//!
//! A request without VLE evidence (PEBBLE, and ROVED's first round) sends
//! every pair to the oracle. With evidence, each pair's loss is judged
//! against the round's thresholds ([`roved_pref::filter`]): trusted and
//! flipped pairs are labelled from the VLE; of the uncertain ones, at most
//! `filter.oracle_fraction` x N go to the oracle, by [`Selection`], and
//! never more than the budget the gateway last reported; the rest stay
//! unlabelled. For the `roved-random-oracle` ablation the oracle's pairs
//! are drawn at random from all the round's pairs instead.
//!
//! [`Plan`] is pure: the wiring asks the gateway for
//! [`Plan::oracle_request`] and merges the answer with [`Plan::labels`];
//! [`Plan::records`] is the round's decision log.

pub mod frames;
pub mod pool;

use rand::seq::SliceRandom;
use rand::Rng;
use roved_pref::filter::{Bounds, Verdict};
use roved_proto::{
    Label, LabelBatch, LabelRequest, LabelSource, OracleOutcome, OracleReply, OracleRequest, PairEvidence, Preference, SegmentPair, SegmentRef, Thresholds,
    TruthReply,
};
use roved_runtime::config::Selection;
use serde::Serialize;
use std::collections::{HashMap, HashSet};

/// Where one pair's label comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decision {
    Oracle,
    /// The VLE's label, trusted (D_tau_l).
    Vle,
    /// The VLE's label, flipped (D_tau_u).
    VleFlipped,
    /// Uncertain and not sent: no label this round.
    Uncertain,
}

impl Decision {
    pub fn as_str(self) -> &'static str {
        match self {
            Decision::Oracle => "oracle",
            Decision::Vle => "vle",
            Decision::VleFlipped => "vle-flipped",
            Decision::Uncertain => "uncertain",
        }
    }
}

/// How the router picks a round's oracle pairs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rule {
    /// At most this fraction of the round's pairs (floored).
    pub oracle_fraction: f64,
    pub selection: Selection,
    /// The ablation: oracle pairs at random among all the round's pairs.
    pub random_oracle: bool,
}

/// Why a request cannot be planned (it is refused whole; nothing is asked).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PlanError {
    #[error("pair {0} is named twice in the request")]
    DuplicatePair(u64),
    #[error("evidence names pair {0}, which the request does not hold or names twice")]
    StrayEvidence(u64),
    #[error("evidence for pair {0} is not finite or out of range")]
    BadEvidence(u64),
    #[error("the thresholds are not finite")]
    BadThresholds,
}

/// The routing plan of one request.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub request_id: u64,
    /// The round the evidence is of (`None`: an oracle-only request).
    pub round: Option<u64>,
    pub thresholds: Option<Thresholds>,
    pub decisions: Vec<(SegmentPair, Decision, Option<PairEvidence>)>,
}

fn unique_pairs(req: &LabelRequest) -> Result<(), PlanError> {
    let mut seen = HashSet::with_capacity(req.pairs.len());
    match req.pairs.iter().find(|p| !seen.insert(p.pair_id)) {
        Some(p) => Err(PlanError::DuplicatePair(p.pair_id)),
        None => Ok(()),
    }
}

fn preference_of(right_mass: f32) -> Preference {
    if right_mass > 0.5 {
        Preference::Right
    } else if right_mass < 0.5 {
        Preference::Left
    } else {
        Preference::Equal
    }
}

/// What the gateway last said of its budget.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OracleState {
    pub used: u64,
    pub budget: u64,
    /// The backend answers no new query (a per-day quota spent).
    pub exhausted: bool,
}

impl OracleState {
    pub fn of(r: &OracleReply) -> Self {
        OracleState { used: r.used, budget: r.budget, exhausted: r.exhausted }
    }

    /// Queries the gateway can still answer: none once it is exhausted.
    pub fn left(&self) -> u64 {
        if self.exhausted {
            0
        } else {
            self.budget.saturating_sub(self.used)
        }
    }
}

impl Plan {
    /// PEBBLE: every pair to the oracle.
    pub fn oracle_only(req: &LabelRequest) -> Result<Self, PlanError> {
        unique_pairs(req)?;
        Ok(Plan { request_id: req.request_id, round: None, thresholds: None, decisions: req.pairs.iter().map(|p| (*p, Decision::Oracle, None)).collect() })
    }

    /// The plan of a request: oracle-only without evidence, else the
    /// filter's verdicts and at most `rule.oracle_fraction` x N oracle
    /// pairs, and no more than `budget_left` (when known).
    pub fn decide(req: &LabelRequest, rule: &Rule, budget_left: Option<u64>, rng: &mut impl Rng) -> Result<Self, PlanError> {
        let Some(filter) = &req.filter else { return Self::oracle_only(req) };
        unique_pairs(req)?;
        let t = filter.thresholds;
        if ![t.tau_lower, t.tau_upper, t.rho, t.beta, t.var].iter().all(|x| x.is_finite()) {
            return Err(PlanError::BadThresholds);
        }
        let asked: HashSet<u64> = req.pairs.iter().map(|p| p.pair_id).collect();
        let mut evidence: HashMap<u64, PairEvidence> = HashMap::with_capacity(filter.pairs.len());
        for e in &filter.pairs {
            if !asked.contains(&e.pair_id) || evidence.insert(e.pair_id, *e).is_some() {
                return Err(PlanError::StrayEvidence(e.pair_id));
            }
            let finite = e.vle_returns.iter().all(|x| x.is_finite()) && e.loss.is_finite() && e.loss >= 0.0;
            if !finite || ![0.0, 0.5, 1.0].contains(&e.vle_label) || !(0.0..=1.0).contains(&e.p_right) {
                return Err(PlanError::BadEvidence(e.pair_id));
            }
        }
        let bounds = Bounds { tau_lower: t.tau_lower, tau_upper: t.tau_upper, rho: t.rho, beta: t.beta, var: t.var };
        let mut decisions: Vec<(SegmentPair, Decision, Option<PairEvidence>)> = req
            .pairs
            .iter()
            .map(|p| {
                let e = evidence.get(&p.pair_id).copied();
                let d = match e.map(|e| bounds.verdict(e.loss)) {
                    Some(Verdict::Trusted) => Decision::Vle,
                    Some(Verdict::Flipped) => Decision::VleFlipped,
                    Some(Verdict::Uncertain) | None => Decision::Uncertain,
                };
                (*p, d, e)
            })
            .collect();
        let mut cap = (rule.oracle_fraction * req.pairs.len() as f64).floor() as usize;
        if let Some(left) = budget_left {
            cap = cap.min(usize::try_from(left).unwrap_or(usize::MAX));
        }
        // Candidates: indices into `decisions`, in the order they are taken.
        let mut candidates: Vec<usize> = if rule.random_oracle {
            (0..decisions.len()).filter(|&i| decisions[i].2.is_some()).collect()
        } else {
            (0..decisions.len()).filter(|&i| decisions[i].1 == Decision::Uncertain && decisions[i].2.is_some()).collect()
        };
        if rule.random_oracle || rule.selection == Selection::Random {
            candidates.shuffle(rng);
        } else {
            let loss = |i: usize| decisions[i].2.map_or(0.0, |e| e.loss);
            candidates.sort_by(|&a, &b| loss(b).total_cmp(&loss(a)).then(a.cmp(&b)));
        }
        for &i in candidates.iter().take(cap) {
            decisions[i].1 = Decision::Oracle;
        }
        Ok(Plan { request_id: req.request_id, round: Some(filter.round), thresholds: Some(t), decisions })
    }

    /// Pairs per decision.
    pub fn count(&self, d: Decision) -> usize {
        self.decisions.iter().filter(|x| x.1 == d).count()
    }

    /// The oracle's share of the plan, as one request.
    pub fn oracle_request(&self) -> OracleRequest {
        let pairs = self.decisions.iter().filter(|(_, d, _)| *d == Decision::Oracle).map(|(p, _, _)| *p).collect();
        OracleRequest { request_id: self.request_id, pairs }
    }

    /// Merges the oracle's reply (none when no pair went to it) into labels
    /// for every pair of the request. An oracle pair the reply does not
    /// mention is `Unavailable`; the budget figures are the reply's, or
    /// `last` without one.
    pub fn labels(&self, reply: Option<&OracleReply>, last: OracleState) -> LabelBatch {
        let answers: HashMap<u64, OracleOutcome> = reply.map(|r| r.answers.iter().map(|a| (a.pair_id, a.outcome)).collect()).unwrap_or_default();
        let backend = reply.map_or(roved_proto::OracleBackend::Scripted, |r| r.backend);
        let labels = self
            .decisions
            .iter()
            .map(|(p, d, e)| {
                let vle = e.map(|e| e.vle_label).unwrap_or(0.5);
                let (preference, source, outcome) = match d {
                    Decision::Oracle => {
                        let outcome = answers.get(&p.pair_id).copied().unwrap_or(OracleOutcome::Unavailable);
                        let preference = match outcome {
                            OracleOutcome::Answered(pref) => Some(pref),
                            _ => None,
                        };
                        (preference, LabelSource::Oracle(backend), outcome)
                    }
                    Decision::Vle => (Some(preference_of(vle)), LabelSource::Vle, OracleOutcome::NotAsked),
                    Decision::VleFlipped => (Some(preference_of(1.0 - vle)), LabelSource::VleFlipped, OracleOutcome::NotAsked),
                    Decision::Uncertain => (None, LabelSource::Vle, OracleOutcome::NotAsked),
                };
                Label { pair_id: p.pair_id, preference, source, outcome }
            })
            .collect();
        let state = reply.map_or(last, OracleState::of);
        LabelBatch { request_id: self.request_id, labels, oracle_used: state.used, oracle_budget: state.budget, oracle_exhausted: state.exhausted }
    }

    /// The decision log of the round: one record per pair, with the
    /// oracle's answer and, from a scripted gateway, the ground truth's
    /// label (diagnostics only; never sent to the learner).
    pub fn records(&self, batch: &LabelBatch, truth: Option<&TruthReply>) -> Vec<DecisionRecord> {
        let truth: Vec<Option<[f32; 2]>> = truth.filter(|t| t.returns.len() == self.decisions.len()).map(|t| t.returns.clone()).unwrap_or_default();
        self.decisions
            .iter()
            .zip(&batch.labels)
            .enumerate()
            .map(|(i, ((p, d, e), label))| {
                let oracle_label = match (d, label.preference) {
                    (Decision::Oracle, Some(pref)) => Some(pref.right_mass()),
                    _ => None,
                };
                let truth_returns = truth.get(i).copied().flatten();
                DecisionRecord {
                    round: self.round,
                    request_id: self.request_id,
                    pair_id: p.pair_id,
                    left: p.left,
                    right: p.right,
                    vle_returns: e.map(|e| e.vle_returns),
                    vle_label: e.map(|e| e.vle_label),
                    p_theta: e.map(|e| e.p_right),
                    loss: e.map(|e| e.loss),
                    tau_lower: self.thresholds.map(|t| t.tau_lower),
                    tau_upper: self.thresholds.map(|t| t.tau_upper),
                    decision: d.as_str(),
                    label: label.preference.map(|p| p.right_mass()),
                    oracle_label,
                    oracle_outcome: roved_proto_outcome(label.outcome),
                    truth_returns,
                    truth_label: truth_returns.map(|r| {
                        preference_of(if r[1] > r[0] {
                            1.0
                        } else if r[1] < r[0] {
                            0.0
                        } else {
                            0.5
                        })
                        .right_mass()
                    }),
                }
            })
            .collect()
    }
}

fn roved_proto_outcome(o: OracleOutcome) -> &'static str {
    match o {
        OracleOutcome::Answered(_) => "answered",
        OracleOutcome::Skipped => "skipped",
        OracleOutcome::RefusedOverBudget => "refused_over_budget",
        OracleOutcome::Unavailable => "unavailable",
        OracleOutcome::NotAsked => "not_asked",
    }
}

/// Opens the decision log at `path` for appending (a resumed run's log
/// goes on), making its directory first: a router may start before any
/// other service of the run has made the run directory.
pub fn open_decision_log(path: &std::path::Path) -> std::io::Result<std::fs::File> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::OpenOptions::new().create(true).append(true).open(path)
}

/// One line of `decisions.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DecisionRecord {
    pub round: Option<u64>,
    pub request_id: u64,
    pub pair_id: u64,
    pub left: SegmentRef,
    pub right: SegmentRef,
    pub vle_returns: Option<[f32; 2]>,
    /// y(1) of the VLE (Eq. 4).
    pub vle_label: Option<f32>,
    pub p_theta: Option<f32>,
    pub loss: Option<f32>,
    pub tau_lower: Option<f32>,
    pub tau_upper: Option<f32>,
    pub decision: &'static str,
    /// y(1) the learner was sent (none: unlabelled).
    pub label: Option<f32>,
    pub oracle_label: Option<f32>,
    pub oracle_outcome: &'static str,
    /// The true segment returns and the label they give (scripted
    /// gateway only).
    pub truth_returns: Option<[f32; 2]>,
    pub truth_label: Option<f32>,
}

/// Agreement of each decision's labels with the ground truth.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Agreement {
    /// (agreeing, scored) for trusted VLE labels, flipped labels, and the
    /// VLE's own label on every scored pair.
    pub trusted: (u64, u64),
    pub flipped: (u64, u64),
    pub vle: (u64, u64),
}

impl Agreement {
    /// Scores a round's records; pairs without truth, or whose true
    /// returns tie, are skipped.
    pub fn add(&mut self, records: &[DecisionRecord]) {
        for r in records {
            let Some(truth) = r.truth_label.filter(|&t| t != 0.5) else { continue };
            if let Some(v) = r.vle_label {
                self.vle.1 += 1;
                self.vle.0 += u64::from(v == truth);
            }
            let slot = match r.decision {
                "vle" => &mut self.trusted,
                "vle-flipped" => &mut self.flipped,
                _ => continue,
            };
            if let Some(l) = r.label {
                slot.1 += 1;
                slot.0 += u64::from(l == truth);
            }
        }
    }

    /// agreeing / scored, NaN when nothing was scored.
    pub fn rate((hit, n): (u64, u64)) -> f64 {
        if n == 0 {
            f64::NAN
        } else {
            hit as f64 / n as f64
        }
    }
}

#[cfg(test)]
mod tests;
