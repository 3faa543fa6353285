//! Routing decisions: for each segment pair, trust the VLE's label, flip
//! it, or send it to the oracle within budget. With PEBBLE (oracle only)
//! every pair goes to the oracle; the VLE filter (paper Sec. IV-C) plugs in
//! here as another [`Decision`] source.

pub mod frames;
pub mod pool;

use roved_proto::{Label, LabelBatch, LabelRequest, LabelSource, OracleOutcome, OracleReply, OracleRequest, SegmentPair};
use std::collections::HashMap;

/// Where one pair's label comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decision {
    Oracle,
}

impl Decision {
    pub fn as_str(self) -> &'static str {
        match self {
            Decision::Oracle => "oracle",
        }
    }
}

/// The routing plan of one request.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub decisions: Vec<(SegmentPair, Decision)>,
}

impl Plan {
    /// PEBBLE: every pair to the oracle.
    pub fn oracle_only(req: &LabelRequest) -> Self {
        Plan { decisions: req.pairs.iter().map(|p| (*p, Decision::Oracle)).collect() }
    }

    /// The oracle's share of the plan, as one request.
    pub fn oracle_request(&self, request_id: u64) -> OracleRequest {
        let pairs = self.decisions.iter().filter(|(_, d)| *d == Decision::Oracle).map(|(p, _)| *p).collect();
        OracleRequest { request_id, pairs }
    }

    /// Merges the oracle's reply into labels for every pair of the request.
    /// A pair the reply does not mention is `Unavailable`.
    pub fn labels(&self, request_id: u64, reply: &OracleReply) -> LabelBatch {
        let answers: HashMap<u64, OracleOutcome> = reply.answers.iter().map(|a| (a.pair_id, a.outcome)).collect();
        let labels = self
            .decisions
            .iter()
            .map(|(p, d)| match d {
                Decision::Oracle => {
                    let outcome = answers.get(&p.pair_id).copied().unwrap_or(OracleOutcome::Unavailable);
                    let preference = match outcome {
                        OracleOutcome::Answered(pref) => Some(pref),
                        _ => None,
                    };
                    Label { pair_id: p.pair_id, preference, source: LabelSource::Oracle(reply.backend), outcome }
                }
            })
            .collect();
        LabelBatch { request_id, labels, oracle_used: reply.used, oracle_budget: reply.budget }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use roved_proto::{OracleAnswer, OracleBackend, Preference, SegmentRef};

    fn pair(id: u64) -> SegmentPair {
        let s = SegmentRef { actor: 0, start_seq: id, len: 50 };
        SegmentPair { pair_id: id, left: s, right: s }
    }

    #[test]
    fn oracle_only_routes_every_pair_and_merges_answers() {
        let req = LabelRequest { request_id: 4, pairs: vec![pair(1), pair(2), pair(3)] };
        let plan = Plan::oracle_only(&req);
        let oreq = plan.oracle_request(4);
        assert_eq!(oreq.pairs, req.pairs);
        let reply = OracleReply {
            request_id: 4,
            backend: OracleBackend::Scripted,
            answers: vec![
                OracleAnswer { pair_id: 2, outcome: OracleOutcome::Skipped },
                OracleAnswer { pair_id: 1, outcome: OracleOutcome::Answered(Preference::Left) },
            ],
            used: 10,
            budget: 12,
        };
        let b = plan.labels(4, &reply);
        assert_eq!(b.labels.iter().map(|l| l.preference).collect::<Vec<_>>(), vec![Some(Preference::Left), None, None]);
        assert_eq!(b.labels[2].outcome, OracleOutcome::Unavailable);
        assert_eq!((b.oracle_used, b.oracle_budget, b.request_id), (10, 12, 4));
    }
}
