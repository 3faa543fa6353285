use super::*;
use rand::SeedableRng;
use roved_proto::{FilterEvidence, OracleAnswer, OracleBackend};

fn pair(id: u64) -> SegmentPair {
    let s = SegmentRef { actor: 0, start_seq: id, len: 50 };
    SegmentPair { pair_id: id, left: s, right: s }
}

fn rng() -> rand_chacha::ChaCha8Rng {
    rand_chacha::ChaCha8Rng::seed_from_u64(0)
}

const RULE: Rule = Rule { oracle_fraction: 0.25, selection: Selection::LargestLoss, random_oracle: false };

fn thresholds() -> Thresholds {
    Thresholds { tau_lower: 1.0, tau_upper: 5.0, rho: 0.4, beta: 1.0, var: 0.1 }
}

/// A filtered request of pairs 0..n with these losses; VLE label 1 (right).
fn filtered(losses: &[f32]) -> LabelRequest {
    let pairs: Vec<SegmentPair> = (0..losses.len() as u64).map(pair).collect();
    let evidence =
        losses.iter().enumerate().map(|(i, &loss)| PairEvidence { pair_id: i as u64, vle_returns: [1.0, 2.0], vle_label: 1.0, p_right: 0.5, loss }).collect();
    LabelRequest { request_id: 7, pairs, filter: Some(FilterEvidence { round: 3, thresholds: thresholds(), pairs: evidence }) }
}

fn decisions(p: &Plan) -> Vec<&'static str> {
    p.decisions.iter().map(|d| d.1.as_str()).collect()
}

#[test]
fn oracle_only_routes_every_pair_and_merges_answers() {
    let req = LabelRequest { request_id: 4, pairs: vec![pair(1), pair(2), pair(3)], filter: None };
    let plan = Plan::decide(&req, &RULE, None, &mut rng()).unwrap();
    assert_eq!(plan.oracle_request().pairs, req.pairs);
    let reply = OracleReply {
        request_id: 4,
        backend: OracleBackend::Scripted,
        answers: vec![
            OracleAnswer { pair_id: 2, outcome: OracleOutcome::Skipped },
            OracleAnswer { pair_id: 1, outcome: OracleOutcome::Answered(Preference::Left) },
        ],
        used: 10,
        budget: 12,
        exhausted: false,
    };
    let b = plan.labels(Some(&reply), OracleState { used: 0, budget: 0, exhausted: false });
    assert_eq!(b.labels.iter().map(|l| l.preference).collect::<Vec<_>>(), vec![Some(Preference::Left), None, None]);
    assert_eq!(b.labels[2].outcome, OracleOutcome::Unavailable);
    assert_eq!((b.oracle_used, b.oracle_budget, b.request_id), (10, 12, 4));
}

#[test]
fn the_filter_trusts_flips_and_sends_the_largest_uncertain_losses_up_to_a_quarter_of_the_round() {
    // Below 1: trusted; above 5: flipped; between: uncertain.
    let losses = [0.2, 6.0, 2.0, 4.0, 3.0, 0.5, 1.5, 0.1, 2.5, 9.0, 0.3, 0.7];
    let plan = Plan::decide(&filtered(&losses), &RULE, None, &mut rng()).unwrap();
    // 12 pairs: at most 3 to the oracle, the uncertain ones of largest loss (4, 3, 2.5).
    assert_eq!(decisions(&plan), ["vle", "vle-flipped", "uncertain", "oracle", "oracle", "vle", "uncertain", "vle", "oracle", "vle-flipped", "vle", "vle"]);
    assert_eq!(plan.oracle_request().pairs.iter().map(|p| p.pair_id).collect::<Vec<_>>(), [3, 4, 8]);
    let b = plan.labels(None, OracleState { used: 5, budget: 9, exhausted: false });
    assert_eq!(b.labels[0].preference, Some(Preference::Right), "trusted: the VLE's label");
    assert_eq!((b.labels[0].source, b.labels[0].outcome), (LabelSource::Vle, OracleOutcome::NotAsked));
    assert_eq!(b.labels[1].preference, Some(Preference::Left), "flipped: 1 - y");
    assert_eq!(b.labels[1].source, LabelSource::VleFlipped);
    assert_eq!(b.labels[2].preference, None, "uncertain, not asked: unlabelled");
    assert_eq!(b.labels[3].outcome, OracleOutcome::Unavailable, "an oracle pair without an answer");
    assert_eq!((b.oracle_used, b.oracle_budget), (5, 9), "no reply: the last budget seen");
}

