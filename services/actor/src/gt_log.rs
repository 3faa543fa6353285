//! The actor's record of the ground-truth reward of every step it took, so
//! that an oracle gateway that was down while steps went by can fetch them
//! again and still answer queries on them. Bounded by the run's length
//! (4 bytes a step); an actor started anew begins with an empty log.

use roved_proto::{GtLogReply, GtLogRequest, TransitionBatch, MAX_GT_LOG_STEPS};

pub struct GtLog {
    actor: u32,
    horizon: u64,
    /// Reward of step `seq`; NaN where this actor has not taken the step.
    rewards: Vec<f32>,
}

impl GtLog {
    /// The log of actor `actor` in a run of `horizon` env steps.
    pub fn new(actor: u32, horizon: u64) -> Self {
        GtLog { actor, horizon, rewards: Vec::new() }
    }

    /// Records the rewards of a batch this actor is sending.
    pub fn record(&mut self, batch: &TransitionBatch) {
        for t in batch.transitions.iter().filter(|t| t.seq < self.horizon) {
            let i = t.seq as usize;
            if self.rewards.len() <= i {
                self.rewards.resize(i + 1, f32::NAN);
            }
            self.rewards[i] = t.gt_reward;
        }
    }

    /// The rewards `req` asks for; a request for more than
    /// [`MAX_GT_LOG_STEPS`] steps or past the run's length is refused.
    pub fn answer(&self, req: &GtLogRequest) -> Result<GtLogReply, String> {
        if req.len > MAX_GT_LOG_STEPS {
            return Err(format!("asks {} steps; at most {MAX_GT_LOG_STEPS} a request", req.len));
        }
        let end = req.from_seq.checked_add(u64::from(req.len)).filter(|&e| e <= self.horizon);
        let Some(end) = end else {
            return Err(format!("steps {}+{} are past the run's {} steps", req.from_seq, req.len, self.horizon));
        };
        let rewards = (req.from_seq..end).map(|s| self.rewards.get(s as usize).copied().filter(|r| !r.is_nan())).collect();
        Ok(GtLogReply { actor: self.actor, from_seq: req.from_seq, rewards })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use roved_proto::{Floats, Transition};

    fn batch(seqs: std::ops::Range<u64>) -> TransitionBatch {
        let t = |seq| Transition {
            seq,
            episode: 0,
            t: seq as u32,
            obs: Floats(vec![]),
            action: Floats(vec![]),
            next_obs: Floats(vec![]),
            terminated: false,
            truncated: false,
            gt_reward: seq as f32 / 10.0,
            success: false,
        };
        TransitionBatch { actor: 2, transitions: seqs.map(t).collect(), learner_epoch: 0 }
    }

    #[test]
    fn the_log_answers_the_steps_it_took_and_none_for_the_rest() {
        let mut log = GtLog::new(2, 100);
        log.record(&batch(10..20));
        let r = log.answer(&GtLogRequest { from_seq: 18, len: 4 }).unwrap();
        assert_eq!((r.actor, r.from_seq), (2, 18));
        assert_eq!(r.rewards, vec![Some(1.8), Some(1.9), None, None]);
        assert_eq!(log.answer(&GtLogRequest { from_seq: 0, len: 2 }).unwrap().rewards, vec![None, None]);
    }

    #[test]
    fn requests_past_the_run_or_too_large_are_refused() {
        let log = GtLog::new(0, 100);
        assert!(log.answer(&GtLogRequest { from_seq: 99, len: 2 }).unwrap_err().contains("past the run"));
        assert!(log.answer(&GtLogRequest { from_seq: u64::MAX, len: 2 }).is_err());
        assert!(log.answer(&GtLogRequest { from_seq: 0, len: MAX_GT_LOG_STEPS + 1 }).unwrap_err().contains("at most"));
        assert_eq!(log.answer(&GtLogRequest { from_seq: 98, len: 2 }).unwrap().rewards.len(), 2);
    }
}
