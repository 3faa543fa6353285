use super::*;
use crate::ledger::Ledger;
use crate::store::{GtStore, Refusal, StoreLimits};
use crate::teacher::{ScriptedTeacher, TeacherLabel, TeacherParams};
use roved_proto::{OracleBackend, Preference, SegmentPair, SegmentRef, Transition};

fn teacher(preset: &str) -> ScriptedTeacher {
    ScriptedTeacher::new(TeacherParams::preset(preset).unwrap(), 7)
}

fn label(t: &ScriptedTeacher, id: u64, l: &[f32], r: &[f32], m: f64) -> TeacherLabel {
    t.label(id, l, r, m)
}

const P: fn(Preference) -> TeacherLabel = TeacherLabel::Prefer;

#[test]
fn oracle_prefers_the_larger_return() {
    let t = teacher("oracle");
    assert_eq!(label(&t, 0, &[1.0, 1.0], &[0.5, 2.0], 0.0), P(Preference::Right));
    assert_eq!(label(&t, 0, &[3.0, 1.0], &[0.5, 2.0], 0.0), P(Preference::Left));
    // B-Pref: a tie is not "right < left", so the left segment wins.
    assert_eq!(label(&t, 0, &[1.0], &[1.0], 100.0), P(Preference::Left));
}

#[test]
fn myopic_weights_late_steps_more() {
    // gamma = 0.9, H = 2: left = 10*0.9 + 0 = 9, right = 0*0.9 + 9.5 = 9.5.
    // Unweighted the left would win (10 > 9.5).
    let t = teacher("myopic");
    assert_eq!(label(&t, 0, &[10.0, 0.0], &[0.0, 9.5], 0.0), P(Preference::Right));
    assert_eq!(label(&teacher("oracle"), 0, &[10.0, 0.0], &[0.0, 9.5], 0.0), P(Preference::Left));
}

#[test]
fn skip_drops_pairs_below_the_margin() {
    // eps_skip = 0.1, margin 100 -> skip if max return <= 10.
    let t = teacher("skip");
    assert_eq!(label(&t, 0, &[5.0, 5.0], &[1.0, 2.0], 100.0), TeacherLabel::Skip);
    assert_eq!(label(&t, 0, &[5.0, 5.5], &[1.0, 2.0], 100.0), P(Preference::Left));
}

#[test]
fn equal_ties_close_returns() {
    // eps_equal = 0.1, margin 100 -> tie if |diff| < 10.
    let t = teacher("equal");
    assert_eq!(label(&t, 0, &[5.0], &[14.0], 100.0), P(Preference::Equal));
    assert_eq!(label(&t, 0, &[5.0], &[15.5], 100.0), P(Preference::Right));
}

#[test]
fn mistake_flips_about_one_in_ten() {
    let t = teacher("mistake");
    let flips = (0..4000).filter(|&id| label(&t, id, &[0.0], &[1.0], 0.0) == P(Preference::Left)).count();
    assert!((300..500).contains(&flips), "{flips} flips of 4000");
}

#[test]
fn noisy_follows_bradley_terry() {
    // beta = 1, returns differ by 1: P(right) = sigmoid(1) = 0.731.
    let t = teacher("noisy");
    let right = (0..4000).filter(|&id| label(&t, id, &[0.0], &[1.0], 0.0) == P(Preference::Right)).count();
    let p = right as f64 / 4000.0;
    assert!((p - 0.731).abs() < 0.03, "{p}");
}

#[test]
fn labels_are_deterministic_per_seed_and_pair() {
    let t = teacher("noisy");
    let a: Vec<_> = (0..50).map(|id| label(&t, id, &[0.0], &[0.3], 0.0)).collect();
    let b: Vec<_> = (0..50).rev().map(|id| label(&t, id, &[0.0], &[0.3], 0.0)).collect::<Vec<_>>().into_iter().rev().collect();
    assert_eq!(a, b);
    let other = ScriptedTeacher::new(TeacherParams::preset("noisy").unwrap(), 8);
    let c: Vec<_> = (0..50).map(|id| other.label(id, &[0.0], &[0.3], 0.0)).collect();
    assert_ne!(a, c);
}

