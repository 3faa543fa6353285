//! Fixtures shared by the learner's unit tests.

use crate::Learner;
use roved_proto::{Floats, Transition, TransitionBatch};
use roved_runtime::config::{Method, RunConfig};

/// A run small enough to drive to its end in a unit test: 1,000 steps,
/// 100 seed and 100 unsupervised steps, one-layer nets of 16, segments of
/// 5, 10 initial pairs then 8 every 300 steps, a budget of 30.
pub(crate) fn tiny_config(method: Method) -> RunConfig {
    let mut c = RunConfig::default();
    c.run.method = method;
    c.run.total_env_steps = 1000;
    c.actor.num_seed_steps = 100;
    c.actor.max_lead = 50;
    c.unsup.steps = 100;
    c.sac.hidden = 16;
    c.sac.layers = 1;
    c.sac.batch_size = 8;
    c.reward.hidden = 16;
    c.reward.layers = 1;
    c.reward.segment_len = 5;
    c.reward.batch_size = 4;
    c.reward.steps_per_update = 3;
    c.feedback.initial_pairs = 10;
    c.feedback.every = 300;
    c.feedback.pairs_per_round = 8;
    c.sac.reset_updates = 2;
    c.oracle.budget = 30;
    c
}

/// Steps `from..to` of actor 0 for a learner of obs size 3 and action size
/// 2: episodes of 50 steps, obs `seq / 1000`, ground-truth reward 7.
pub(crate) fn steps(from: u64, to: u64) -> TransitionBatch {
    let transitions = (from..to)
        .map(|seq| Transition {
            seq,
            episode: seq / 50,
            t: (seq % 50) as u32,
            obs: Floats(vec![seq as f32 / 1000.0; 3]),
            action: Floats(vec![0.5; 2]),
            next_obs: Floats(vec![(seq + 1) as f32 / 1000.0; 3]),
            truncated: seq % 50 == 49,
            gt_reward: 7.0,
            ..Default::default()
        })
        .collect();
    TransitionBatch { actor: 0, transitions, learner_epoch: 0 }
}

/// The learner's heartbeat figure `name`; a test fails if there is none.
pub(crate) fn figure(l: &Learner, name: &str) -> f64 {
    l.figures().into_iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("no figure {name}")).1
}
