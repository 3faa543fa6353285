//! The simulator states the gateway keeps so that an oracle that judges
//! images (Gemini, a person) can see a segment: each step's MuJoCo state
//! and its episode's scene, as the actor sends them on its `states` key.
//! The frames themselves are rendered only when a query needs them
//! ([`crate::render`]); nothing is kept for the scripted teacher.
//!
//! A batch is checked against what the gateway knows before it is kept:
//! the actor is one of the run's, every step below the run's length, the
//! state and scene of the sizes the gateway's own Meta-World env has, every
//! value finite. Memory is bounded: each actor keeps the states of its
//! newest `window` steps (a query on an older step is `Unavailable`, never
//! charged), and a step already held is never overwritten.
//!
//! With a directory, every step kept is also appended to
//! `states-<actor>.bin` (little-endian u64 step, u64 episode, the state's
//! f64s) and every episode's scene to `scenes-<actor>.bin` (u64 episode,
//! the scene's f64s), and read back on start (the newest `window` steps),
//! so that a restarted gateway still shows the segments it was asked about
//! before. A record cut short by a crash is the one step lost.
//!
//! Which frames show a segment: Gemini sees one image per segment (as
//! RL-VLM-F compares two images), the segment's last step, which shows how
//! far the segment got; with `reward.segment_len = 1` that is the
//! segment's only step. A person sees a short clip: `n` steps evenly
//! spaced over the segment, the last among them.

use roved_proto::{SegmentRef, StateBatch};
use roved_sim::SimSnapshot;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// What the run and the gateway's env allow a state batch to hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameLimits {
    /// Actor ids are `0..actors`.
    pub actors: u32,
    /// Steps are `0..horizon`.
    pub horizon: u64,
    /// Doubles in one step's state and in one episode's scene.
    pub state_len: usize,
    pub scene_len: usize,
    /// Steps kept per actor (the newest).
    pub window: u64,
}

/// Why a state batch was refused (the metric's reason label).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StateRefusal {
    UnknownActor,
    SeqBeyondHorizon,
    WrongStateSize,
    WrongSceneSize,
    NonFinite,
    /// Made for an older learner than a batch of the same actor seen
    /// before: it would stand in for the new actor's states.
    StaleEpoch,
    /// Names a learner that cannot have started yet.
    EpochFromTheFuture,
}

impl StateRefusal {
    pub fn reason(self) -> &'static str {
        match self {
            StateRefusal::UnknownActor => "unknown_actor",
            StateRefusal::SeqBeyondHorizon => "seq_beyond_horizon",
            StateRefusal::WrongStateSize => "wrong_state_size",
            StateRefusal::WrongSceneSize => "wrong_scene_size",
            StateRefusal::NonFinite => "non_finite_state",
            StateRefusal::StaleEpoch => "stale_epoch",
            StateRefusal::EpochFromTheFuture => "epoch_from_the_future",
        }
    }
}

#[derive(Default)]
struct ActorStates {
    /// step -> (episode, state).
    steps: BTreeMap<u64, (u64, Vec<f64>)>,
    /// episode -> (scene, steps of it held).
    scenes: HashMap<u64, (Arc<Vec<f64>>, u64)>,
    /// The newest learner epoch of the actor's batches.
    epoch: u64,
    /// Where new steps and scenes are appended (with a directory).
    files: Option<(File, File)>,
}

/// The newest states of each actor's steps.
pub struct FrameStore {
    limits: FrameLimits,
    actors: HashMap<u32, ActorStates>,
    dir: Option<PathBuf>,
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().expect("8 bytes"))
}

fn f64s(b: &[u8]) -> Vec<f64> {
    b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))).collect()
}

fn push_f64s(out: &mut Vec<u8>, v: &[f64]) {
    for x in v {
        out.extend_from_slice(&x.to_le_bytes());
    }
}

impl FrameStore {
    /// An empty store kept in memory only.
    pub fn new(limits: FrameLimits) -> Self {
        FrameStore { limits, actors: HashMap::new(), dir: None }
    }

