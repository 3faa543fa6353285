use super::*;
use std::fmt::Debug;

fn seg(start: u64) -> SegmentRef {
    SegmentRef { actor: 0, start_seq: start, len: 50 }
}

fn transition(seq: u64) -> Transition {
    Transition {
        seq,
        episode: 3,
        t: 7,
        obs: Floats(vec![0.5; 39]),
        action: Floats(vec![-1.0, 0.0, 1.0, 0.25]),
        next_obs: Floats(vec![0.25; 39]),
        terminated: false,
        truncated: true,
        gt_reward: 4.5,
        success: true,
    }
}

/// Decodes bytes and compares them with the value they were made from.
type Check<'a> = &'a dyn Fn(&[u8]) -> Result<(), DecodeError>;

/// Every message type, one value each.
fn check_all(mut f: impl FnMut(Vec<u8>, Check)) {
    fn case<T: serde::Serialize + serde::de::DeserializeOwned + PartialEq + Debug + 'static>(v: T, f: &mut dyn FnMut(Vec<u8>, Check)) {
        let bytes = encode(&v);
        let check = move |b: &[u8]| -> Result<(), DecodeError> {
            let back: T = decode(b)?;
            assert_eq!(back, v);
            Ok(())
        };
        f(bytes, &check);
    }
    let pair = SegmentPair { pair_id: 9, left: seg(0), right: seg(100) };
    case(TransitionBatch { actor: 1, transitions: vec![transition(0), Transition { gt_reward: -0.5, ..transition(1) }], learner_epoch: 0 }, &mut f);
    case(
        StateBatch {
            actor: 1,
            episode: 3,
            scene: Doubles(vec![1.0 / 3.0; 5]),
            frames: vec![FrameState { seq: 0, state: Doubles(vec![0.1, -2.5e-300, f64::MAX, 7.0]) }, FrameState { seq: 1, state: Doubles(vec![]) }],
            learner_epoch: 0,
        },
        &mut f,
    );
    case(
        FrameJob {
            job_id: 7,
            actor: 0,
            episode: 3,
            scene: Doubles(vec![0.5; 4]),
            frames: vec![FrameState { seq: 10, state: Doubles(vec![0.25; 3]) }, FrameState { seq: 11, state: Doubles(vec![]) }],
            learner_epoch: 0,
        },
        &mut f,
    );
    case(
        FrameEmbeddings {
            job_id: 7,
            actor: 0,
            seqs: vec![10, 11],
            dim: 2,
            data: Floats(vec![0.6, 0.8, 1.0, 0.0]),
            replica: "labeller-1".into(),
            backbone: "roved-cnn".into(),
            learner_epoch: 0,
        },
        &mut f,
    );
    case(EpisodeResult { actor: 0, episode: 2, env_steps: 1500, length: 500, gt_return: 812.5, success: true }, &mut f);
    case(EvalResult { actor: 0, env_steps: 10_000, policy_version: 4, episodes: 10, success_rate: 0.8, mean_return: 3000.0 }, &mut f);
    case(
        WeightSnapshot {
            kind: ModelKind::Policy,
            version: 12,
            env_steps: 5000,
            tensors: vec![NamedTensor { name: "l0.weight".into(), shape: vec![2, 3], data: Floats(vec![1., 2., 3., 4., 5., 6.]) }],
        },
        &mut f,
    );
    case(LabelRequest { request_id: 5, pairs: vec![pair, pair], filter: None }, &mut f);
    case(
        LabelRequest {
            request_id: 6,
            pairs: vec![pair],
            filter: Some(FilterEvidence {
                round: 2,
                thresholds: Thresholds { tau_lower: 1.5, tau_upper: 6.9, rho: 0.4, beta: 2.0, var: 0.1 },
                pairs: vec![PairEvidence { pair_id: 7, vle_returns: [1.0, 2.0], vle_label: 1.0, p_right: 0.25, loss: 1.386 }],
            }),
        },
        &mut f,
    );
    case(TruthRequest { pairs: vec![pair] }, &mut f);
    case(TruthReply { returns: vec![Some([1.0, 2.5]), None] }, &mut f);
    case(TextRequest { sentences: vec!["close the drawer".into()] }, &mut f);
    case(TextEmbeddings { dim: 2, data: Floats(vec![0.6, 0.8]), backbone: "roved".into() }, &mut f);
    case(
        LabelBatch {
            request_id: 5,
            labels: vec![
                Label {
                    pair_id: 9,
                    preference: Some(Preference::Right),
                    source: LabelSource::Oracle(OracleBackend::Scripted),
                    outcome: OracleOutcome::Answered(Preference::Right),
                },
                Label { pair_id: 10, preference: None, source: LabelSource::Oracle(OracleBackend::Scripted), outcome: OracleOutcome::RefusedOverBudget },
                Label { pair_id: 11, preference: Some(Preference::Left), source: LabelSource::VleFlipped, outcome: OracleOutcome::NotAsked },
            ],
            oracle_used: 250,
            oracle_budget: 2000,
            oracle_exhausted: true,
        },
        &mut f,
    );
    case(OracleRequest { request_id: 1, pairs: vec![pair] }, &mut f);
    case(
        OracleReply {
            request_id: 1,
            backend: OracleBackend::Gemini,
            answers: vec![
                OracleAnswer { pair_id: 9, outcome: OracleOutcome::Answered(Preference::Equal) },
                OracleAnswer { pair_id: 10, outcome: OracleOutcome::Unavailable },
            ],
            used: 1,
            budget: 10,
            exhausted: false,
        },
        &mut f,
    );
    case(ErrorReply { message: "bad".into() }, &mut f);
    case(RunControl { allowed_env_steps: 1500, start_seq: 0, start_episode: 0, stop: false, learner_epoch: 1 }, &mut f);
    case(Heartbeat { service: "learner".into(), instance: "a".into(), uptime_s: 1.5, figures: vec![("updates".into(), 3.0)], finished: false }, &mut f);
}

