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

impl Timing {
    /// Each part by the name the heartbeat gives it, in seconds.
    pub fn parts(&self) -> [(&'static str, f64); 8] {
        [
            ("sac_s", self.sac.as_secs_f64()),
            ("entropy_s", self.entropy.as_secs_f64()),
            ("reward_train_s", self.reward_train.as_secs_f64()),
            ("relabel_s", self.relabel.as_secs_f64()),
            ("pair_sampling_s", self.pair_sampling.as_secs_f64()),
            ("adapt_s", self.adapt.as_secs_f64()),
            ("frame_wait_s", self.frame_wait.as_secs_f64()),
            ("vle_label_s", self.vle_label.as_secs_f64()),
        ]
    }
}

/// Each part's growth from the reading `earlier` to the reading `now` of
/// the same parts (in the same order); zero for a part that did not grow.
pub fn parts_since<'a>(now: &[(&'a str, f64)], earlier: &[(&str, f64)]) -> Vec<(&'a str, f64)> {
    now.iter().zip(earlier).map(|(&(name, s), &(_, e))| (name, (s - e).max(0.0))).collect()
}

/// The parts that took any time, as `name=seconds` with two decimals,
/// space-separated: one line of the learner's log per feedback round.
pub fn parts_line(parts: &[(&str, f64)]) -> String {
    let shown: Vec<String> = parts.iter().filter(|(_, s)| *s >= 0.005).map(|(n, s)| format!("{n}={s:.2}")).collect();
    shown.join(" ")
}

/// The learner's running statistics.
#[derive(Debug, Clone, Default)]
pub struct Stats {
    pub(crate) timing: Timing,
    pub(crate) reward_history: Vec<RewardTrainStats>,
    pub(crate) last_update: UpdateStats,
    /// The mean reward of the last SAC batch, as SAC trained on it (times
    /// `sac.reward_scale`).
    pub(crate) last_batch_reward: f32,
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
        let mut v: Vec<(String, f64)> = t.parts().iter().map(|(n, s)| (n.to_string(), *s)).collect();
        v.extend([
            ("reward_rounds".to_string(), self.reward_history.len() as f64),
            ("reward_first_loss".into(), first_loss),
            ("reward_last_loss".into(), last.last_loss as f64),
            ("reward_accuracy".into(), last.accuracy as f64),
            ("critic_loss".into(), self.last_update.critic_loss as f64),
            ("alpha".into(), self.last_update.alpha as f64),
            ("sac_batch_reward".into(), self.last_batch_reward as f64),
            ("rejected_transitions".into(), self.rejected_transitions as f64),
            ("foreign_epoch_steps".into(), self.foreign_epoch_steps as f64),
            ("frame_wait_timeouts".into(), self.frame_wait_timeouts as f64),
            ("vle_pairs_labelled".into(), self.vle_pairs_labelled as f64),
            (
                "vle_label_ms_per_pair".into(),
                if self.vle_pairs_labelled > 0 { 1e3 * t.vle_label.as_secs_f64() / self.vle_pairs_labelled as f64 } else { f64::NAN },
            ),
        ]);
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(n: u64) -> Duration {
        Duration::from_millis(n)
    }

    fn part(parts: &[(&str, f64)], name: &str) -> f64 {
        parts.iter().find(|(n, _)| *n == name).map(|(_, s)| *s).unwrap_or(f64::NAN)
    }

    #[test]
    fn since_gives_each_parts_growth_between_two_readings() {
        let earlier = Timing { sac: ms(1_000), reward_train: ms(500), adapt: ms(40), ..Timing::default() };
        let now = Timing { sac: ms(3_500), reward_train: ms(500), adapt: ms(100), vle_label: ms(7), ..Timing::default() };
        let d = parts_since(&now.parts(), &earlier.parts());
        assert_eq!(part(&d, "sac_s"), 2.5);
        assert_eq!(part(&d, "reward_train_s"), 0.0);
        assert!((part(&d, "adapt_s") - 0.06).abs() < 1e-9);
        assert!((part(&d, "vle_label_s") - 0.007).abs() < 1e-9);
        assert_eq!(part(&d, "relabel_s"), 0.0);
    }

    #[test]
    fn since_an_unrelated_later_reading_is_zero_not_a_wrap() {
        let later = Timing { sac: ms(9_000), ..Timing::default() };
        assert_eq!(part(&parts_since(&Timing { sac: ms(1_000), ..Timing::default() }.parts(), &later.parts()), "sac_s"), 0.0);
    }

    #[test]
    fn the_round_line_shows_only_parts_that_took_time_with_two_decimals() {
        let d = Timing { sac: ms(2_504), adapt: ms(60), vle_label: ms(4), ..Timing::default() };
        assert_eq!(parts_line(&d.parts()), "sac_s=2.50 adapt_s=0.06");
        assert_eq!(parts_line(&Timing::default().parts()), "");
    }

    #[test]
    fn the_heartbeat_names_every_timed_part_once() {
        let f = Stats::default().figures();
        for (name, _) in Timing::default().parts() {
            assert_eq!(f.iter().filter(|(n, _)| n == name).count(), 1, "{name}");
        }
    }
}
