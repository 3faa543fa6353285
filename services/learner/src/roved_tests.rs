//! ROVED driven to its end in the learner, with the router's own plan
//! standing in for the router and a scripted oracle that prefers the
//! later segment.

use crate::learner::{Learner, Work};
use crate::testing::{figure, steps, tiny_config};
use rand::SeedableRng;
use roved_proto::{FrameEmbeddings, LabelBatch, LabelRequest, OracleAnswer, OracleBackend, OracleOutcome, OracleReply, Preference};
use roved_router::{OracleState, Plan, Rule};
use roved_runtime::config::{Method, RunConfig, Selection};

fn cfg(method: Method) -> RunConfig {
    let mut c = tiny_config(method);
    c.vle.replicas = 1;
    c.adapt.hidden = 8;
    c.adapt.out = 4;
    c.adapt.invdyn_hidden = 4;
    c.adapt.steps_per_round = 5;
    c.adapt.pair_batch = 4;
    c.adapt.invdyn_batch = 16;
    c
}

/// Frame embeddings (dim 4) of steps `from..to`: the progress in an
/// episode in the first coordinate.
fn frames(from: u64, to: u64) -> FrameEmbeddings {
    let seqs: Vec<u64> = (from..to).collect();
    let data = seqs.iter().flat_map(|&s| [(s % 50) as f32 / 50.0, 1.0, 0.5, -0.5]).collect();
    FrameEmbeddings { job_id: 0, actor: 0, seqs, dim: 4, data: roved_proto::Floats(data), replica: "r".into(), backbone: "test".into(), learner_epoch: 0 }
}

/// The oracle: the later segment of the two wins.
fn oracle(req: &roved_proto::OracleRequest, used: u64) -> OracleReply {
    let answers = req
        .pairs
        .iter()
        .map(|p| {
            let pref = if p.right.start_seq % 50 > p.left.start_seq % 50 { Preference::Right } else { Preference::Left };
            OracleAnswer { pair_id: p.pair_id, outcome: OracleOutcome::Answered(pref) }
        })
        .collect();
    OracleReply { request_id: req.request_id, backend: OracleBackend::Scripted, answers, used: used + req.pairs.len() as u64, budget: 30, exhausted: false }
}

struct Run {
    rounds: Vec<(LabelRequest, Plan, LabelBatch)>,
}

fn drive(l: &mut Learner, rule: &Rule) -> Run {
    drive_withholding(l, rule, 0..0)
}

/// [`drive`], with the frames of the steps in `withheld` never embedded.
fn drive_withholding(l: &mut Learner, rule: &Rule, withheld: std::ops::Range<u64>) -> Run {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let (mut used, mut rounds) = (0, Vec::new());
    loop {
        match l.poll().unwrap() {
            Work::Finished => return Run { rounds },
            Work::Idle => {
                let r = l.received();
                let to = (r + 37).min(l.allowed_env_steps()).min(1000);
                l.add_transitions(&steps(r, to)).unwrap();
                for (from, to) in [(r, to.min(withheld.start)), (r.max(withheld.end), to)] {
                    if from < to {
                        l.add_embeddings(&frames(from, to));
                    }
                }
            }
            Work::Query(req) => {
                let plan = Plan::decide(&req, rule, Some(30 - used), &mut rng).unwrap();
                let oreq = plan.oracle_request();
                let reply = (!oreq.pairs.is_empty()).then(|| oracle(&oreq, used));
                used = reply.as_ref().map_or(used, |r| r.used);
                let batch = plan.labels(reply.as_ref(), OracleState { used, budget: 30, exhausted: false });
                assert!(l.apply_labels(&batch).unwrap().is_some());
                rounds.push((req, plan, batch));
            }
            Work::Stepped { .. } => {}
        }
    }
}

const RULE: Rule = Rule { oracle_fraction: 0.25, selection: Selection::LargestLoss, random_oracle: false };