#[test]
fn every_message_round_trips() {
    let mut n = 0;
    check_all(|bytes, check| {
        check(&bytes).unwrap();
        n += 1;
    });
    assert_eq!(n, 19);
}

#[test]
fn every_truncation_is_an_error_not_a_panic() {
    check_all(|bytes, check| {
        for cut in 0..bytes.len() {
            let err = check(&bytes[..cut]).expect_err("a truncated message must not decode");
            assert!(matches!(err, DecodeError::Truncated | DecodeError::Malformed(_)), "cut at {cut}: {err:?}");
        }
    });
}

#[test]
fn truncation_is_reported_as_truncated() {
    let bytes = encode(&RunControl { allowed_env_steps: 1_000_000, start_seq: 5, start_episode: 1, stop: false, learner_epoch: 1 });
    assert_eq!(decode::<RunControl>(&bytes[..bytes.len() - 2]), Err(DecodeError::Truncated));
    assert_eq!(decode::<RunControl>(&[]), Err(DecodeError::Truncated));
}

#[test]
fn wrong_version_is_refused() {
    #[derive(serde::Serialize)]
    struct Old(u16, RunControl);
    let bytes = rmp_serde::to_vec(&Old(SCHEMA_VERSION + 1, RunControl { allowed_env_steps: 1, start_seq: 0, start_episode: 0, stop: false, learner_epoch: 1 }))
        .unwrap();
    assert_eq!(decode::<RunControl>(&bytes), Err(DecodeError::UnknownVersion { found: SCHEMA_VERSION + 1, expected: SCHEMA_VERSION }));
}

#[test]
fn oversized_input_is_refused_before_decoding() {
    let bytes = encode(&TransitionBatch { actor: 0, transitions: (0..20).map(transition).collect(), learner_epoch: 0 });
    assert_eq!(decode_with_limit::<TransitionBatch>(&bytes, 100), Err(DecodeError::TooLarge { size: bytes.len(), limit: 100 }));
    assert!(decode_with_limit::<TransitionBatch>(&bytes, bytes.len()).is_ok());
}

#[test]
fn wrong_type_and_garbage_are_malformed() {
    let bytes = encode(&RunControl { allowed_env_steps: 1, start_seq: 0, start_episode: 0, stop: true, learner_epoch: 1 });
    assert!(matches!(decode::<TransitionBatch>(&bytes), Err(DecodeError::Malformed(_))));
    let garbage: Vec<u8> = (0..255u8).map(|i| i.wrapping_mul(37)).collect();
    assert!(decode::<TransitionBatch>(&garbage).is_err());
    let mut extra = bytes.clone();
    extra.push(0);
    assert_eq!(decode::<RunControl>(&extra), Err(DecodeError::TrailingBytes(1)));
}

#[test]
fn float_buffers_of_odd_length_are_malformed() {
    #[derive(serde::Serialize)]
    struct Raw(u16, (serde_bytes::ByteBuf,));
    let bytes = rmp_serde::to_vec(&Raw(SCHEMA_VERSION, (serde_bytes::ByteBuf::from(vec![1u8, 2, 3]),))).unwrap();
    #[derive(serde::Deserialize, Debug)]
    #[allow(dead_code)]
    struct OneFloats(Floats);
    assert!(matches!(decode::<OneFloats>(&bytes), Err(DecodeError::Malformed(_))));
}

#[test]
fn run_ids_are_validated_and_keys_namespaced() {
    let k = Keys::new("exp-1_a").unwrap();
    assert_eq!(k.transitions(), "roved/exp-1_a/transitions");
    assert_eq!(k.alive("router", "r0"), "roved/exp-1_a/alive/router/r0");
    assert!(Keys::new("a/b").is_err());
    assert!(Keys::new("").is_err());
    assert!(Keys::new("x*").is_err());
}

#[test]
fn doubles_round_trip_bit_exactly_and_odd_lengths_are_malformed() {
    let v = vec![0.1, f64::MIN_POSITIVE, -0.0, 1e308, std::f64::consts::PI];
    let back: Doubles = decode(&encode(&Doubles(v.clone()))).unwrap();
    assert_eq!(back.0.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), v.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
    let bytes = encode(&serde_bytes::ByteBuf::from(vec![0u8; 12]));
    assert!(matches!(decode::<Doubles>(&bytes), Err(DecodeError::Malformed(m)) if m.contains("multiple of 8")));
}

#[test]
fn frame_embeddings_consistency_and_instance_keys() {
    let e = FrameEmbeddings {
        job_id: 1,
        actor: 0,
        seqs: vec![1, 2],
        dim: 3,
        data: Floats(vec![0.0; 6]),
        replica: "r".into(),
        backbone: "b".into(),
        learner_epoch: 0,
    };
    assert!(e.is_consistent());
    assert!(!FrameEmbeddings { data: Floats(vec![0.0; 5]), ..e.clone() }.is_consistent());
    assert!(!FrameEmbeddings { dim: 0, data: Floats(vec![]), seqs: vec![], ..e }.is_consistent());
    let k = Keys::new("run").unwrap();
    assert_eq!(k.labeller_embed("labeller-2"), "roved/run/labeller/labeller-2/embed");
    assert_eq!(k.instance_of(&k.alive("labeller", "labeller-2")).as_deref(), Some("labeller-2"));
    assert_eq!(k.instance_of(&k.labeller_ready("labeller-2")).as_deref(), Some("labeller-2"));
    assert_eq!(k.labeller_ready_any(), "roved/run/ready/labeller/*");
}
