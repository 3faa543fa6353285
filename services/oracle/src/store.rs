//! Ground-truth rewards the gateway saw on the transition stream, by actor
//! and step, and the recent episode returns (the teacher's margin).

use roved_proto::{SegmentRef, TransitionBatch};
use std::collections::{HashMap, VecDeque};

#[derive(Default)]
struct ActorLog {
    /// Reward of step `seq`; NaN where the step never arrived.
    rewards: Vec<f32>,
    episode_return: f64,
}

#[derive(Default)]
pub struct GtStore {
    actors: HashMap<u32, ActorLog>,
    /// Returns of the last 10 finished episodes (B-Pref's window).
    recent_returns: VecDeque<f64>,
}

impl GtStore {
    pub fn observe(&mut self, batch: &TransitionBatch) {
        let log = self.actors.entry(batch.actor).or_default();
        for t in &batch.transitions {
            let i = t.seq as usize;
            if log.rewards.len() <= i {
                log.rewards.resize(i + 1, f32::NAN);
            }
            log.rewards[i] = t.gt_reward;
            log.episode_return += t.gt_reward as f64;
            if t.truncated || t.terminated {
                self.recent_returns.push_back(log.episode_return);
                if self.recent_returns.len() > 10 {
                    self.recent_returns.pop_front();
                }
                log.episode_return = 0.0;
            }
        }
    }

    /// The per-step rewards of a segment, if every step is known.
    pub fn segment(&self, s: &SegmentRef) -> Option<Vec<f32>> {
        let log = self.actors.get(&s.actor)?;
        let (a, b) = (s.start_seq as usize, s.start_seq as usize + s.len as usize);
        let r = log.rewards.get(a..b)?;
        (!r.iter().any(|x| x.is_nan())).then(|| r.to_vec())
    }

    /// Mean of the recent episode returns (0 before any episode ended).
    pub fn mean_episode_return(&self) -> f64 {
        if self.recent_returns.is_empty() {
            0.0
        } else {
            self.recent_returns.iter().sum::<f64>() / self.recent_returns.len() as f64
        }
    }
}