    /// A store persisted in `dir` (created if needed), with the newest
    /// `window` steps of each actor it holds. Records of other sizes (a
    /// file of another task) or outside the limits are skipped.
    pub fn open(dir: &Path, limits: FrameLimits) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let mut store = FrameStore { dir: Some(dir.to_path_buf()), ..FrameStore::new(limits) };
        for actor in 0..limits.actors {
            let (states, scenes) = Self::paths(dir, actor);
            if !states.exists() {
                continue;
            }
            let (scene_rec, state_rec) = (8 + 8 * limits.scene_len, 16 + 8 * limits.state_len);
            // A record cut short by a crash is dropped, so that the next
            // ones are appended whole after the last whole one.
            for (path, rec) in [(&scenes, scene_rec), (&states, state_rec)] {
                if let Ok(f) = std::fs::OpenOptions::new().write(true).open(path) {
                    let len = f.metadata()?.len();
                    f.set_len(len - len % rec as u64)?;
                }
            }
            let a = store.actors.entry(actor).or_default();
            for r in std::fs::read(&scenes).unwrap_or_default().chunks_exact(scene_rec) {
                a.scenes.insert(u64_at(r, 0), (Arc::new(f64s(&r[8..])), 0));
            }
            let bytes = std::fs::read(&states)?;
            let records: Vec<&[u8]> = bytes.chunks_exact(state_rec).collect();
            let from = records.len().saturating_sub(usize::try_from(limits.window).unwrap_or(usize::MAX));
            for r in &records[from..] {
                let (seq, episode) = (u64_at(r, 0), u64_at(r, 8));
                if seq >= limits.horizon || a.steps.contains_key(&seq) {
                    continue;
                }
                if let Some(scene) = a.scenes.get_mut(&episode) {
                    scene.1 += 1;
                    a.steps.insert(seq, (episode, f64s(&r[16..])));
                }
            }
            a.scenes.retain(|_, s| s.1 > 0);
            a.files = Self::files(dir, actor);
        }
        Ok(store)
    }

    fn paths(dir: &Path, actor: u32) -> (PathBuf, PathBuf) {
        (dir.join(format!("states-{actor}.bin")), dir.join(format!("scenes-{actor}.bin")))
    }

    fn files(dir: &Path, actor: u32) -> Option<(File, File)> {
        let (states, scenes) = Self::paths(dir, actor);
        let open = |p: &Path| std::fs::OpenOptions::new().create(true).append(true).open(p);
        match (open(&states), open(&scenes)) {
            (Ok(a), Ok(b)) => Some((a, b)),
            (Err(e), _) | (_, Err(e)) => {
                tracing::warn!(error = %e, dir = %dir.display(), "cannot persist simulator states; a restarted gateway will not show these steps");
                None
            }
        }
    }

    pub fn limits(&self) -> FrameLimits {
        self.limits
    }

    /// Keeps a batch's states, or refuses all of it.
    pub fn observe(&mut self, b: &StateBatch) -> Result<(), StateRefusal> {
        let l = self.limits;
        if b.actor >= l.actors {
            return Err(StateRefusal::UnknownActor);
        }
        if b.frames.iter().any(|f| f.seq >= l.horizon) {
            return Err(StateRefusal::SeqBeyondHorizon);
        }
        if b.scene.0.len() != l.scene_len {
            return Err(StateRefusal::WrongSceneSize);
        }
        if b.frames.iter().any(|f| f.state.0.len() != l.state_len) {
            return Err(StateRefusal::WrongStateSize);
        }
        if !b.scene.0.iter().chain(b.frames.iter().flat_map(|f| f.state.0.iter())).all(|v| v.is_finite()) {
            return Err(StateRefusal::NonFinite);
        }
        if roved_proto::epoch_from_the_future(b.learner_epoch) {
            return Err(StateRefusal::EpochFromTheFuture);
        }
        if self.actors.get(&b.actor).is_some_and(|a| b.learner_epoch < a.epoch) {
            return Err(StateRefusal::StaleEpoch);
        }
        if b.frames.is_empty() {
            return Ok(());
        }
        let dir = self.dir.clone();
        let a = self.actors.entry(b.actor).or_insert_with(|| ActorStates { files: dir.as_deref().and_then(|d| Self::files(d, b.actor)), ..Default::default() });
        a.epoch = b.learner_epoch;
        let (mut state_bytes, mut scene_bytes) = (Vec::new(), Vec::new());
        let known = a.scenes.contains_key(&b.episode);
        let held = &mut a.scenes.entry(b.episode).or_insert_with(|| (Arc::new(b.scene.0.clone()), 0)).1;
        for f in &b.frames {
            if let std::collections::btree_map::Entry::Vacant(slot) = a.steps.entry(f.seq) {
                slot.insert((b.episode, f.state.0.clone()));
                *held += 1;
                state_bytes.extend_from_slice(&f.seq.to_le_bytes());
                state_bytes.extend_from_slice(&b.episode.to_le_bytes());
                push_f64s(&mut state_bytes, &f.state.0);
            }
        }
        if !known && *held > 0 {
            scene_bytes.extend_from_slice(&b.episode.to_le_bytes());
            push_f64s(&mut scene_bytes, &b.scene.0);
        }
        if let Some((states, scenes)) = &mut a.files {
            // The scene first: a step is read back only with its scene.
            if let Err(e) = scenes.write_all(&scene_bytes).and_then(|()| states.write_all(&state_bytes)) {
                tracing::warn!(error = %e, "cannot persist simulator states");
            }
        }
        while a.steps.len() as u64 > l.window {
            let Some((_, (episode, _))) = a.steps.pop_first() else { break };
            if let Some(s) = a.scenes.get_mut(&episode) {
                s.1 -= 1;
                if s.1 == 0 {
                    a.scenes.remove(&episode);
                }
            }
        }
        // An episode whose every step was already held keeps no scene.
        a.scenes.retain(|_, s| s.1 > 0);
        Ok(())
    }

    /// The snapshot of step `seq` of `actor`, if held.
    pub fn snapshot(&self, actor: u32, seq: u64) -> Option<SimSnapshot> {
        let a = self.actors.get(&actor)?;
        let (episode, state) = a.steps.get(&seq)?;
        let (scene, _) = a.scenes.get(episode)?;
        Some(SimSnapshot { scene: scene.as_ref().clone(), state: state.clone() })
    }

    /// The frame that shows segment `s` to an image oracle: its last step.
    pub fn segment_frame(&self, s: &SegmentRef) -> Option<SimSnapshot> {
        self.segment_frames(s, 1).map(|mut f| f.remove(0))
    }

    /// `n` frames of segment `s` (at most its length), evenly spaced and
    /// ending at its last step; `None` unless every one is held.
    pub fn segment_frames(&self, s: &SegmentRef, n: usize) -> Option<Vec<SimSnapshot>> {
        let len = u64::from(s.len);
        s.start_seq.checked_add(len.checked_sub(1)?)?;
        let n = (n.max(1) as u64).min(len);
        (1..=n).map(|i| self.snapshot(s.actor, s.start_seq + len * i / n - 1)).collect()
    }

    /// Steps held, over all actors (a heartbeat figure).
    pub fn held(&self) -> u64 {
        self.actors.values().map(|a| a.steps.len() as u64).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use roved_proto::{Doubles, FrameState};

    fn limits() -> FrameLimits {
        FrameLimits { actors: 2, horizon: 1000, state_len: 3, scene_len: 2, window: 10 }
    }

    fn batch(actor: u32, episode: u64, seqs: std::ops::Range<u64>) -> StateBatch {
        let frames = seqs.map(|s| FrameState { seq: s, state: Doubles(vec![s as f64, 0.0, 1.0]) }).collect();
        StateBatch { actor, episode, scene: Doubles(vec![episode as f64, 7.0]), frames, learner_epoch: 0 }
    }

    #[test]
    fn a_segment_is_shown_by_its_last_step_with_its_episodes_scene() {
        let mut f = FrameStore::new(limits());
        f.observe(&batch(1, 4, 0..5)).unwrap();
        let snap = f.segment_frame(&SegmentRef { actor: 1, start_seq: 1, len: 3 }).unwrap();
        assert_eq!(snap, SimSnapshot { scene: vec![4.0, 7.0], state: vec![3.0, 0.0, 1.0] });
        assert_eq!(f.segment_frame(&SegmentRef { actor: 1, start_seq: 3, len: 3 }), None, "step 5 never came");
        assert_eq!(f.segment_frame(&SegmentRef { actor: 0, start_seq: 0, len: 1 }), None, "another actor");
        assert_eq!(f.segment_frame(&SegmentRef { actor: 1, start_seq: 0, len: 0 }), None, "an empty segment has no frame");
        assert_eq!(f.segment_frame(&SegmentRef { actor: 1, start_seq: u64::MAX, len: 2 }), None, "no overflow");
        let clip = |n| f.segment_frames(&SegmentRef { actor: 1, start_seq: 0, len: 5 }, n).unwrap().iter().map(|s| s.state[0]).collect::<Vec<_>>();
        assert_eq!(clip(2), vec![1.0, 4.0], "evenly spaced, ending at the last step");
        assert_eq!(clip(5), vec![0.0, 1.0, 2.0, 3.0, 4.0]);
        assert_eq!(clip(9), clip(5), "at most every step");
    }

    #[test]
    fn each_actor_keeps_only_its_newest_window_of_steps_and_their_scenes() {
        let mut f = FrameStore::new(limits());
        for e in 0..5 {
            f.observe(&batch(0, e, e * 4..e * 4 + 4)).unwrap();
        }
        assert_eq!(f.held(), 10);
        assert_eq!(f.snapshot(0, 9), None, "evicted");
        assert_eq!(f.snapshot(0, 10).unwrap().scene[0], 2.0);
        assert_eq!(f.actors[&0].scenes.len(), 3, "episodes 0 and 1 have no step left");
    }

    #[test]
    fn a_reopened_store_shows_the_newest_window_of_steps_it_kept_and_skips_a_torn_record() {
        let dir = std::env::temp_dir().join(format!("roved-frames-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        {
            let mut f = FrameStore::open(&dir, limits()).unwrap();
            for e in 0..4 {
                f.observe(&batch(0, e, e * 4..e * 4 + 4)).unwrap();
            }
            f.observe(&batch(1, 9, 0..2)).unwrap();
        }
        // A crash in the middle of a record.
        let mut states = std::fs::OpenOptions::new().append(true).open(dir.join("states-0.bin")).unwrap();
        states.write_all(&[1, 2, 3]).unwrap();
        drop(states);
        let mut f = FrameStore::open(&dir, limits()).unwrap();
        assert_eq!(f.held(), 12, "10 of actor 0, 2 of actor 1");
        assert_eq!(f.snapshot(0, 5), None, "older than the window");
        assert_eq!(f.snapshot(0, 6), Some(SimSnapshot { scene: vec![1.0, 7.0], state: vec![6.0, 0.0, 1.0] }));
        assert_eq!(f.snapshot(1, 1).unwrap().scene, vec![9.0, 7.0]);
        assert_eq!(f.actors[&0].scenes.len(), 3);
        f.observe(&batch(0, 4, 16..18)).unwrap();
        let f = FrameStore::open(&dir, limits()).unwrap();
        assert_eq!(f.snapshot(0, 17).unwrap().state, vec![17.0, 0.0, 1.0], "appended after the torn record");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_hostile_batch_is_refused_whole_and_a_held_step_is_never_overwritten() {
        let mut f = FrameStore::new(limits());
        f.observe(&batch(0, 1, 0..2)).unwrap();
        assert_eq!(f.observe(&batch(2, 1, 0..2)), Err(StateRefusal::UnknownActor));
        assert_eq!(f.observe(&batch(0, 1, 999..1001)), Err(StateRefusal::SeqBeyondHorizon));
        let mut b = batch(0, 1, 2..4);
        b.frames[1].state.0.push(0.0);
        assert_eq!(f.observe(&b), Err(StateRefusal::WrongStateSize));
        let mut b = batch(0, 1, 2..4);
        b.scene.0 = vec![0.0; 3000];
        assert_eq!(f.observe(&b), Err(StateRefusal::WrongSceneSize));
        let mut b = batch(0, 1, 2..4);
        b.frames[0].state.0[1] = f64::NAN;
        assert_eq!(f.observe(&b), Err(StateRefusal::NonFinite));
        let old = |seqs| StateBatch { learner_epoch: 0, ..batch(0, 1, seqs) };
        f.observe(&StateBatch { learner_epoch: 5, ..batch(0, 1, 2..3) }).unwrap();
        assert_eq!(f.observe(&old(3..4)), Err(StateRefusal::StaleEpoch), "made for an older learner than one seen");
        assert_eq!(f.observe(&StateBatch { learner_epoch: u64::MAX, ..batch(0, 1, 3..4) }), Err(StateRefusal::EpochFromTheFuture));
        assert_eq!(f.held(), 3, "nothing of the refused batches kept");
        let mut again = StateBatch { learner_epoch: 5, ..batch(0, 9, 0..2) };
        again.frames[0].state.0[0] = 42.0;
        f.observe(&again).unwrap();
        assert_eq!(f.snapshot(0, 0).unwrap(), SimSnapshot { scene: vec![1.0, 7.0], state: vec![0.0, 0.0, 1.0] });
        assert_eq!(f.actors[&0].scenes.len(), 1, "the replayed episode keeps no scene");
    }
}