#[test]
fn roved_labels_rounds_with_the_vle_sends_at_most_a_quarter_to_the_oracle_and_trains_the_adapters() {
    let mut l = Learner::new(&cfg(Method::Roved), 3, 2).unwrap();
    assert!(l.needs_instruction());
    assert!(l.set_instruction(vec![f32::NAN; 4], "test").is_err());
    assert!(l.set_instruction(vec![0.5; crate::roved::MAX_EMBED_DIM + 1], "test").is_err(), "a hostile size makes no adapters");
    l.set_instruction(vec![1.0, 0.0, 0.0, 0.0], "test").unwrap();
    let run = drive(&mut l, &RULE);
    // Rounds at 200 (oracle only, 10 pairs), 500 and 800 (8 VLE pairs each).
    assert_eq!(run.rounds.len(), 3);
    let (first, first_plan, _) = &run.rounds[0];
    assert!(first.filter.is_none());
    assert_eq!(first_plan.count(roved_router::Decision::Oracle), 10);
    for (req, plan, batch) in &run.rounds[1..] {
        let f = req.filter.as_ref().expect("later rounds carry evidence");
        assert_eq!((req.pairs.len(), f.pairs.len()), (8, 8));
        assert!(plan.count(roved_router::Decision::Oracle) <= 2, "at most 0.25 N");
        assert_eq!(batch.labels.len(), 8);
        for e in &f.pairs {
            assert_eq!(e.loss, roved_pref::filter::loss(e.vle_label, e.p_right));
        }
    }
    // Every pair of a round is in the buffer: 10 + 8 + 8.
    assert_eq!(l.prefs().len(), 26);
    let c = *l.roved().counts();
    assert_eq!(c.trusted + c.flipped + c.uncertain + c.oracle, 16);
    assert_eq!(c.rejected_labels, 0);
    assert!(l.feedback().oracle_used() <= 10 + 4);
    // Every VLE pair was judged with the last round's thresholds.
    assert_eq!(c.buffer_trusted + c.buffer_flipped + c.buffer_uncertain, 16 - c.oracle);
    assert_eq!(l.prefs().active(), 26 - c.buffer_uncertain as usize);
    // Three rounds of 5 adapter steps.
    assert_eq!(l.roved().adapters().unwrap().steps(), 15);
    assert!(c.last_adapt.invdyn_loss > 0.0 && c.last_adapt.pref_loss > 0.0);
    assert_eq!(figure(&l, "frame_wait_timeouts"), 0.0, "every frame came");
}

#[test]
fn rounds_whose_frames_never_come_start_after_the_drain_timeout_among_the_embedded_steps_and_are_counted() {
    let mut c = cfg(Method::Roved);
    c.vle.drain_timeout_s = 0.0;
    let mut l = Learner::new(&c, 3, 2).unwrap();
    l.set_instruction(vec![1.0, 0.0, 0.0, 0.0], "test").unwrap();
    let run = drive_withholding(&mut l, &RULE, 150..160);
    assert_eq!(run.rounds.len(), 3, "no round is skipped");
    assert_eq!(l.missing_embeddings(), 10);
    assert_eq!(figure(&l, "frame_wait_timeouts"), 3.0, "each round began without steps 150..160's frames");
    for (req, _, _) in &run.rounds[1..] {
        for p in &req.pairs {
            for s in [&p.left, &p.right] {
                assert!(s.start_seq + s.len as u64 <= 150 || s.start_seq >= 160, "a VLE pair holds an unembedded step: {s:?}");
            }
        }
    }
}

#[test]
fn a_label_contradicting_the_evidence_is_rejected() {
    let mut l = Learner::new(&cfg(Method::Roved), 3, 2).unwrap();
    l.set_instruction(vec![1.0, 0.0, 0.0, 0.0], "test").unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut used = 0;
    loop {
        match l.poll().unwrap() {
            Work::Idle => {
                let r = l.received();
                let to = (r + 37).min(l.allowed_env_steps());
                l.add_transitions(&steps(r, to)).unwrap();
                l.add_embeddings(&frames(r, to));
            }
            Work::Query(req) => {
                let plan = Plan::decide(&req, &RULE, None, &mut rng).unwrap();
                let oreq = plan.oracle_request();
                let reply = (!oreq.pairs.is_empty()).then(|| oracle(&oreq, used));
                used = reply.as_ref().map_or(used, |r| r.used);
                let mut batch = plan.labels(reply.as_ref(), OracleState { used, budget: 30, exhausted: false });
                if let Some(f) = &req.filter {
                    // A hostile router: a "trusted" label that is not the VLE's, and a pair twice.
                    let e = f.pairs[0];
                    batch.labels[0].source = roved_proto::LabelSource::Vle;
                    batch.labels[0].preference = Some(if e.vle_label == 1.0 { Preference::Left } else { Preference::Right });
                    batch.labels.push(batch.labels[1]);
                    l.apply_labels(&batch).unwrap();
                    assert_eq!(l.roved().counts().rejected_labels, 2);
                    assert_eq!(l.prefs().len(), 10 + 7);
                    return;
                }
                l.apply_labels(&batch).unwrap();
            }
            _ => {}
        }
    }
}