#[test]
fn the_oracle_budget_left_caps_the_oracle_pairs() {
    let plan = Plan::decide(&filtered(&[2.0, 3.0, 4.0, 2.5, 1.5, 1.2, 1.1, 1.3]), &RULE, Some(1), &mut rng()).unwrap();
    assert_eq!(plan.count(Decision::Oracle), 1);
    assert_eq!(plan.oracle_request().pairs[0].pair_id, 2, "the largest loss");
    let none = Plan::decide(&filtered(&[2.0, 3.0, 4.0, 2.5]), &RULE, Some(0), &mut rng()).unwrap();
    assert_eq!(none.count(Decision::Oracle), 0);
    assert_eq!(none.count(Decision::Uncertain), 4);
}

#[test]
fn random_selection_stays_in_the_uncertain_set_and_the_ablation_draws_from_every_pair() {
    let losses: Vec<f32> = (0..40).map(|i| if i < 10 { 2.0 } else { 0.1 }).collect();
    let random = Rule { selection: Selection::Random, ..RULE };
    let p = Plan::decide(&filtered(&losses), &random, None, &mut rng()).unwrap();
    assert_eq!(p.count(Decision::Oracle), 10);
    assert!(p.decisions[..10].iter().all(|d| d.1 == Decision::Oracle));
    let ablation = Rule { random_oracle: true, ..RULE };
    let a = Plan::decide(&filtered(&losses), &ablation, None, &mut rng()).unwrap();
    assert_eq!(a.count(Decision::Oracle), 10);
    assert!(a.decisions[10..].iter().any(|d| d.1 == Decision::Oracle), "trusted pairs can be drawn too");
    assert!(a.decisions.iter().all(|d| matches!(d.1, Decision::Oracle | Decision::Vle | Decision::Uncertain)));
}

#[test]
fn a_pair_without_evidence_is_left_unlabelled_not_sent() {
    let mut req = filtered(&[2.0, 2.0, 2.0, 2.0]);
    req.pairs.push(pair(10));
    let p = Plan::decide(&req, &RULE, None, &mut rng()).unwrap();
    assert_eq!(p.decisions[4].1, Decision::Uncertain);
    assert_eq!(p.count(Decision::Oracle), 1);
}

#[test]
fn hostile_requests_are_refused_whole() {
    let mut twice = filtered(&[0.1, 0.2]);
    twice.pairs.push(pair(1));
    assert_eq!(Plan::decide(&twice, &RULE, None, &mut rng()), Err(PlanError::DuplicatePair(1)));
    let pebble_twice = LabelRequest { request_id: 1, pairs: vec![pair(3), pair(3)], filter: None };
    assert_eq!(Plan::decide(&pebble_twice, &RULE, None, &mut rng()), Err(PlanError::DuplicatePair(3)));
    let mut stray = filtered(&[0.1, 0.2]);
    stray.filter.as_mut().unwrap().pairs[1].pair_id = 0;
    assert_eq!(Plan::decide(&stray, &RULE, None, &mut rng()), Err(PlanError::StrayEvidence(0)));
    let mut unknown = filtered(&[0.1]);
    unknown.filter.as_mut().unwrap().pairs[0].pair_id = 99;
    assert_eq!(Plan::decide(&unknown, &RULE, None, &mut rng()), Err(PlanError::StrayEvidence(99)));
    let mut nan = filtered(&[0.1, f32::NAN]);
    assert_eq!(Plan::decide(&nan, &RULE, None, &mut rng()), Err(PlanError::BadEvidence(1)));
    nan.filter.as_mut().unwrap().pairs[1].loss = 0.1;
    nan.filter.as_mut().unwrap().pairs[1].vle_label = 0.7;
    assert_eq!(Plan::decide(&nan, &RULE, None, &mut rng()), Err(PlanError::BadEvidence(1)));
    let mut inf = filtered(&[0.1]);
    inf.filter.as_mut().unwrap().thresholds.tau_lower = f32::INFINITY;
    assert_eq!(Plan::decide(&inf, &RULE, None, &mut rng()), Err(PlanError::BadThresholds));
}

