//! What the learner lets into its queues: a message is checked against
//! what the run allows before it is queued, so that a hostile or broken
//! peer can neither steer the learner nor make its queues hold more than
//! their bound of messages of bounded size.

use roved_proto::{FrameEmbeddings, TransitionBatch};
use roved_runtime::config::RunConfig;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Admission {
    actors: u32,
    /// Steps are below this (the run's length).
    horizon: u64,
    obs_dim: usize,
    act_dim: usize,
    /// Transitions per batch at most (the actor sends `actor.transition_batch`).
    max_batch: usize,
    /// The frame embeddings' size (0: none expected).
    emb_dim: usize,
    /// Frames per embeddings message at most (the router sends a job's).
    max_frames: usize,
}

impl Admission {
    pub fn new(cfg: &RunConfig, obs_dim: usize, act_dim: usize, emb_dim: usize) -> Self {
        Admission {
            actors: cfg.actor.count,
            horizon: cfg.run.total_env_steps,
            obs_dim,
            act_dim,
            max_batch: cfg.actor.transition_batch,
            emb_dim,
            max_frames: cfg.vle.frames_per_job,
        }
    }

    /// Why a transition batch is refused (a metric reason), if it is.
    pub fn transitions(&self, b: &TransitionBatch) -> Result<(), &'static str> {
        if b.actor >= self.actors {
            return Err("unknown_actor");
        }
        if b.transitions.len() > self.max_batch {
            return Err("batch_too_large");
        }
        for t in &b.transitions {
            if t.seq >= self.horizon {
                return Err("seq_beyond_horizon");
            }
            if t.obs.0.len() != self.obs_dim || t.next_obs.0.len() != self.obs_dim || t.action.0.len() != self.act_dim {
                return Err("wrong_size");
            }
            if !(t.obs.0.iter().chain(&t.next_obs.0).chain(&t.action.0).all(|x| x.is_finite()) && t.gt_reward.is_finite()) {
                return Err("not_finite");
            }
        }
        Ok(())
    }

    /// Why a frame-embeddings message is refused, if it is.
    pub fn embeddings(&self, e: &FrameEmbeddings) -> Result<(), &'static str> {
        if e.actor >= self.actors {
            return Err("unknown_actor");
        }
        if self.emb_dim == 0 || e.dim as usize != self.emb_dim || !e.is_consistent() {
            return Err("wrong_size");
        }
        if e.seqs.len() > self.max_frames {
            return Err("too_many_frames");
        }
        if e.seqs.iter().any(|&s| s >= self.horizon) {
            return Err("seq_beyond_horizon");
        }
        if !e.data.0.iter().all(|x| x.is_finite()) {
            return Err("not_finite");
        }
        Ok(())
    }
}

/// Messages the learner's transition and embedding queues hold at most:
/// the actor runs at most `actor.max_lead` steps ahead of the learner, so
/// four times that in batches (and as many embedding jobs) is never
/// reached by the run's own services.
pub fn queue_bounds(cfg: &RunConfig) -> (usize, usize) {
    let batches = (cfg.actor.max_lead as usize + cfg.actor.transition_batch) / cfg.actor.transition_batch.max(1);
    let jobs = (cfg.actor.max_lead as usize + cfg.actor.transition_batch) / cfg.vle.frames_per_job.max(1);
    (4 * batches + 16, 4 * jobs + 64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use roved_proto::{Floats, Transition};

    fn admission() -> Admission {
        let mut c = RunConfig::default();
        c.run.total_env_steps = 1000;
        Admission::new(&c, 3, 2, 4)
    }

    fn batch(actor: u32, seqs: std::ops::Range<u64>) -> TransitionBatch {
        let transitions = seqs
            .map(|seq| Transition { seq, obs: Floats(vec![0.0; 3]), next_obs: Floats(vec![0.0; 3]), action: Floats(vec![0.0; 2]), ..Default::default() })
            .collect();
        TransitionBatch { actor, transitions, learner_epoch: 0 }
    }

    #[test]
    fn transitions_outside_what_the_run_allows_are_refused_with_the_reason() {
        let a = admission();
        assert_eq!(a.transitions(&batch(0, 0..50)), Ok(()));
        assert_eq!(a.transitions(&batch(1, 0..5)), Err("unknown_actor"));
        assert_eq!(a.transitions(&batch(0, 0..51)), Err("batch_too_large"));
        assert_eq!(a.transitions(&batch(0, 999..1001)), Err("seq_beyond_horizon"));
        let mut b = batch(0, 0..2);
        b.transitions[1].obs = Floats(vec![0.0; 100_000]);
        assert_eq!(a.transitions(&b), Err("wrong_size"));
        let mut b = batch(0, 0..2);
        b.transitions[0].action.0[1] = f32::INFINITY;
        assert_eq!(a.transitions(&b), Err("not_finite"));
    }

    #[test]
    fn embeddings_of_another_size_too_many_or_from_the_far_future_are_refused() {
        let a = admission();
        let e = |dim: u32, seqs: Vec<u64>| FrameEmbeddings {
            job_id: 0,
            actor: 0,
            data: Floats(vec![0.5; seqs.len() * dim as usize]),
            seqs,
            dim,
            replica: "r".into(),
            backbone: "b".into(),
            learner_epoch: 0,
        };
        assert_eq!(a.embeddings(&e(4, vec![1, 2])), Ok(()));
        assert_eq!(a.embeddings(&e(100_000, vec![1])), Err("wrong_size"));
        assert_eq!(a.embeddings(&e(4, (0..26).collect())), Err("too_many_frames"));
        assert_eq!(a.embeddings(&e(4, vec![u64::MAX])), Err("seq_beyond_horizon"));
        assert_eq!(a.embeddings(&FrameEmbeddings { actor: 9, ..e(4, vec![1]) }), Err("unknown_actor"));
        assert_eq!(Admission::new(&RunConfig::default(), 3, 2, 0).embeddings(&e(4, vec![1])), Err("wrong_size"), "none expected");
    }

    #[test]
    fn queue_bounds_leave_room_for_the_actors_lead() {
        let (batches, jobs) = queue_bounds(&RunConfig::default());
        // Default lead 500 steps, batches of 50, jobs of 25 frames.
        assert_eq!((batches, jobs), (4 * 11 + 16, 4 * 22 + 64));
    }
}
