//! The replay buffer: a ring of transitions in flat `f32` columns, with
//! each transition's frozen frame embedding F_I(o_t) once a labeller has
//! made it (the VLE's trainable adapters run on top of these).

use candle_core::Result;
use rand::Rng;
use roved_proto::{SegmentRef, Transition};

pub struct ReplayBuffer {
    obs_dim: usize,
    act_dim: usize,
    capacity: usize,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    not_done: Vec<f32>,
    actor: Vec<u32>,
    episode: Vec<u64>,
    seq: Vec<u64>,
    /// Frame embeddings, `capacity x emb_dim` (allocated with the first).
    emb: Vec<f32>,
    emb_dim: usize,
    has_emb: Vec<bool>,
    embedded: usize,
    /// Slots whose embedding no one waits for ([`ReplayBuffer::waive_missing_embeddings`]).
    waived: Vec<bool>,
    n_waived: usize,
    len: usize,
    next: usize,
}

/// What became of one frame embedding offered to the buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EmbeddingOutcome {
    Stored,
    /// The transition already has one: kept as it was.
    Duplicate,
    /// No such transition stored (evicted, or never received).
    Unknown,
    /// Its size differs from the buffer's embeddings.
    WrongSize,
}

/// The buffer's content as flat columns, oldest first.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Columns {
    pub obs: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub not_done: Vec<f32>,
    pub actor: Vec<u32>,
    pub episode: Vec<u64>,
    pub seq: Vec<u64>,
    /// Frame embeddings, `n x emb_dim` (zeros where `embedded` is 0).
    pub embeddings: Vec<f32>,
    pub emb_dim: usize,
    pub embedded: Vec<u8>,
}

/// A sampled SAC batch of `n` transitions, row-major columns.
#[derive(Debug, Clone)]
pub struct Batch {
    pub n: usize,
    /// `n x obs_dim`.
    pub obs: Vec<f32>,
    /// `n x act_dim`.
    pub action: Vec<f32>,
    /// `n`.
    pub reward: Vec<f32>,
    /// `n x obs_dim`.
    pub next_obs: Vec<f32>,
    /// `n`: 0 where the episode ended at this transition (not at a time limit).
    pub not_done: Vec<f32>,
}

/// A segment's `(s, a)` rows, `len x (obs_dim + act_dim)`, and where it
/// came from.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Segment {
    pub rows: Vec<f32>,
    pub at: SegmentRef,
}

impl ReplayBuffer {
    pub fn new(obs_dim: usize, act_dim: usize, capacity: usize) -> Self {
        ReplayBuffer {
            obs_dim,
            act_dim,
            capacity,
            obs: vec![0.0; capacity * obs_dim],
            next_obs: vec![0.0; capacity * obs_dim],
            actions: vec![0.0; capacity * act_dim],
            rewards: vec![0.0; capacity],
            not_done: vec![0.0; capacity],
            actor: vec![0; capacity],
            episode: vec![0; capacity],
            seq: vec![0; capacity],
            emb: Vec::new(),
            emb_dim: 0,
            has_emb: vec![false; capacity],
            embedded: 0,
            waived: vec![false; capacity],
            n_waived: 0,
            len: 0,
            next: 0,
        }
    }

    /// Where transition `seq` of `actor` is stored, if it is. Steps of an
    /// actor are stored contiguously, so this is arithmetic from the
    /// newest one, checked against the stored ids.
    pub fn slot_of(&self, actor: u32, seq: u64) -> Option<usize> {
        if self.len == 0 {
            return None;
        }
        let newest = self.pos(self.len - 1);
        let back = self.seq[newest].checked_sub(seq)? as usize;
        if back >= self.len {
            return None;
        }
        let i = self.pos(self.len - 1 - back);
        (self.seq[i] == seq && self.actor[i] == actor).then_some(i)
    }

    /// Fixes the size of the frame embeddings before any arrives (the
    /// backbone's, once known), so that one of another size is refused
    /// rather than setting it. False if embeddings of another size are
    /// stored already.
    pub fn fix_emb_dim(&mut self, d: usize) -> bool {
        if self.emb_dim == 0 && d > 0 {
            self.emb_dim = d;
            self.emb = vec![0.0; self.capacity * d];
        }
        self.emb_dim == d
    }

