//! Which learner each stored step was made for. Every learner process has
//! an epoch ([`roved_proto::RunControl::learner_epoch`], the Unix time in
//! nanoseconds of its start), and an actor stamps its batches with the
//! epoch of the learner it steps for. A learner resumed from a checkpoint
//! at step C expects the steps from C again, from an actor started anew;
//! so steps (and frame embeddings of steps) from C on are taken only with
//! its own epoch, while the checkpoint's steps below C keep the epochs
//! they were made under, and embeddings of those still come in from
//! labellers that had them queued.

use serde::{Deserialize, Serialize};

/// A new learner process's epoch: the wall clock in nanoseconds, so that a
/// learner started later has a larger one; never 0 (which an actor reads as
/// "none seen yet").
pub fn new_epoch() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(1, |d| d.as_nanos() as u64).max(1)
}

/// The epoch of every step: spans `(first seq, epoch)`, ascending, each
/// running to the next one's first seq, the last open-ended.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Epochs {
    spans: Vec<(u64, u64)>,
}

impl Epochs {
    /// A learner with `epoch` takes the steps from `from_seq` on. Spans of
    /// steps no longer stored (below `oldest_stored`) are forgotten, so the
    /// list stays as short as the restarts the buffer still holds steps of.
    pub fn begin(&mut self, from_seq: u64, epoch: u64, oldest_stored: u64) {
        self.spans.retain(|&(first, _)| first < from_seq);
        self.spans.push((from_seq, epoch));
        while self.spans.len() > 1 && self.spans[1].0 <= oldest_stored {
            self.spans.remove(0);
        }
    }

    /// The epoch steps are taken with now (0 before any [`Epochs::begin`]).
    pub fn current(&self) -> u64 {
        self.spans.last().map_or(0, |&(_, e)| e)
    }

    /// The epoch step `seq` was (or will be) made under.
    pub fn of(&self, seq: u64) -> u64 {
        match self.spans.partition_point(|&(first, _)| first <= seq) {
            0 => self.spans.first().map_or(0, |&(_, e)| e),
            k => self.spans[k - 1].1,
        }
    }

    /// The first step of the current epoch (0 before any).
    pub fn current_from(&self) -> u64 {
        self.spans.last().map_or(0, |&(first, _)| first)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_step_has_the_epoch_of_the_learner_that_took_it() {
        let mut e = Epochs::default();
        assert_eq!((e.current(), e.of(5)), (0, 0));
        e.begin(0, 100, 0);
        e.begin(1_000, 200, 0); // resumed at step 1,000
        e.begin(1_500, 300, 0);
        assert_eq!([e.of(0), e.of(999), e.of(1_000), e.of(1_499), e.of(1_500), e.of(9_999)], [100, 100, 200, 200, 300, 300]);
        assert_eq!((e.current(), e.current_from()), (300, 1_500));
    }

    #[test]
    fn a_resume_before_a_later_span_drops_it_and_old_spans_go_with_their_steps() {
        let mut e = Epochs::default();
        e.begin(0, 100, 0);
        e.begin(2_000, 200, 0);
        // A checkpoint from step 1,500 (written before the 200 learner
        // began) is resumed: its steps from 1,500 are taken again.
        e.begin(1_500, 300, 0);
        assert_eq!(e.spans, [(0, 100), (1_500, 300)]);
        // Once the buffer holds only steps from 1,500 on, the first span goes.
        e.begin(4_000, 400, 1_500);
        assert_eq!(e.spans, [(1_500, 300), (4_000, 400)]);
    }
}