#[test]
fn the_decision_log_has_one_record_per_pair_matching_the_labels_and_scores_against_the_truth() {
    // Pair 0 trusted (right), 1 flipped (left), 2..=4 uncertain: 2 (a quarter) to the oracle.
    let plan = Plan::decide(&filtered(&[0.2, 6.0, 2.0, 3.0, 4.0, 0.3, 0.4, 0.5]), &RULE, None, &mut rng()).unwrap();
    assert_eq!(decisions(&plan), ["vle", "vle-flipped", "uncertain", "oracle", "oracle", "vle", "vle", "vle"]);
    let reply = OracleReply {
        request_id: 7,
        backend: OracleBackend::Scripted,
        answers: plan.oracle_request().pairs.iter().map(|p| OracleAnswer { pair_id: p.pair_id, outcome: OracleOutcome::Answered(Preference::Left) }).collect(),
        used: 2,
        budget: 10,
        exhausted: false,
    };
    let batch = plan.labels(Some(&reply), OracleState { used: 0, budget: 0, exhausted: false });
    // Truth: right wins on every pair but the second; the last is a tie.
    let truth = TruthReply {
        returns: (0..8)
            .map(|i| {
                Some(if i == 1 {
                    [2.0, 1.0]
                } else if i == 7 {
                    [1.0, 1.0]
                } else {
                    [1.0, 2.0]
                })
            })
            .collect(),
    };
    let records = plan.records(&batch, Some(&truth));
    assert_eq!(records.len(), 8);
    for (r, l) in records.iter().zip(&batch.labels) {
        assert_eq!(r.pair_id, l.pair_id);
        assert_eq!(r.label, l.preference.map(|p| p.right_mass()), "the log says what the learner was sent");
        assert_eq!((r.round, r.tau_lower, r.tau_upper), (Some(3), Some(1.0), Some(5.0)));
    }
    assert_eq!(records[0].truth_label, Some(1.0));
    assert_eq!(records[1].truth_label, Some(0.0));
    let oracle: Vec<&DecisionRecord> = records.iter().filter(|r| r.decision == "oracle").collect();
    assert!(oracle.iter().all(|r| r.oracle_label == Some(0.0) && r.oracle_outcome == "answered"));
    let mut a = Agreement::default();
    a.add(&records);
    // Trusted: pairs 0, 5, 6, right as the truth says (7 is a tie: not
    // scored); flipped: pair 1, left as the truth says; the VLE (always
    // right) is wrong on pair 1 only.
    assert_eq!(records[7].truth_label, Some(0.5));
    assert_eq!(a.trusted, (3, 3));
    assert_eq!(a.flipped, (1, 1));
    assert_eq!(a.vle, (6, 7));
    assert_eq!(Agreement::rate(a.vle), 6.0 / 7.0);
    assert!(Agreement::rate((0, 0)).is_nan());
    let line = serde_json::to_string(&records[0]).unwrap();
    assert!(line.contains("\"decision\":\"vle\"") && line.contains("\"start_seq\":0"), "{line}");
}

#[test]
fn the_decision_log_opens_in_a_run_directory_not_made_yet_and_appends_to_an_existing_one() {
    use std::io::Write;
    let root = std::env::temp_dir().join(format!("roved-router-log-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let log_path = root.join("runs").join("new-run").join("decisions.jsonl");
    {
        let mut log = open_decision_log(&log_path).expect("the run directory is made");
        writeln!(log, "first").unwrap();
    }
    {
        let mut log = open_decision_log(&log_path).expect("an existing log reopens");
        writeln!(log, "second").unwrap();
    }
    assert_eq!(std::fs::read_to_string(&log_path).unwrap(), "first\nsecond\n", "a resumed router appends");
    std::fs::remove_dir_all(&root).unwrap();
}