#[test]
fn residual_adapters_take_the_sentence_size_start_at_the_frozen_reward_and_train() {
    let mut c = cfg(Method::Roved);
    c.adapt.residual = true;
    let mut l = Learner::new(&c, 3, 2).unwrap();
    l.set_instruction(vec![1.0, 0.0, 0.0, 0.0], "test").unwrap();
    let shape = l.roved().adapters().unwrap().shape().clone();
    assert!(shape.residual);
    assert_eq!((shape.out, shape.image_dim), (4, 4), "adapt.out is the paper form's, not the residual one's");
    let f = frames(0, 20).data.0;
    let (adapted, frozen) = (l.roved().frame_rewards(&f).unwrap().unwrap(), roved_pref::vle::rewards(&f, &[1.0, 0.0, 0.0, 0.0]).unwrap());
    for (a, z) in adapted.iter().zip(&frozen) {
        assert!((a - z).abs() < 1e-6, "{adapted:?} vs frozen {frozen:?}");
    }
    let run = drive(&mut l, &RULE);
    assert_eq!(run.rounds.len(), 3);
    assert_eq!(l.roved().adapters().unwrap().steps(), 15);
}

#[test]
fn the_frozen_ablation_labels_with_eq_3_and_trains_no_adapters() {
    let mut l = Learner::new(&cfg(Method::RovedFrozen), 3, 2).unwrap();
    l.set_instruction(vec![1.0, 0.0, 0.0, 0.0], "test").unwrap();
    assert!(l.roved().adapters().is_none());
    let run = drive(&mut l, &RULE);
    assert_eq!(run.rounds.len(), 3);
    // Eq. 3 on these frames: the later segment has the larger return.
    for (req, _, _) in &run.rounds[1..] {
        for (p, e) in req.pairs.iter().zip(&req.filter.as_ref().unwrap().pairs) {
            let (a, b) = (p.left.start_seq % 50, p.right.start_seq % 50);
            let want = if b > a {
                1.0
            } else if b < a {
                0.0
            } else {
                0.5
            };
            assert_eq!(e.vle_label, want, "{p:?} {e:?}");
        }
    }
}

#[test]
fn vle_reward_trains_sac_on_the_cosine_reward_without_any_oracle() {
    let mut l = Learner::new(&cfg(Method::VleReward), 3, 2).unwrap();
    l.set_instruction(vec![1.0, 0.0, 0.0, 0.0], "test").unwrap();
    let run = drive(&mut l, &RULE);
    assert!(run.rounds.is_empty());
    assert_eq!(l.sac().updates(), 900);
    // A step's reward is the cosine of its frame with the sentence: (p, 1, .5, -.5) . (1, 0, 0, 0) / |.|.
    let r = l.vle_rewards(&[l.replay().slot_of(0, 25).unwrap()]).unwrap()[0];
    let want = 0.5 / (0.25f32 + 1.0 + 0.25 + 0.25).sqrt();
    assert!((r - want).abs() < 1e-5, "{r} vs {want}");
}