#[test]
fn config_overrides_the_preset() {
    let c = roved_runtime::config::TeacherConfig { preset: "mistake".into(), eps_mistake: Some(0.3), ..Default::default() };
    let p = TeacherParams::from_config(&c).unwrap();
    assert_eq!((p.beta, p.eps_mistake), (-1.0, 0.3));
    let bad = roved_runtime::config::TeacherConfig { preset: "wise".into(), ..Default::default() };
    assert!(TeacherParams::from_config(&bad).unwrap_err().to_string().contains("\"wise\""));
}

/// One actor, runs of 1,000 steps.
const LIMITS: StoreLimits = StoreLimits { actors: 1, horizon: 1000 };

fn stream(n: u64) -> TransitionBatch {
    steps(0..n)
}

fn steps(seqs: std::ops::Range<u64>) -> TransitionBatch {
    TransitionBatch {
        actor: 0,
        transitions: seqs
            .map(|seq| Transition { seq, episode: seq / 10, t: (seq % 10) as u32, truncated: seq % 10 == 9, gt_reward: seq as f32, ..Default::default() })
            .collect(),
        learner_epoch: 0,
    }
}

fn pairs(from: u64, n: u64) -> Vec<SegmentPair> {
    (from..from + n)
        .map(|i| SegmentPair {
            pair_id: i,
            left: SegmentRef { actor: 0, start_seq: i % 50, len: 5 },
            right: SegmentRef { actor: 0, start_seq: (i * 7) % 50, len: 5 },
        })
        .collect()
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("roved-oracle-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d.join("ledger.jsonl")
}

#[test]
fn budget_is_never_exceeded_even_across_a_restart() {
    let path = tmp("budget");
    let mut g = Gateway::new(teacher("oracle"), Ledger::open(&path).unwrap(), GtStore::new(LIMITS), 25, 5, 0.1);
    g.observe(&stream(60)).unwrap();
    let Answered { reply, fresh, .. } = g.answer(&OracleRequest { request_id: 0, pairs: pairs(0, 20) }).unwrap();
    assert_eq!((reply.used, fresh.len()), (20, 20));
    assert!(reply.answers.iter().all(|a| matches!(a.outcome, OracleOutcome::Answered(_))));
    // Right-hand rewards are the step numbers: pair 1 compares 1..6 with 7..12.
    assert_eq!(reply.answers[1].outcome, OracleOutcome::Answered(Preference::Right));
    drop(g);

    // Restart: the ledger still holds 20; only 5 more may be asked.
    let mut g = Gateway::new(teacher("oracle"), Ledger::open(&path).unwrap(), GtStore::new(LIMITS), 25, 5, 0.1);
    g.observe(&stream(60)).unwrap();
    assert_eq!(g.used(), 20);
    let Answered { reply, fresh, .. } = g.answer(&OracleRequest { request_id: 1, pairs: pairs(20, 10) }).unwrap();
    assert_eq!(reply.used, 25);
    let refused = reply.answers.iter().filter(|a| a.outcome == OracleOutcome::RefusedOverBudget).count();
    assert_eq!((refused, fresh.len()), (5, 10));
    // A query already made is answered from the ledger, free of charge.
    let Answered { reply: again, fresh, .. } = g.answer(&OracleRequest { request_id: 2, pairs: pairs(0, 3) }).unwrap();
    assert_eq!((again.used, fresh.len()), (25, 0));
    assert!(again.answers.iter().all(|a| matches!(a.outcome, OracleOutcome::Answered(_))));
    let lines = std::fs::read_to_string(&path).unwrap().lines().count();
    assert_eq!(lines, 25);
}

#[test]
fn unknown_segments_are_unavailable_and_free() {
    let mut g = Gateway::new(teacher("oracle"), Ledger::open(&tmp("unavail")).unwrap(), GtStore::new(LIMITS), 10, 5, 0.1);
    g.observe(&stream(20)).unwrap();
    let p = SegmentPair { pair_id: 0, left: SegmentRef { actor: 0, start_seq: 18, len: 5 }, right: SegmentRef { actor: 3, start_seq: 0, len: 5 } };
    let reply = g.answer(&OracleRequest { request_id: 0, pairs: vec![p] }).unwrap().reply;
    assert_eq!(reply.answers[0].outcome, OracleOutcome::Unavailable);
    assert_eq!(reply.used, 0);
}

#[test]
fn a_corrupt_ledger_stops_with_its_path() {
    let path = tmp("corrupt");
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(&path, "{not json\n").unwrap();
    let e = Ledger::open(&path).err().unwrap().to_string();
    assert!(e.contains(&path.display().to_string()) && e.contains("line 1"), "{e}");
}

#[test]
fn ground_truth_survives_a_restart() {
    let dir = tmp("gt").parent().unwrap().join("gt");
    let seg = SegmentRef { actor: 0, start_seq: 40, len: 5 };
    {
        let mut s = GtStore::open(&dir, LIMITS).unwrap();
        s.observe(&stream(50)).unwrap();
        assert_eq!(s.segment(&seg), Some(vec![40.0, 41.0, 42.0, 43.0, 44.0]));
    }
    let s = GtStore::open(&dir, LIMITS).unwrap();
    assert_eq!(s.segment(&seg), Some(vec![40.0, 41.0, 42.0, 43.0, 44.0]));
    assert_eq!(s.segment(&SegmentRef { start_seq: 48, ..seg }), None, "steps 50.. were never seen");
}

#[test]
fn the_ground_truth_is_free_and_unknown_or_hostile_segments_have_none() {
    let path = tmp("truth");
    let mut g = Gateway::new(teacher("oracle"), Ledger::open(&path).unwrap(), GtStore::new(LIMITS), 3, 5, 0.1);
    g.observe(&stream(60)).unwrap();
    let mut ps = pairs(0, 2);
    ps.push(SegmentPair { pair_id: 9, left: SegmentRef { actor: 0, start_seq: u64::MAX, len: 5 }, right: ps[0].right });
    ps.push(SegmentPair { pair_id: 10, left: SegmentRef { actor: 3, start_seq: 0, len: 5 }, right: ps[0].right });
    let t = g.truth(&roved_proto::TruthRequest { pairs: ps.clone() });
    // Rewards are the step numbers: pair 0 is steps 0..5 against 0..5
    // (10 each), pair 1 steps 1..6 (15) against 7..12 (45).
    assert_eq!(t.returns[0], Some([10.0, 10.0]));
    assert_eq!(t.returns[1], Some([15.0, 45.0]));
    assert_eq!(&t.returns[2..], &[None, None], "a far-future step and an unknown actor");
    assert_eq!(g.used(), 0, "never charged");
    assert_eq!(std::fs::read_to_string(&path).unwrap_or_default().lines().count(), 0, "never in the ledger");
    let many = roved_proto::TruthRequest { pairs: vec![ps[0]; MAX_TRUTH_PAIRS + 5] };
    assert_eq!(g.truth(&many).returns.len(), MAX_TRUTH_PAIRS);
}

fn pair(id: u64, left: u64, right: u64) -> SegmentPair {
    SegmentPair { pair_id: id, left: SegmentRef { actor: 0, start_seq: left, len: 5 }, right: SegmentRef { actor: 0, start_seq: right, len: 5 } }
}

#[test]
fn a_pair_named_twice_in_one_request_is_answered_and_charged_once() {
    let path = tmp("dup");
    let mut g = Gateway::new(teacher("oracle"), Ledger::open(&path).unwrap(), GtStore::new(LIMITS), 10, 5, 0.1);
    g.observe(&stream(60)).unwrap();
    // The same id twice, and the same comparison under a new id with its
    // sides swapped.
    let req = OracleRequest { request_id: 0, pairs: vec![pair(1, 0, 20), pair(1, 0, 20), pair(2, 20, 0), pair(3, 5, 30)] };
    let a = g.answer(&req).unwrap();
    assert_eq!(a.reply.used, 2);
    assert_eq!(a.reply.answers.iter().map(|x| x.pair_id).collect::<Vec<_>>(), vec![1, 3]);
    assert_eq!(a.dropped, vec![(1, "duplicate_pair"), (2, "duplicate_pair")]);
    assert_eq!(std::fs::read_to_string(&path).unwrap().lines().count(), 2);
}

#[test]
fn the_same_comparison_asked_again_under_a_new_id_or_swapped_is_free() {
    let path = tmp("again");
    let mut g = Gateway::new(teacher("oracle"), Ledger::open(&path).unwrap(), GtStore::new(LIMITS), 10, 5, 0.1);
    g.observe(&stream(60)).unwrap();
    let first = g.answer(&OracleRequest { request_id: 0, pairs: vec![pair(1, 0, 20)] }).unwrap();
    assert_eq!(first.reply.answers[0].outcome, OracleOutcome::Answered(Preference::Right));
    for (id, left, right, want) in [(7, 0, 20, Preference::Right), (8, 20, 0, Preference::Left)] {
        let again = g.answer(&OracleRequest { request_id: id, pairs: vec![pair(id, left, right)] }).unwrap();
        assert_eq!(again.reply.used, 1, "never charged again");
        assert!(again.fresh.is_empty());
        let outcomes: Vec<_> = again.reply.answers.iter().map(|a| (a.pair_id, a.outcome)).collect();
        assert_eq!(outcomes, vec![(id, OracleOutcome::Answered(want))], "the recorded answer, sides as asked");
    }
}

#[test]
fn segments_of_another_length_are_dropped_and_free() {
    let mut g = Gateway::new(teacher("oracle"), Ledger::open(&tmp("len")).unwrap(), GtStore::new(LIMITS), 10, 5, 0.1);
    g.observe(&stream(60)).unwrap();
    let mut long = pair(1, 0, 20);
    long.right.len = 1;
    let a = g.answer(&OracleRequest { request_id: 0, pairs: vec![long] }).unwrap();
    assert_eq!((a.reply.used, a.reply.answers.len()), (0, 0));
    assert_eq!(a.dropped, vec![(1, "segment_length")]);
}

#[test]
fn a_second_gateway_cannot_open_a_held_ledger() {
    let path = tmp("lock");
    let held = Ledger::open(&path).unwrap();
    let e = Ledger::open(&path).err().expect("refused").to_string();
    assert!(e.contains(&path.display().to_string()) && e.contains("another oracle gateway"), "{e}");
    drop(held);
    Ledger::open(&path).expect("free again once the first is closed");
}

#[test]
fn a_batch_from_an_unknown_actor_or_beyond_the_horizon_is_refused_whole() {
    let mut s = GtStore::new(LIMITS);
    let mut far = steps(0..10);
    far.transitions[9].seq = u64::MAX;
    assert_eq!(s.observe(&far), Err(Refusal::SeqBeyondHorizon));
    assert_eq!(s.segment(&SegmentRef { actor: 0, start_seq: 0, len: 5 }), None, "nothing of it stored");
    let mut stranger = steps(0..10);
    stranger.actor = 7;
    assert_eq!(s.observe(&stranger), Err(Refusal::UnknownActor));
    assert_eq!(s.observe(&steps(990..1000)), Ok(()), "the last steps of the run are fine");
}

#[test]
fn steps_an_actor_sent_for_an_older_learner_do_not_overwrite_the_new_actors() {
    let mut s = GtStore::new(LIMITS);
    let stamped = |seqs, epoch, reward: f32| {
        let mut b = TransitionBatch { learner_epoch: epoch, ..steps(seqs) };
        b.transitions.iter_mut().for_each(|t| t.gt_reward = reward);
        b
    };
    s.observe(&stamped(0..10, 100, 1.0)).unwrap();
    // A new learner resumed at step 5: its actor takes steps 5.. again.
    s.observe(&stamped(5..10, 200, 2.0)).unwrap();
    // The old actor's last batch arrives late.
    assert_eq!(s.observe(&stamped(8..10, 100, 9.0)), Err(Refusal::StaleEpoch));
    // A hostile batch naming a learner from the far future would make
    // every real batch stale after it: refused.
    assert_eq!(s.observe(&stamped(8..10, u64::MAX, 9.0)), Err(Refusal::EpochFromTheFuture));
    s.observe(&stamped(8..10, 200, 2.0)).unwrap();
    assert_eq!(s.segment(&SegmentRef { actor: 0, start_seq: 3, len: 7 }), Some(vec![1.0, 1.0, 2.0, 2.0, 2.0, 2.0, 2.0]));
}

#[test]
fn after_a_restart_steps_never_seen_stay_unknown() {
    let dir = tmp("gaps").parent().unwrap().join("gt");
    {
        let mut s = GtStore::open(&dir, LIMITS).unwrap();
        s.observe(&steps(0..20)).unwrap();
        s.observe(&steps(30..50)).unwrap();
    }
    let s = GtStore::open(&dir, LIMITS).unwrap();
    assert_eq!(s.segment(&SegmentRef { actor: 0, start_seq: 10, len: 5 }), Some(vec![10.0, 11.0, 12.0, 13.0, 14.0]));
    assert_eq!(s.segment(&SegmentRef { actor: 0, start_seq: 18, len: 5 }), None, "steps 20..30 were never seen: not zeros");
    assert_eq!(s.segment(&SegmentRef { actor: 0, start_seq: 30, len: 5 }), Some(vec![30.0, 31.0, 32.0, 33.0, 34.0]));
}

/// What an actor's log answers for `asked`: step `seq` earned `seq`, up
/// to step `held` (exclusive).
fn actor_log(asked: &GtLogRequest, held: u64) -> GtLogReply {
    let rewards = (asked.from_seq..asked.from_seq + u64::from(asked.len)).map(|s| (s < held).then_some(s as f32)).collect();
    GtLogReply { actor: 0, from_seq: asked.from_seq, rewards }
}

#[test]
fn steps_missed_while_down_are_fetched_from_the_actors_log_and_then_answered() {
    let path = tmp("fetch");
    let mut g = Gateway::new(teacher("oracle"), Ledger::open(&path).unwrap(), GtStore::new(LIMITS), 10, 5, 0.1);
    g.observe(&steps(0..20)).unwrap();
    g.observe(&steps(40..60)).unwrap();
    // Two pairs need steps 18..25 and 22..27 (merged), one is all known.
    let req = OracleRequest { request_id: 0, pairs: vec![pair(0, 18, 0), pair(1, 22, 5), pair(2, 40, 50)] };
    let wanted = g.missing(&req);
    assert_eq!(wanted, vec![(0, GtLogRequest { from_seq: 20, len: 7 })]);
    // An answer for other steps, or with a non-finite reward, is refused.
    let (_, asked) = &wanted[0];
    assert_eq!(g.fill(0, asked, &GtLogReply { from_seq: 21, ..actor_log(asked, 100) }), Err(Refusal::ReplyMismatch));
    let mut nan = actor_log(asked, 100);
    nan.rewards[0] = Some(f32::NAN);
    assert_eq!(g.fill(0, asked, &nan), Err(Refusal::NonFiniteReward));
    assert_eq!(g.fill(3, asked, &actor_log(asked, 100)), Err(Refusal::UnknownActor));
    // The actor holds steps up to 25 only: pair 0 is answered, pair 1 not.
    assert_eq!(g.fill(0, asked, &actor_log(asked, 25)), Ok(5));
    let reply = g.answer(&req).unwrap().reply;
    assert!(matches!(reply.answers[0].outcome, OracleOutcome::Answered(_)));
    assert_eq!(reply.answers[1].outcome, OracleOutcome::Unavailable);
    assert_eq!(reply.used, 2);
    assert_eq!(g.missing(&req), vec![(0, GtLogRequest { from_seq: 25, len: 2 })], "only what is still unknown");
    // Restarted with nothing seen: the pairs in the ledger need no steps.
    drop(g);
    let g = Gateway::new(teacher("oracle"), Ledger::open(&path).unwrap(), GtStore::new(LIMITS), 10, 5, 0.1);
    assert_eq!(g.missing(&req), vec![(0, GtLogRequest { from_seq: 5, len: 5 }), (0, GtLogRequest { from_seq: 22, len: 5 })]);
}

#[test]
fn a_fetch_never_overwrites_a_step_seen_and_far_or_foreign_segments_cause_none() {
    let mut g = Gateway::new(teacher("oracle"), Ledger::open(&tmp("fetch-seen")).unwrap(), GtStore::new(LIMITS), 10, 5, 0.1);
    g.observe(&steps(0..12)).unwrap();
    let asked = GtLogRequest { from_seq: 10, len: 4 };
    let forged = GtLogReply { actor: 0, from_seq: 10, rewards: vec![Some(-1.0); 4] };
    assert_eq!(g.fill(0, &asked, &forged), Ok(2), "only steps 12, 13");
    // Steps 5..10 and 9..14: 35, and 9 + 10 + 11 - 1 - 1.
    assert_eq!(g.truth(&TruthRequest { pairs: vec![pair(0, 5, 9)] }).returns, vec![Some([35.0, 28.0])]);
    let req = OracleRequest { request_id: 0, pairs: vec![pair(0, 5, 9)] };
    assert!(g.missing(&req).is_empty());
    // Far-away or oversized pairs cause no fetch.
    let far = OracleRequest {
        request_id: 1,
        pairs: vec![pair(1, 999, 0), SegmentPair { pair_id: 2, left: SegmentRef { actor: 9, start_seq: 0, len: 5 }, ..pair(2, 0, 0) }],
    };
    assert!(g.missing(&far).is_empty());
}

#[test]
fn a_comparison_whose_steps_now_hold_other_contents_is_a_new_query() {
    // A resumed learner's new actor takes steps 0.. again with new rewards.
    let path = tmp("contents");
    let mut g = Gateway::new(teacher("oracle"), Ledger::open(&path).unwrap(), GtStore::new(LIMITS), 10, 5, 0.1);
    g.observe(&steps(0..20)).unwrap();
    let req = OracleRequest { request_id: 0, pairs: vec![pair(0, 0, 10)] };
    assert_eq!(g.answer(&req).unwrap().reply.answers[0].outcome, OracleOutcome::Answered(Preference::Right));
    let mut again = steps(0..10);
    for t in &mut again.transitions {
        t.gt_reward = 100.0;
    }
    g.observe(&again).unwrap();
    let Answered { reply, fresh, .. } = g.answer(&OracleRequest { request_id: 1, ..req.clone() }).unwrap();
    assert_eq!((reply.answers[0].outcome, reply.used, fresh.len()), (OracleOutcome::Answered(Preference::Left), 2, 1), "judged anew, charged once");
    // Asked again, either way round, on the same contents: free.
    let swapped = OracleRequest { request_id: 2, pairs: vec![pair(7, 10, 0)] };
    let Answered { reply, fresh, .. } = g.answer(&swapped).unwrap();
    assert_eq!((reply.answers[0].outcome, reply.used, fresh.len()), (OracleOutcome::Answered(Preference::Right), 2, 0));
    drop(g);
    // The ledger keeps the latest judgement across a restart.
    let mut g = Gateway::new(teacher("oracle"), Ledger::open(&path).unwrap(), GtStore::new(LIMITS), 10, 5, 0.1);
    g.observe(&again).unwrap();
    g.observe(&steps(10..20)).unwrap();
    assert_eq!(
        g.answer(&OracleRequest { request_id: 3, ..req }).unwrap().reply,
        OracleReply {
            request_id: 3,
            backend: OracleBackend::Scripted,
            answers: vec![OracleAnswer { pair_id: 0, outcome: OracleOutcome::Answered(Preference::Left) }],
            used: 2,
            budget: 10,
            exhausted: false,
        }
    );
}

/// Records `outcomes` for `plan`'s asks in order, then builds the reply.
fn judged(g: &mut Gateway, plan: Plan, outcomes: &[OracleOutcome]) -> Answered {
    let judged: Vec<_> = plan.asks.iter().zip(outcomes.iter().copied()).collect();
    let recorded = g.record(plan.request_id, &judged).unwrap();
    g.commit(plan, recorded.into_iter().map(Some).collect())
}

#[test]
fn an_answer_is_charged_when_it_comes_so_a_gateway_that_dies_before_the_rest_of_its_request_is_judged_never_asks_it_again() {
    let path = tmp("charged-on-arrival");
    let mut g = Gateway::new(teacher("oracle"), Ledger::open(&path).unwrap(), GtStore::new(LIMITS), 10, 5, 0.1);
    g.observe(&stream(60)).unwrap();
    let plan = g.plan(&OracleRequest { request_id: 0, pairs: pairs(0, 3) });
    assert_eq!(plan.asks.len(), 3);
    // The first answer comes; the other two are still being judged when
    // the gateway dies (no commit, no reply).
    g.record(0, &[(&plan.asks[0], OracleOutcome::Answered(Preference::Right))]).unwrap();
    g.record(0, &[(&plan.asks[1], OracleOutcome::Unavailable)]).unwrap();
    assert_eq!(g.used(), 1, "charged before the request is answered");
    drop((plan, g));

    let mut g = Gateway::new(teacher("oracle"), Ledger::open(&path).unwrap(), GtStore::new(LIMITS), 10, 5, 0.1);
    g.observe(&stream(60)).unwrap();
    assert_eq!(g.used(), 1, "the answer survived the crash in the ledger");
    let plan = g.plan(&OracleRequest { request_id: 1, pairs: pairs(0, 3) });
    assert_eq!(plan.asks.iter().map(|a| a.pair_id).collect::<Vec<_>>(), vec![1, 2], "the answered pair is not asked again");
    let a = judged(&mut g, plan, &[OracleOutcome::Answered(Preference::Left); 2]);
    assert_eq!(a.reply.answers[0].outcome, OracleOutcome::Answered(Preference::Right), "from the ledger");
    assert_eq!((a.reply.used, a.fresh.len()), (3, 2));
}

#[test]
fn an_image_oracle_is_asked_with_each_segments_last_frame_and_a_pair_without_frames_is_unavailable_unpaid() {
    use crate::frames::{FrameLimits, FrameStore};
    use roved_proto::{Doubles, FrameState, StateBatch};
    let frames = FrameStore::new(FrameLimits { actors: 1, horizon: 1000, state_len: 1, scene_len: 1, window: 1000 });
    let mut g = Gateway::new(teacher("oracle"), Ledger::open(&tmp("frames")).unwrap(), GtStore::new(LIMITS), 10, 5, 0.1).with_image_oracle(
        Backend::Scripted(teacher("oracle")),
        frames,
        1,
    );
    g.observe(&stream(50)).unwrap();
    // States of steps 0..30 only.
    let states = StateBatch {
        actor: 0,
        episode: 0,
        scene: Doubles(vec![9.0]),
        frames: (0..30).map(|s| FrameState { seq: s, state: Doubles(vec![s as f64]) }).collect(),
        learner_epoch: 0,
    };
    g.observe_states(&states).unwrap();
    let seen = SegmentPair { pair_id: 0, left: SegmentRef { actor: 0, start_seq: 20, len: 5 }, right: SegmentRef { actor: 0, start_seq: 3, len: 5 } };
    let unseen = SegmentPair { pair_id: 1, left: SegmentRef { actor: 0, start_seq: 10, len: 5 }, right: SegmentRef { actor: 0, start_seq: 40, len: 5 } };
    let plan = g.plan(&OracleRequest { request_id: 0, pairs: vec![seen, unseen] });
    assert_eq!(plan.asks.len(), 1);
    let f = plan.asks[0].frames.as_ref().unwrap();
    assert_eq!(
        (f[0][0].state.as_slice(), f[1][0].state.as_slice(), f[0][0].scene.as_slice()),
        (&[24.0][..], &[7.0][..], &[9.0][..]),
        "the last step of each side"
    );
    let a = judged(&mut g, plan, &[OracleOutcome::Answered(Preference::Left)]);
    assert_eq!(a.reply.answers.iter().map(|a| a.outcome).collect::<Vec<_>>(), vec![OracleOutcome::Answered(Preference::Left), OracleOutcome::Unavailable]);
    assert_eq!(a.reply.used, 1, "the pair without frames is free");
    let bad = StateBatch { scene: Doubles(vec![1.0, 2.0]), ..states };
    assert_eq!(g.observe_states(&bad), Err(crate::frames::StateRefusal::WrongSceneSize));
}

#[test]
fn a_pair_asked_again_while_it_is_being_judged_is_neither_judged_nor_charged_twice_and_in_flight_asks_count_against_the_budget() {
    let mut g = Gateway::new(teacher("oracle"), Ledger::open(&tmp("inflight")).unwrap(), GtStore::new(LIMITS), 3, 5, 0.1);
    g.observe(&stream(50)).unwrap();
    let first = g.plan(&OracleRequest { request_id: 0, pairs: pairs(0, 2) });
    assert_eq!(first.asks.len(), 2);
    // The router gave up waiting and asks the same pairs and one more.
    let again = g.plan(&OracleRequest { request_id: 1, pairs: pairs(0, 3) });
    assert_eq!(again.asks.iter().map(|a| a.pair_id).collect::<Vec<_>>(), vec![2], "only the new pair");
    let over = g.plan(&OracleRequest { request_id: 2, pairs: pairs(3, 1) });
    assert!(over.asks.is_empty(), "3 in flight of a budget of 3");
    let a = judged(&mut g, first, &[OracleOutcome::Answered(Preference::Left); 2]);
    assert_eq!(a.reply.used, 2);
    let b = judged(&mut g, again, &[OracleOutcome::Answered(Preference::Right)]);
    assert_eq!(b.reply.answers.iter().map(|a| a.outcome).collect::<Vec<_>>()[..2], [OracleOutcome::Unavailable, OracleOutcome::Unavailable]);
    assert_eq!(b.reply.used, 3, "each comparison charged once");
    judged(&mut g, over, &[]);
    let later = g.answer(&OracleRequest { request_id: 3, pairs: pairs(0, 2) }).unwrap();
    assert!(later.reply.answers.iter().all(|a| a.outcome == OracleOutcome::Answered(Preference::Left)), "answered from the ledger");
    assert_eq!(later.reply.used, 3);
}

#[test]
fn every_exported_figure_is_one_the_gateway_reports_and_the_table_registers() {
    let g = Gateway::new(teacher("oracle"), Ledger::open(&tmp("exports")).unwrap(), GtStore::new(LIMITS), 10, 5, 0.1);
    let figures = g.figures();
    for e in EXPORTS {
        assert!(figures.iter().any(|(n, _)| n == e.figure), "{} is exported but the gateway has no such figure", e.figure);
    }
    let m = roved_runtime::metrics::Metrics::new("oracle");
    let mut export = roved_runtime::metrics::FigureExport::new(&m, EXPORTS).unwrap();
    export.update(&figures);
    assert!(m.render().contains("roved_oracle_exhausted{service=\"oracle\"} 0"), "{}", m.render());
}
