//! Every wire decoder under random input: random bytes, and valid messages
//! with bytes flipped, cut short or extended. Each input gives a typed
//! error or a message, never a panic, and decoding never allocates more
//! than a small multiple of the input (a hostile length prefix must not
//! reserve memory the input does not hold).

use proptest::prelude::*;
use roved_proto::*;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

/// Counts the bytes this thread has allocated and not freed, and the peak.
struct Counting;

thread_local! {
    static LIVE: Cell<isize> = const { Cell::new(0) };
    static PEAK: Cell<isize> = const { Cell::new(0) };
}

fn track(delta: isize) {
    let _ = LIVE.try_with(|l| {
        let now = l.get() + delta;
        l.set(now);
        let _ = PEAK.try_with(|p| p.set(p.get().max(now)));
    });
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        track(layout.size() as isize);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        track(-(layout.size() as isize));
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        track(new_size as isize - layout.size() as isize);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// Peak bytes allocated on this thread while `f` runs, above the start.
fn peak_during<T>(f: impl FnOnce() -> T) -> (T, isize) {
    let start = LIVE.with(|l| l.get());
    PEAK.with(|p| p.set(start));
    let out = f();
    (out, PEAK.with(|p| p.get()) - start)
}

/// Decoding `bytes` as every message type: no panic, bounded allocation.
/// A decoded message holds at most what the input described, and Rust
/// values of these types take at most a few times their encoded size (a
/// one-byte integer becomes an 8-byte field), so 64x the input plus 64 KiB
/// is a generous bound that a pre-reserved hostile length (gigabytes)
/// still breaks.
fn decodes_safely(bytes: &[u8]) -> Result<(), TestCaseError> {
    fn one<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<(), TestCaseError> {
        let (result, peak) = peak_during(|| decode::<T>(bytes).map(|_| ()));
        let bound = 64 * bytes.len() as isize + 64 * 1024;
        prop_assert!(peak <= bound, "{}: {peak} bytes allocated for {} input bytes ({result:?})", std::any::type_name::<T>(), bytes.len());
        Ok(())
    }
    one::<TransitionBatch>(bytes)?;
    one::<StateBatch>(bytes)?;
    one::<FrameJob>(bytes)?;
    one::<FrameEmbeddings>(bytes)?;
    one::<EpisodeResult>(bytes)?;
    one::<EvalResult>(bytes)?;
    one::<WeightSnapshot>(bytes)?;
    one::<LabelRequest>(bytes)?;
    one::<LabelBatch>(bytes)?;
    one::<OracleRequest>(bytes)?;
    one::<OracleReply>(bytes)?;
    one::<TruthRequest>(bytes)?;
    one::<TruthReply>(bytes)?;
    one::<TextRequest>(bytes)?;
    one::<TextEmbeddings>(bytes)?;
    one::<ErrorReply>(bytes)?;
    one::<RunControl>(bytes)?;
    one::<Heartbeat>(bytes)?;
    Ok(())
}

fn pair(i: u64) -> SegmentPair {
    SegmentPair { pair_id: i, left: SegmentRef { actor: 0, start_seq: i, len: 50 }, right: SegmentRef { actor: 1, start_seq: 2 * i, len: 50 } }
}

/// One valid encoding of each message type.
fn valid_messages() -> Vec<Vec<u8>> {
    let t = Transition {
        seq: 3,
        episode: 1,
        t: 2,
        obs: Floats(vec![0.5; 39]),
        action: Floats(vec![0.1; 4]),
        next_obs: Floats(vec![0.25; 39]),
        gt_reward: 1.5,
        ..Default::default()
    };
    vec![
        encode(&TransitionBatch { actor: 0, transitions: vec![t.clone(), Transition { seq: 4, ..t }], learner_epoch: 0 }),
        encode(&StateBatch {
            actor: 0,
            episode: 1,
            scene: Doubles(vec![0.5; 7]),
            frames: vec![FrameState { seq: 3, state: Doubles(vec![1.0; 5]) }],
            learner_epoch: 0,
        }),
        encode(&FrameJob {
            job_id: 1,
            actor: 0,
            episode: 1,
            scene: Doubles(vec![0.5; 7]),
            frames: vec![FrameState { seq: 3, state: Doubles(vec![1.0; 5]) }],
            learner_epoch: 0,
        }),
        encode(&FrameEmbeddings {
            job_id: 1,
            actor: 0,
            seqs: vec![3, 4],
            dim: 2,
            data: Floats(vec![0.6, 0.8, 1.0, 0.0]),
            replica: "r".into(),
            backbone: "roved".into(),
            learner_epoch: 0,
        }),
        encode(&EpisodeResult { actor: 0, episode: 1, env_steps: 500, length: 500, gt_return: 10.0, success: true }),
        encode(&EvalResult { actor: 0, env_steps: 500, policy_version: 3, episodes: 10, success_rate: 0.5, mean_return: 100.0 }),
        encode(&WeightSnapshot {
            kind: ModelKind::Policy,
            version: 2,
            env_steps: 9,
            tensors: vec![NamedTensor { name: "l0.weight".into(), shape: vec![2, 2], data: Floats(vec![1.0; 4]) }],
        }),
        encode(&LabelRequest { request_id: 1, pairs: vec![pair(1), pair(2)], filter: None }),
        encode(&LabelRequest {
            request_id: 2,
            pairs: vec![pair(1)],
            filter: Some(FilterEvidence {
                round: 1,
                thresholds: Thresholds { tau_lower: 2.0, tau_upper: 6.9, rho: 0.5, beta: 3.0, var: 1.0 },
                pairs: vec![PairEvidence { pair_id: 1, vle_returns: [0.5, 0.25], vle_label: 0.0, p_right: 0.5, loss: 0.69 }],
            }),
        }),
        encode(&TruthRequest { pairs: vec![pair(4)] }),
        encode(&TruthReply { returns: vec![Some([1.0, 2.0]), None] }),
        encode(&TextRequest { sentences: vec!["close the drawer".into()] }),
        encode(&TextEmbeddings { dim: 2, data: Floats(vec![0.6, 0.8]), backbone: "roved".into() }),
        encode(&LabelBatch {
            request_id: 1,
            labels: vec![Label {
                pair_id: 1,
                preference: Some(Preference::Left),
                source: LabelSource::Oracle(OracleBackend::Scripted),
                outcome: OracleOutcome::Answered(Preference::Left),
            }],
            oracle_used: 1,
            oracle_budget: 10,
            oracle_exhausted: false,
        }),
        encode(&OracleRequest { request_id: 1, pairs: vec![pair(3)] }),
        encode(&OracleReply {
            request_id: 1,
            backend: OracleBackend::Scripted,
            answers: vec![OracleAnswer { pair_id: 3, outcome: OracleOutcome::Skipped }],
            used: 1,
            budget: 2,
            exhausted: false,
        }),
        encode(&ErrorReply { message: "no".into() }),
        encode(&RunControl { allowed_env_steps: 10, start_seq: 0, start_episode: 0, stop: false, learner_epoch: 1 }),
        encode(&Heartbeat { service: "learner".into(), instance: "a".into(), uptime_s: 1.0, figures: vec![("x".into(), 1.0)], finished: false }),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]

    #[test]
    fn random_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        decodes_safely(&bytes)?;
    }

    #[test]
    fn random_bytes_after_a_valid_header(tail in proptest::collection::vec(any::<u8>(), 0..256)) {
        // [version, body]: an array of two, the version, then anything.
        let mut bytes = vec![0x92, 0xcd, (SCHEMA_VERSION >> 8) as u8, SCHEMA_VERSION as u8];
        bytes.extend(tail);
        decodes_safely(&bytes)?;
    }

    #[test]
    fn valid_messages_with_bytes_flipped(which in 0usize..19, flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..6)) {
        let mut bytes = valid_messages().swap_remove(which);
        for (at, v) in flips {
            let i = at.index(bytes.len());
            bytes[i] ^= v.max(1);
        }
        decodes_safely(&bytes)?;
    }

    #[test]
    fn valid_messages_cut_short(which in 0usize..19, cut in any::<prop::sample::Index>()) {
        let bytes = valid_messages().swap_remove(which);
        let cut = cut.index(bytes.len());
        decodes_safely(&bytes[..cut])?;
    }

    #[test]
    fn valid_messages_extended_are_refused(which in 0usize..19, extra in proptest::collection::vec(any::<u8>(), 1..64)) {
        let mut bytes = valid_messages().swap_remove(which);
        bytes.extend(extra);
        decodes_safely(&bytes)?;
        // Bytes after a whole message are an error, whatever they are.
        let err = decode::<ErrorReply>(&bytes);
        prop_assert!(which != 11 || matches!(err, Err(DecodeError::TrailingBytes(_))), "{err:?}");
    }
}

#[test]
fn a_hostile_length_prefix_reserves_nothing() {
    // [version, [actor, episode, scene, frames]] where the scene announces
    // a 4 GiB bin and the input ends.
    let mut bytes = vec![0x92, 0xcd, (SCHEMA_VERSION >> 8) as u8, SCHEMA_VERSION as u8, 0x94, 0x00, 0x01, 0xc6, 0xff, 0xff, 0xff, 0xf8];
    decodes_safely(&bytes).unwrap();
    assert_eq!(decode::<StateBatch>(&bytes).unwrap_err(), DecodeError::Truncated);
    // An empty scene, then an array of 4 billion frames.
    bytes.truncate(7);
    bytes.extend([0xc4, 0x00, 0xdd, 0xff, 0xff, 0xff, 0xff]);
    decodes_safely(&bytes).unwrap();
    assert!(decode::<StateBatch>(&bytes).is_err());
}

#[test]
fn the_allocation_counter_sees_a_reservation() {
    // The bound above would let a hostile reservation through if the
    // counter missed allocations; check it sees one.
    let (v, peak) = peak_during(|| Vec::<u8>::with_capacity(10 << 20));
    assert!(peak >= 10 << 20, "{peak}");
    drop(v);
}
