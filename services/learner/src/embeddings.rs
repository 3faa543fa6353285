//! The embedding join: each frame embedding F_I(o_t) a labeller made is
//! stored with its transition in the replay buffer, once. An embedding may
//! arrive before its transition; it waits here until the transition does,
//! if it is of the buffer's size, of one of the run's actors and at most
//! `ahead` steps beyond the newest transition received: the waiting room
//! is bounded by `actors x ahead` embeddings, whatever a peer sends. An
//! embedding made for another learner epoch than its step's is dropped.

use crate::epochs::Epochs;
use crate::replay::{EmbeddingOutcome, ReplayBuffer};
use roved_proto::FrameEmbeddings;
use std::collections::HashMap;

/// What became of the frame embeddings the learner was sent.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EmbeddingCounts {
    pub stored: u64,
    /// For a transition that had one already (not stored again).
    pub duplicates: u64,
    /// For a transition no longer (or never) in the buffer.
    pub unknown: u64,
    /// Of a size other than the buffer's embeddings, or an inconsistent message.
    pub malformed: u64,
    /// For a step too far ahead of the transitions received, or of an
    /// actor not in the run.
    pub out_of_range: u64,
    /// Of a step made for another learner than the one that took it
    /// ([`crate::epochs`]).
    pub foreign_epoch: u64,
}

pub struct EmbeddingJoin {
    /// Embeddings of transitions not received yet, by (actor, seq).
    early: HashMap<(u32, u64), Vec<f32>>,
    counts: EmbeddingCounts,
    actors: u32,
    ahead: u64,
}

impl EmbeddingJoin {
    /// A join for actors `0..actors` whose embeddings may arrive up to
    /// `ahead` steps before their transitions.
    pub fn new(actors: u32, ahead: u64) -> Self {
        EmbeddingJoin { early: HashMap::new(), counts: EmbeddingCounts::default(), actors, ahead }
    }

    /// Embeddings waiting for their transitions.
    pub fn waiting(&self) -> usize {
        self.early.len()
    }

    pub fn counts(&self) -> EmbeddingCounts {
        self.counts
    }

    /// Stores `e`'s embeddings with their transitions; those of transitions
    /// not received yet (`seq >= received`) wait for them. Each transition
    /// keeps the first embedding it gets.
    pub fn offer(&mut self, e: &FrameEmbeddings, received: u64, epochs: &Epochs, replay: &mut ReplayBuffer) {
        if !e.is_consistent() || e.dim as usize != replay.emb_dim() {
            self.counts.malformed += 1;
            return;
        }
        if e.actor >= self.actors {
            self.counts.out_of_range += e.seqs.len() as u64;
            return;
        }
        let d = e.dim as usize;
        for (k, &seq) in e.seqs.iter().enumerate() {
            let v = &e.data.0[k * d..(k + 1) * d];
            if epochs.of(seq) != e.learner_epoch {
                self.counts.foreign_epoch += 1;
            } else if seq >= received.saturating_add(self.ahead) {
                self.counts.out_of_range += 1;
            } else if seq >= received {
                if self.early.insert((e.actor, seq), v.to_vec()).is_some() {
                    self.counts.duplicates += 1;
                }
            } else {
                self.store(e.actor, seq, v, replay);
            }
        }
    }

    /// Stores the waiting embeddings whose transitions have now arrived.
    pub fn release(&mut self, received: u64, replay: &mut ReplayBuffer) {
        if self.early.is_empty() {
            return;
        }
        let ready: Vec<(u32, u64)> = self.early.keys().filter(|(_, seq)| *seq < received).copied().collect();
        for key in ready {
            if let Some(e) = self.early.remove(&key) {
                self.store(key.0, key.1, &e, replay);
            }
        }
    }

    fn store(&mut self, actor: u32, seq: u64, v: &[f32], replay: &mut ReplayBuffer) {
        match replay.set_embedding(actor, seq, v) {
            EmbeddingOutcome::Stored => self.counts.stored += 1,
            EmbeddingOutcome::Duplicate => self.counts.duplicates += 1,
            EmbeddingOutcome::Unknown => self.counts.unknown += 1,
            EmbeddingOutcome::WrongSize => self.counts.malformed += 1,
        }
    }

    /// The heartbeat's figures (with the replay buffer's view of them).
    pub fn figures(&self, replay: &ReplayBuffer) -> Vec<(String, f64)> {
        let c = self.counts;
        vec![
            ("embedded".into(), replay.embedded() as f64),
            ("embedding_missing".into(), (replay.len() - replay.embedded()) as f64),
            ("embeddings_stored".into(), c.stored as f64),
            ("embedding_duplicates".into(), c.duplicates as f64),
            ("embedding_unknown".into(), c.unknown as f64),
            ("embedding_malformed".into(), c.malformed as f64),
            ("embedding_out_of_range".into(), c.out_of_range as f64),
            ("embedding_foreign_epoch".into(), c.foreign_epoch as f64),
            ("embeddings_waiting".into(), self.early.len() as f64),
            ("embedding_dim".into(), replay.emb_dim() as f64),
        ]
    }
}