    /// Stores the frame embedding of transition `seq` of `actor`; a
    /// transition keeps the first embedding it gets. Only embeddings of the
    /// size fixed by [`ReplayBuffer::fix_emb_dim`] are stored (none before
    /// it), so no message can choose how much the buffer allocates.
    pub fn set_embedding(&mut self, actor: u32, seq: u64, e: &[f32]) -> EmbeddingOutcome {
        if self.emb_dim == 0 || e.len() != self.emb_dim {
            return EmbeddingOutcome::WrongSize;
        }
        let Some(i) = self.slot_of(actor, seq) else { return EmbeddingOutcome::Unknown };
        if self.has_emb[i] {
            return EmbeddingOutcome::Duplicate;
        }
        self.emb[i * self.emb_dim..(i + 1) * self.emb_dim].copy_from_slice(e);
        self.unwaive(i);
        self.has_emb[i] = true;
        self.embedded += 1;
        EmbeddingOutcome::Stored
    }

    /// The frame embedding at slot `i`, if it has one.
    pub fn embedding(&self, i: usize) -> Option<&[f32]> {
        self.has_emb[i].then(|| &self.emb[i * self.emb_dim..(i + 1) * self.emb_dim])
    }

    /// Stored transitions that have their frame embedding.
    pub fn embedded(&self) -> usize {
        self.embedded
    }

    /// Marks every stored transition without its frame embedding as one no
    /// one waits for (a resumed learner's steps whose frames may have been
    /// lost); one still stored if it comes. Costs one pass, once.
    pub fn waive_missing_embeddings(&mut self) {
        for k in 0..self.len {
            let i = self.pos(k);
            if !self.has_emb[i] && !self.waived[i] {
                self.waived[i] = true;
                self.n_waived += 1;
            }
        }
    }

    /// Stored transitions without their frame embedding that are waited for.
    pub fn awaited_embeddings(&self) -> usize {
        self.len - self.embedded - self.n_waived
    }

    /// Stored transitions without their frame embedding that no one waits for.
    pub fn waived_embeddings(&self) -> usize {
        self.n_waived
    }

    fn unwaive(&mut self, i: usize) {
        if self.waived[i] {
            self.waived[i] = false;
            self.n_waived -= 1;
        }
    }

    /// The oldest stored step's seq.
    pub fn oldest_seq(&self) -> Option<u64> {
        (self.len > 0).then(|| self.seq[self.pos(0)])
    }

