//! When the learner publishes policy weights and writes checkpoints.

use std::time::{Duration, Instant};

/// A policy snapshot goes out every `publish_every` SAC updates, and again
/// after `resend_after` without one (so an actor that (re)joins gets the
/// current weights even while training waits for labels); a checkpoint is
/// written every `checkpoint_every` env steps (0: only at the end and on
/// shutdown).
#[derive(Debug, Clone)]
pub struct Cadence {
    publish_every: u64,
    resend_after: Duration,
    last_published: Option<Instant>,
    checkpoint_every: u64,
    next_checkpoint: u64,
}

impl Cadence {
    /// The cadence of a learner that has processed `processed` steps.
    pub fn new(publish_every: u64, resend_after: Duration, checkpoint_every: u64, processed: u64) -> Self {
        let next_checkpoint = processed.checked_div(checkpoint_every).map_or(u64::MAX, |q| (q + 1) * checkpoint_every);
        Cadence { publish_every: publish_every.max(1), resend_after, last_published: None, checkpoint_every, next_checkpoint }
    }

    /// Whether the SAC update count moving from `before` to `after` crossed
    /// a multiple of `publish_every`.
    pub fn publish_due(&self, before: u64, after: u64) -> bool {
        after > before && after / self.publish_every > before / self.publish_every
    }

    /// Whether the last snapshot went out more than `resend_after` ago.
    pub fn resend_due(&self, now: Instant) -> bool {
        self.last_published.is_some_and(|t| now.duration_since(t) >= self.resend_after)
    }

    pub fn published(&mut self, now: Instant) {
        self.last_published = Some(now);
    }

    /// Whether a checkpoint is due at `processed` steps; if so, the next
    /// one is scheduled.
    pub fn checkpoint_due(&mut self, processed: u64) -> bool {
        if processed < self.next_checkpoint {
            return false;
        }
        self.next_checkpoint = (processed / self.checkpoint_every + 1) * self.checkpoint_every;
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_go_out_when_the_update_count_crosses_a_multiple() {
        let c = Cadence::new(100, Duration::from_secs(5), 0, 0);
        assert!(!c.publish_due(0, 0));
        assert!(!c.publish_due(98, 99));
        assert!(c.publish_due(99, 100));
        assert!(c.publish_due(95, 105), "several updates in one step");
        assert!(!c.publish_due(100, 101));
    }

    #[test]
    fn unchanged_weights_are_sent_again_after_a_while() {
        let mut c = Cadence::new(100, Duration::from_secs(5), 0, 0);
        let t = Instant::now();
        assert!(!c.resend_due(t), "nothing sent yet: nothing to send again");
        c.published(t);
        assert!(!c.resend_due(t + Duration::from_secs(4)));
        assert!(c.resend_due(t + Duration::from_secs(5)));
    }

    #[test]
    fn checkpoints_every_n_steps_from_where_a_resumed_run_stands() {
        let mut c = Cadence::new(1, Duration::from_secs(1), 1000, 2500);
        assert!(!c.checkpoint_due(2999));
        assert!(c.checkpoint_due(3000));
        assert!(!c.checkpoint_due(3000), "once per multiple");
        assert!(c.checkpoint_due(4000));
        let mut never = Cadence::new(1, Duration::from_secs(1), 0, 0);
        assert!(!never.checkpoint_due(u64::MAX - 1));
    }
}
