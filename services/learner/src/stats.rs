//! What the learner counts about its own work, for the heartbeat.

use crate::reward_model::RewardTrainStats;
use crate::sac::UpdateStats;
use std::time::Duration;

/// Where the learner's algorithm time went.
#[derive(Debug, Clone, Copy, Default)]
pub struct Timing {
    /// SAC updates (without the entropy reward's k-NN search).
    pub sac: Duration,
    /// The k-NN state-entropy reward of the unsupervised phase.
    pub entropy: Duration,
    pub reward_train: Duration,
    pub relabel: Duration,
    /// Pair sampling, with ROVED's VLE labels and filter evidence.
    pub pair_sampling: Duration,
    /// ROVED's adapter training.
    pub adapt: Duration,
    /// ROVED rounds waiting for the last frame embeddings.
    pub frame_wait: Duration,
    /// ROVED's VLE labels of the rounds' pairs (Eq. 4-5: frame embeddings
    /// gathered, the adapters' pass, returns and labels).
    pub vle_label: Duration,
}

/// The learner's running statistics.
#[derive(Debug, Clone, Default)]
pub struct Stats {
    pub(crate) timing: Timing,
    pub(crate) reward_history: Vec<RewardTrainStats>,
    pub(crate) last_update: UpdateStats,
    pub(crate) rejected_transitions: u64,
    /// Steps of batches made for another learner epoch (dropped).
    pub(crate) foreign_epoch_steps: u64,
    /// Pairs the VLE labelled (with their evidence).
    pub(crate) vle_pairs_labelled: u64,
    /// ROVED rounds that began after `vle.drain_timeout_s` with steps still
    /// lacking their frame embeddings (their pairs drawn among the steps
    /// embedded by then): frames lost, or labellers far behind the actor.
    pub(crate) frame_wait_timeouts: u64,
}

impl Stats {
    pub fn timing(&self) -> Timing {
        self.timing
    }

    /// One entry per reward-model update, oldest first.
    pub fn reward_history(&self) -> &[RewardTrainStats] {
        &self.reward_history
    }

    /// Transitions refused (out of order or misshapen).
    pub fn rejected_transitions(&self) -> u64 {
        self.rejected_transitions
    }

    pub fn figures(&self) -> Vec<(String, f64)> {
        let first_loss = self.reward_history.first().map(|s| s.first_loss as f64).unwrap_or(f64::NAN);
        let last = self.reward_history.last().copied().unwrap_or_default();
        let t = self.timing;
        vec![
            ("reward_rounds".into(), self.reward_history.len() as f64),
            ("reward_first_loss".into(), first_loss),
            ("reward_last_loss".into(), last.last_loss as f64),
            ("reward_accuracy".into(), last.accuracy as f64),
            ("critic_loss".into(), self.last_update.critic_loss as f64),
            ("alpha".into(), self.last_update.alpha as f64),
            ("rejected_transitions".into(), self.rejected_transitions as f64),
            ("foreign_epoch_steps".into(), self.foreign_epoch_steps as f64),
            ("sac_s".into(), t.sac.as_secs_f64()),
            ("entropy_s".into(), t.entropy.as_secs_f64()),
            ("reward_train_s".into(), t.reward_train.as_secs_f64()),
            ("relabel_s".into(), t.relabel.as_secs_f64()),
            ("pair_sampling_s".into(), t.pair_sampling.as_secs_f64()),
            ("adapt_s".into(), t.adapt.as_secs_f64()),
            ("frame_wait_s".into(), t.frame_wait.as_secs_f64()),
            ("frame_wait_timeouts".into(), self.frame_wait_timeouts as f64),
            ("vle_label_s".into(), t.vle_label.as_secs_f64()),
            ("vle_pairs_labelled".into(), self.vle_pairs_labelled as f64),
            (
                "vle_label_ms_per_pair".into(),
                if self.vle_pairs_labelled > 0 { 1e3 * t.vle_label.as_secs_f64() / self.vle_pairs_labelled as f64 } else { f64::NAN },
            ),
        ]
    }
}