#[test]
fn the_roved_state_survives_a_checkpoint_and_adapters_transfer_to_another_run() {
    let c = cfg(Method::Roved);
    let mut l = Learner::new(&c, 3, 2).unwrap();
    l.set_instruction(vec![1.0, 0.0, 0.0, 0.0], "test").unwrap();
    drive(&mut l, &RULE);
    let dir = std::env::temp_dir().join(format!("roved-transfer-{}", std::process::id()));
    l.save_checkpoint(&dir.join("checkpoints").join("latest")).unwrap();
    l.save_weights(&dir.join("checkpoints").join("final")).unwrap();
    let mut back = Learner::new(&c, 3, 2).unwrap();
    back.set_instruction(vec![1.0, 0.0, 0.0, 0.0], "test").unwrap();
    back.load_checkpoint(&dir.join("checkpoints").join("latest")).unwrap();
    assert_eq!(back.roved().state, l.roved().state);
    assert_eq!(back.prefs().active(), l.prefs().active());
    let x = [0.3, 1.0, 0.5, -0.5];
    let ours = l.roved().frame_rewards(&x).unwrap();
    assert_eq!(back.roved().frame_rewards(&x).unwrap(), ours);

    // Transfer: a new run starts its adapters from this one's final weights.
    let mut t = cfg(Method::Roved);
    t.adapt.init_from = dir.display().to_string();
    let mut target = Learner::new(&t, 3, 2).unwrap();
    target.set_instruction(vec![1.0, 0.0, 0.0, 0.0], "test").unwrap();
    assert_eq!(target.roved().frame_rewards(&x).unwrap(), ours, "the source's adapters");
    let mut fresh = Learner::new(&cfg(Method::Roved), 3, 2).unwrap();
    fresh.set_instruction(vec![1.0, 0.0, 0.0, 0.0], "test").unwrap();
    assert_ne!(fresh.roved().frame_rewards(&x).unwrap(), ours, "random adapters differ");
    // A source of another backbone is refused, naming the file and the fix.
    let mut other = Learner::new(&t, 3, 2).unwrap();
    let e = other.set_instruction(vec![1.0, 0.0, 0.0, 0.0], "clip-rn50").unwrap_err().to_string();
    assert!(e.contains("adapt.init_from") && e.contains("adapters.json") && e.contains("\"clip-rn50\""), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_refit_trains_fresh_adapters_with_other_settings_on_the_oracle_pairs_and_can_leave_ties_out() {
    let c = cfg(Method::Roved);
    let mut l = Learner::new(&c, 3, 2).unwrap();
    l.set_instruction(vec![1.0, 0.0, 0.0, 0.0], "test").unwrap();
    drive(&mut l, &RULE);
    let pairs = l.roved().state.oracle_pairs.clone();
    assert!(pairs.len() >= 10, "the 10 initial oracle pairs and the rounds'");
    // Two of them answered "equal".
    for o in &mut l.roved.state.oracle_pairs[..2] {
        o.right_mass = 0.5;
    }
    let x = frames(0, 50).data.0;
    let run_rewards = l.roved().frame_rewards(&x).unwrap().unwrap();
    let mut adapt = c.adapt.clone();
    adapt.steps_per_round = 3;
    adapt.temperature = 10.0;
    let (n, stats) = l.refit_adapters(&adapt, 2, false).unwrap();
    assert_eq!(n, pairs.len(), "every oracle pair, ties included");
    let a = l.roved().adapters().unwrap();
    assert_eq!(a.steps(), 6, "fresh adapters: 2 rounds of 3 steps, not the run's 15 and more");
    assert!(stats.pref_loss > 0.0 && stats.invdyn_loss > 0.0, "{stats:?}");
    assert_ne!(l.roved().frame_rewards(&x).unwrap().unwrap(), run_rewards);
    assert_eq!(l.roved().adapt().temperature, 10.0, "the refit's settings are the run's from then on");

    let (n, _) = l.refit_adapters(&c.adapt, 1, true).unwrap();
    assert_eq!(n, pairs.len() - 2, "the two ties left out");
    assert!(l.roved().state.oracle_pairs.iter().all(|o| o.right_mass != 0.5));
    assert_eq!(l.roved().adapters().unwrap().steps(), 5);

    // A method without adapters has none to refit.
    let mut frozen = Learner::new(&cfg(Method::RovedFrozen), 3, 2).unwrap();
    frozen.set_instruction(vec![1.0, 0.0, 0.0, 0.0], "test").unwrap();
    let e = frozen.refit_adapters(&c.adapt, 1, false).unwrap_err().to_string();
    assert!(e.contains("no adapters"), "{e}");
}

#[test]
fn frame_embeddings_of_another_size_than_the_sentence_are_refused_and_the_run_goes_on() {
    let mut l = Learner::new(&cfg(Method::Roved), 3, 2).unwrap();
    l.set_instruction(vec![1.0, 0.0, 0.0, 0.0], "test").unwrap();
    l.add_transitions(&steps(0, 100)).unwrap();
    // A hostile labeller answers first, with 2-d embeddings.
    let two = FrameEmbeddings { dim: 2, data: roved_proto::Floats(vec![0.5; 200]), ..frames(0, 100) };
    l.add_embeddings(&two);
    assert_eq!((l.embeddings().counts().malformed, l.replay().embedded()), (1, 0), "the message counted, none stored");
    assert_eq!(l.replay().emb_dim(), 4, "the sentence fixed the size");
    l.add_embeddings(&frames(0, 100));
    assert_eq!(l.replay().embedded(), 100);
    // The run still goes to its end, every round labelled.
    let run = drive(&mut l, &RULE);
    assert_eq!(run.rounds.len(), 3);
}

#[test]
fn wrong_vle_labels_the_reward_model_does_not_fit_leave_training_when_it_refilters_during_the_update() {
    use crate::reward_model::{PreferenceBuffer, RewardEnsemble};
    use crate::roved::{Roved, VlePair};
    use rand::Rng;
    use roved_proto::SegmentRef;
    use roved_runtime::config::{AdaptConfig, ComputeSection, FilterConfig, RewardConfig};
    // 300 pairs whose truth is the sum of the first feature: 200 oracle
    // pairs and 100 VLE pairs, 30 of them with the wrong label.
    let (row, len) = (3usize, 5usize);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let mut prefs = PreferenceBuffer::new(row, len);
    let (mut vle, mut wrong) = (Vec::new(), std::collections::HashSet::new());
    for i in 0..300 {
        let l: Vec<f32> = (0..row * len).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let r: Vec<f32> = (0..row * len).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let ret = |s: &[f32]| s.chunks(row).map(|c| c[0]).sum::<f32>();
        let truth = if ret(&r) > ret(&l) { 1.0 } else { 0.0 };
        let label = if i >= 200 && i % 10 < 3 { 1.0 - truth } else { truth };
        if label != truth {
            wrong.insert(i);
        }
        if i >= 200 {
            let seg = SegmentRef { actor: 0, start_seq: i as u64, len: len as u32 };
            vle.push(VlePair { pref: i, left: seg, right: seg, label });
        }
        prefs.push(&l, &r, label);
    }
    let cfg = RewardConfig { hidden: 32, segment_len: len as u32, batch_size: 32, ..Default::default() };
    // (refilter_every, wrong labels still trained on, right labels trained on)
    let mut outcome = Vec::new();
    for every in [300, 20] {
        let mut roved = Roved::new(Method::Roved, &FilterConfig::default(), &AdaptConfig::default(), roved_vle::adapters::AdapterEngine::Fused);
        for v in &vle {
            roved.add_vle_pair(*v);
        }
        let mut p = prefs.clone();
        let mut ens = RewardEnsemble::new(&cfg, &ComputeSection::default(), row).unwrap();
        // Every label trained on as it came, as the first round's filtering
        // (rho = 0) leaves them.
        assert_eq!(p.active(), 300);
        roved.train_reward(&mut p, &mut ens, 300, every, &mut rng).unwrap();
        let trained_with =
            |wrong_one: bool| vle.iter().filter(|v| wrong.contains(&v.pref) == wrong_one && p.active[v.pref] && p.right_mass(v.pref) == v.label).count();
        outcome.push((every, trained_with(true), trained_with(false)));
    }
    let [(_, wrong_once, right_once), (_, wrong_refiltered, right_refiltered)] = outcome[..] else { unreachable!() };
    assert_eq!((wrong_once, right_once), (30, 70), "not re-filtered during the update: every label trained on as it came");
    assert!(wrong_refiltered <= 15, "re-filtered every 20 steps, at least half the wrong labels leave training (or are flipped): {outcome:?}");
    assert!(right_refiltered >= 60, "and most right ones stay: {outcome:?}");
}