    pub fn emb_dim(&self) -> usize {
        self.emb_dim
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn row_dim(&self) -> usize {
        self.obs_dim + self.act_dim
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Adds a transition with the reward SAC will use for it. Returns
    /// false (and stores nothing) if its dimensions are wrong.
    pub fn push(&mut self, actor: u32, t: &Transition, reward: f32) -> bool {
        let (o, a) = (self.obs_dim, self.act_dim);
        if t.obs.0.len() != o || t.next_obs.0.len() != o || t.action.0.len() != a {
            return false;
        }
        let i = self.next;
        self.obs[i * o..(i + 1) * o].copy_from_slice(&t.obs.0);
        self.next_obs[i * o..(i + 1) * o].copy_from_slice(&t.next_obs.0);
        self.actions[i * a..(i + 1) * a].copy_from_slice(&t.action.0);
        self.rewards[i] = reward;
        self.not_done[i] = if t.terminated { 0.0 } else { 1.0 };
        self.actor[i] = actor;
        self.episode[i] = t.episode;
        self.seq[i] = t.seq;
        self.clear_embedding(i);
        self.unwaive(i);
        self.next = (i + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        true
    }

    fn clear_embedding(&mut self, i: usize) {
        if self.has_emb[i] {
            self.has_emb[i] = false;
            self.embedded -= 1;
        }
    }

    /// A uniform random batch of `n` transitions.
    pub fn sample(&self, rng: &mut impl Rng, n: usize) -> Batch {
        let idx: Vec<usize> = (0..n).map(|_| rng.gen_range(0..self.len)).collect();
        self.batch(&idx)
    }

    pub fn batch(&self, idx: &[usize]) -> Batch {
        let (o, a, n) = (self.obs_dim, self.act_dim, idx.len());
        let gather = |src: &[f32], w: usize| -> Vec<f32> {
            let mut out = Vec::with_capacity(n * w);
            for &i in idx {
                out.extend_from_slice(&src[i * w..(i + 1) * w]);
            }
            out
        };
        Batch {
            n,
            obs: gather(&self.obs, o),
            action: gather(&self.actions, a),
            reward: gather(&self.rewards, 1),
            next_obs: gather(&self.next_obs, o),
            not_done: gather(&self.not_done, 1),
        }
    }

    /// All stored observations, `len x obs_dim` (for the k-NN entropy).
    pub fn all_obs(&self) -> &[f32] {
        &self.obs[..self.len * self.obs_dim]
    }

    /// Position of the `k`-th oldest stored transition.
    fn pos(&self, k: usize) -> usize {
        let oldest = if self.len == self.capacity { self.next } else { 0 };
        (oldest + k) % self.capacity
    }

    /// A uniformly drawn segment of `len` consecutive steps of one episode
    /// among the newest `window_episodes` episodes (the one in progress
    /// counts; 0: the whole buffer), or `None` if they hold no such run
    /// (after 1,000 draws).
    pub fn sample_segment(&self, rng: &mut impl Rng, len: usize, window_episodes: u64) -> Option<Segment> {
        let lo = self.window_start(window_episodes);
        if self.len < lo + len || len == 0 {
            return None;
        }
        for _ in 0..1000 {
            let k = rng.gen_range(lo..=self.len - len);
            let (first, last) = (self.pos(k), self.pos(k + len - 1));
            let contiguous =
                self.actor[first] == self.actor[last] && self.episode[first] == self.episode[last] && self.seq[last] == self.seq[first] + len as u64 - 1;
            if contiguous {
                return Some(self.segment_at(k, len));
            }
        }
        None
    }

    /// The age index (0 = oldest) of the first stored step of the newest
    /// `window` episodes. Episode ids grow with age for one actor, so this
    /// is a binary search.
    fn window_start(&self, window: u64) -> usize {
        if window == 0 || self.len == 0 {
            return 0;
        }
        let newest = self.episode[self.pos(self.len - 1)];
        let Some(first_kept) = newest.saturating_add(1).checked_sub(window) else { return 0 };
        let (mut lo, mut hi) = (0, self.len);
        while lo < hi {
            let mid = (lo + hi) / 2;
            if self.episode[self.pos(mid)] < first_kept {
                lo = mid + 1;
            } else {
                hi = mid;
            }
        }
        lo
    }

    /// The stored segment `at` refers to, if all its steps are still stored
    /// (consecutive, one actor and episode).
    pub fn segment(&self, at: &SegmentRef) -> Option<Segment> {
        let first = self.segment_start(at)?;
        let k = (first + self.capacity - self.pos(0)) % self.capacity;
        Some(self.segment_at(k, at.len as usize))
    }

    /// The slot of the first step of `at`, if all its steps are stored (an
    /// actor's steps are stored contiguously) and of one episode.
    fn segment_start(&self, at: &SegmentRef) -> Option<usize> {
        let first = self.slot_of(at.actor, at.start_seq)?;
        let last = self.slot_of(at.actor, at.start_seq.checked_add(u64::from(at.len.checked_sub(1)?))?)?;
        (self.episode[first] == self.episode[last]).then_some(first)
    }

    fn segment_at(&self, k: usize, len: usize) -> Segment {
        let (o, a) = (self.obs_dim, self.act_dim);
        let mut rows = Vec::with_capacity(len * (o + a));
        for j in 0..len {
            let i = self.pos(k + j);
            rows.extend_from_slice(&self.obs[i * o..(i + 1) * o]);
            rows.extend_from_slice(&self.actions[i * a..(i + 1) * a]);
        }
        let first = self.pos(k);
        Segment { rows, at: SegmentRef { actor: self.actor[first], start_seq: self.seq[first], len: len as u32 } }
    }

    /// The frame embeddings of the segment `at` refers to, `len x emb_dim`,
    /// if its steps are all stored and embedded.
    pub fn segment_embeddings(&self, at: &SegmentRef) -> Option<Vec<f32>> {
        let first = self.segment_start(at)?;
        let mut out = Vec::with_capacity(at.len as usize * self.emb_dim);
        for j in 0..at.len as usize {
            out.extend_from_slice(self.embedding((first + j) % self.capacity)?);
        }
        Some(out)
    }

    /// Whether every step of `at` is stored and has its frame embedding
    /// ([`ReplayBuffer::segment_embeddings`] without the copy).
    pub fn segment_embedded(&self, at: &SegmentRef) -> bool {
        self.segment_start(at).is_some_and(|first| (0..at.len as usize).all(|j| self.has_emb[(first + j) % self.capacity]))
    }

    /// Up to `n` uniformly drawn steps whose frame and the next frame of the
    /// same episode are both embedded: (`F_I(o_t)`, `F_I(o_t+1)`, `a_t`),
    /// row-major (the inverse-dynamics data of Eq. 6).
    pub fn sample_frame_steps(&self, rng: &mut impl Rng, n: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let (d, a) = (self.emb_dim, self.act_dim);
        let (mut now, mut next, mut actions) = (Vec::new(), Vec::new(), Vec::new());
        if self.len < 2 || d == 0 {
            return (now, next, actions);
        }
        let mut found = 0;
        for _ in 0..20 * n {
            if found == n {
                break;
            }
            let k = rng.gen_range(0..self.len - 1);
            let (i, j) = (self.pos(k), self.pos(k + 1));
            let consecutive = self.actor[i] == self.actor[j] && self.episode[i] == self.episode[j] && self.seq[j] == self.seq[i] + 1;
            if let (true, Some(e0), Some(e1)) = (consecutive, self.embedding(i), self.embedding(j)) {
                now.extend_from_slice(e0);
                next.extend_from_slice(e1);
                actions.extend_from_slice(&self.actions[i * a..(i + 1) * a]);
                found += 1;
            }
        }
        (now, next, actions)
    }

    /// Rewrites every stored reward with `f` applied to chunks of `(s, a)`
    /// rows (PEBBLE relabels the whole buffer after each reward update).
    pub fn relabel(&mut self, chunk: usize, mut f: impl FnMut(&[f32], usize) -> Result<Vec<f32>>) -> Result<()> {
        let (o, a) = (self.obs_dim, self.act_dim);
        let mut rows = Vec::with_capacity(chunk * (o + a));
        let mut start = 0;
        while start < self.len {
            let end = (start + chunk).min(self.len);
            rows.clear();
            for i in start..end {
                rows.extend_from_slice(&self.obs[i * o..(i + 1) * o]);
                rows.extend_from_slice(&self.actions[i * a..(i + 1) * a]);
            }
            let r = f(&rows, end - start)?;
            self.rewards[start..end].copy_from_slice(&r);
            start = end;
        }
        Ok(())
    }

    /// Every stored transition, oldest first, as columns (for checkpoints).
    pub fn columns(&self) -> Columns {
        let (o, a) = (self.obs_dim, self.act_dim);
        let mut c = Columns::default();
        for k in 0..self.len {
            let i = self.pos(k);
            c.obs.extend_from_slice(&self.obs[i * o..(i + 1) * o]);
            c.next_obs.extend_from_slice(&self.next_obs[i * o..(i + 1) * o]);
            c.actions.extend_from_slice(&self.actions[i * a..(i + 1) * a]);
            c.rewards.push(self.rewards[i]);
            c.not_done.push(self.not_done[i]);
            c.actor.push(self.actor[i]);
            c.episode.push(self.episode[i]);
            c.seq.push(self.seq[i]);
            if self.emb_dim > 0 {
                match self.embedding(i) {
                    Some(e) => c.embeddings.extend_from_slice(e),
                    None => c.embeddings.extend(std::iter::repeat_n(0.0, self.emb_dim)),
                }
                c.embedded.push(u8::from(self.has_emb[i]));
            }
        }
        c.emb_dim = self.emb_dim;
        c
    }

    /// Appends columns made by [`ReplayBuffer::columns`] (their frame
    /// embeddings too, if of this buffer's size or if none is fixed yet).
    pub fn extend(&mut self, c: &Columns) {
        let (o, a) = (self.obs_dim, self.act_dim);
        if c.emb_dim > 0 {
            self.fix_emb_dim(c.emb_dim);
        }
        for k in 0..c.rewards.len() {
            let i = self.next;
            self.obs[i * o..(i + 1) * o].copy_from_slice(&c.obs[k * o..(k + 1) * o]);
            self.next_obs[i * o..(i + 1) * o].copy_from_slice(&c.next_obs[k * o..(k + 1) * o]);
            self.actions[i * a..(i + 1) * a].copy_from_slice(&c.actions[k * a..(k + 1) * a]);
            self.rewards[i] = c.rewards[k];
            self.not_done[i] = c.not_done[k];
            self.actor[i] = c.actor[k];
            self.episode[i] = c.episode[k];
            self.seq[i] = c.seq[k];
            self.clear_embedding(i);
            self.unwaive(i);
            self.next = (i + 1) % self.capacity;
            self.len = (self.len + 1).min(self.capacity);
            if c.emb_dim > 0 && c.embedded[k] == 1 {
                self.set_embedding(c.actor[k], c.seq[k], &c.embeddings[k * c.emb_dim..(k + 1) * c.emb_dim]);
            }
        }
    }

    /// The episode id after the newest stored one (0 if empty).
    pub fn next_episode(&self) -> u64 {
        if self.len == 0 {
            0
        } else {
            self.episode[self.pos(self.len - 1)] + 1
        }
    }

    pub fn rewards(&self) -> &[f32] {
        &self.rewards[..self.len]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use roved_proto::Floats;

    fn tr(seq: u64, episode: u64) -> Transition {
        Transition {
            seq,
            episode,
            t: 0,
            obs: Floats(vec![seq as f32; 2]),
            action: Floats(vec![-(seq as f32)]),
            next_obs: Floats(vec![seq as f32 + 1.0; 2]),
            terminated: false,
            truncated: false,
            gt_reward: 0.0,
            success: false,
        }
    }

    #[test]
    fn ring_keeps_newest_and_segments_stay_in_one_episode() {
        let mut b = ReplayBuffer::new(2, 1, 10);
        for s in 0..25u64 {
            assert!(b.push(0, &tr(s, s / 4), s as f32));
        }
        assert_eq!(b.len(), 10);
        assert_eq!(b.rewards().iter().map(|&r| r as u64).min(), Some(15));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        for _ in 0..200 {
            let s = b.sample_segment(&mut rng, 3, 0).unwrap();
            let first = s.at.start_seq;
            assert!(first >= 15 && first / 4 == (first + 2) / 4, "segment {first} crosses an episode");
            assert_eq!(
                s.rows,
                vec![
                    first as f32,
                    first as f32,
                    -(first as f32),
                    (first + 1) as f32,
                    (first + 1) as f32,
                    -((first + 1) as f32),
                    (first + 2) as f32,
                    (first + 2) as f32,
                    -((first + 2) as f32)
                ]
            );
        }
        assert!(b.sample_segment(&mut rng, 5, 0).is_none(), "episodes are 4 long");
        assert!(!b.push(0, &Transition { action: Floats(vec![]), ..tr(1, 1) }, 0.0));
    }

    #[test]
    fn queries_come_from_the_newest_episodes_only() {
        // 30 steps, episodes of 4: ids 0..=7, the newest (7) in progress.
        let mut b = ReplayBuffer::new(2, 1, 64);
        for s in 0..30u64 {
            b.push(0, &tr(s, s / 4), 0.0);
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let episodes = |b: &ReplayBuffer, rng: &mut rand_chacha::ChaCha8Rng, window| {
            let mut seen: Vec<u64> = (0..400).map(|_| b.sample_segment(rng, 2, window).unwrap().at.start_seq / 4).collect();
            seen.sort();
            seen.dedup();
            seen
        };
        assert_eq!(episodes(&b, &mut rng, 3), vec![5, 6, 7], "the last three, the one in progress included");
        assert_eq!(episodes(&b, &mut rng, 0), (0..8).collect::<Vec<_>>(), "0: the whole buffer");
        assert_eq!(episodes(&b, &mut rng, 100), (0..8).collect::<Vec<_>>(), "a window wider than the buffer");
        // The one in progress has 2 steps: a 3-step segment fits in none.
        assert!(b.sample_segment(&mut rng, 3, 1).is_none());
        // After the ring wraps, the window is still counted in episodes.
        let mut w = ReplayBuffer::new(2, 1, 10);
        for s in 0..30u64 {
            w.push(0, &tr(s, s / 4), 0.0);
        }
        assert_eq!(episodes(&w, &mut rng, 2), vec![6, 7]);
    }

    #[test]
    fn a_segment_is_found_again_by_its_reference_while_stored() {
        let mut b = ReplayBuffer::new(2, 1, 10);
        for s in 0..25u64 {
            b.push(0, &tr(s, s / 4), 0.0);
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let s = b.sample_segment(&mut rng, 3, 0).unwrap();
        let again = b.segment(&s.at).unwrap();
        assert_eq!((again.at, again.rows.clone()), (s.at, s.rows.clone()));
        let at = |start_seq, len| SegmentRef { actor: 0, start_seq, len };
        assert!(b.segment(&at(10, 2)).is_none(), "evicted");
        assert!(b.segment(&at(21, 2)).is_some());
        assert!(b.segment(&at(23, 3)).is_none(), "not received yet");
        assert!(b.segment(&at(19, 2)).is_none(), "crosses an episode end");
        assert!(b.segment(&at(20, 0)).is_none());
        assert!(b.segment(&SegmentRef { actor: 1, ..at(20, 2) }).is_none(), "another actor");
    }

    #[test]
    fn relabel_rewrites_every_reward() {
        let mut b = ReplayBuffer::new(2, 1, 8);
        for s in 0..5 {
            b.push(0, &tr(s, 0), 0.0);
        }
        b.relabel(2, |rows, n| Ok((0..n).map(|i| rows[i * 3] + rows[i * 3 + 2] * 10.0).collect())).unwrap();
        assert_eq!(b.rewards(), &[0.0, -9.0, -18.0, -27.0, -36.0]);
    }

    #[test]
    fn waived_embeddings_are_not_awaited_are_stored_if_they_come_and_leave_with_their_steps() {
        let mut b = ReplayBuffer::new(2, 1, 4);
        assert!(b.fix_emb_dim(2));
        for s in 0..3 {
            b.push(0, &tr(s, 0), 0.0);
        }
        b.set_embedding(0, 0, &[1.0, 2.0]);
        b.waive_missing_embeddings();
        assert_eq!((b.awaited_embeddings(), b.waived_embeddings()), (0, 2));
        b.push(0, &tr(3, 0), 0.0);
        assert_eq!((b.awaited_embeddings(), b.waived_embeddings()), (1, 2), "a new step is awaited");
        assert_eq!(b.set_embedding(0, 1, &[3.0, 4.0]), EmbeddingOutcome::Stored, "a late one is still stored");
        assert_eq!((b.awaited_embeddings(), b.waived_embeddings()), (1, 1));
        // The ring wraps over steps 0 and 1, then 2 (waived): it leaves.
        for s in 4..7 {
            b.push(0, &tr(s, 0), 0.0);
        }
        assert_eq!((b.awaited_embeddings(), b.waived_embeddings(), b.embedded()), (4, 0, 0));
    }

    #[test]
    fn embeddings_are_stored_once_with_their_transition_and_leave_with_it() {
        let mut b = ReplayBuffer::new(2, 1, 4);
        b.push(0, &tr(0, 0), 0.0);
        assert_eq!(b.set_embedding(0, 0, &[1.0, 2.0]), EmbeddingOutcome::WrongSize, "no size fixed: nothing is stored");
        let mut b = ReplayBuffer::new(2, 1, 4);
        assert!(b.fix_emb_dim(2));
        assert_eq!(b.set_embedding(0, 0, &[1.0, 2.0]), EmbeddingOutcome::Unknown, "nothing stored yet");
        for s in 0..3 {
            b.push(0, &tr(s, 0), 0.0);
        }
        assert_eq!(b.set_embedding(0, 1, &[1.0, 2.0]), EmbeddingOutcome::Stored);
        assert_eq!(b.set_embedding(0, 1, &[9.0, 9.0]), EmbeddingOutcome::Duplicate);
        assert_eq!(b.set_embedding(0, 2, &[3.0]), EmbeddingOutcome::WrongSize);
        assert_eq!(b.set_embedding(1, 2, &[3.0, 4.0]), EmbeddingOutcome::Unknown, "another actor");
        assert_eq!(b.set_embedding(0, 3, &[3.0, 4.0]), EmbeddingOutcome::Unknown, "not received yet");
        assert_eq!(b.embedding(b.slot_of(0, 1).unwrap()), Some(&[1.0, 2.0][..]));
        assert_eq!(b.embedded(), 1);
        // The ring wraps: seq 1 is evicted by seq 5, and its embedding with it.
        for s in 3..6 {
            b.push(0, &tr(s, 0), 0.0);
        }
        assert_eq!(b.slot_of(0, 1), None);
        assert_eq!(b.embedded(), 0);
        assert_eq!(b.set_embedding(0, 1, &[1.0, 2.0]), EmbeddingOutcome::Unknown);
        assert_eq!(b.set_embedding(0, 5, &[5.0, 6.0]), EmbeddingOutcome::Stored);
        // Checkpoint columns carry them, and restore them.
        let c = b.columns();
        assert_eq!((c.emb_dim, c.embedded.clone()), (2, vec![0, 0, 0, 1]));
        let mut r = ReplayBuffer::new(2, 1, 4);
        r.extend(&c);
        assert_eq!(r.embedding(r.slot_of(0, 5).unwrap()), Some(&[5.0, 6.0][..]));
        assert_eq!((r.embedded(), r.embedding(r.slot_of(0, 4).unwrap())), (1, None));
    }
}
