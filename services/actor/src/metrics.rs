//! What the actor puts on `/metrics` (`roved_actor_*`): the steps and
//! episodes it sends and the outcome of each evaluation.

use crate::actor::Outgoing;
use prometheus::{Gauge, IntCounter, IntCounterVec};
use roved_runtime::metrics::Metrics;

#[derive(Clone)]
pub struct ActorMetrics {
    steps: IntCounter,
    states: IntCounter,
    episodes: IntCounterVec,
    episode_return: Gauge,
    evaluations: IntCounter,
    eval_success: Gauge,
    eval_return: Gauge,
    policy_version: Gauge,
}

impl ActorMetrics {
    pub fn new(m: &Metrics) -> Self {
        let counter = |name: &str, help: &str| m.int_counter(name, help);
        ActorMetrics {
            steps: counter("actor_env_steps_total", "Environment steps taken and sent"),
            states: counter("actor_states_total", "Simulator states sent for frames"),
            episodes: m.counter_vec("actor_episodes_total", "Training episodes ended, by success (max over the episode of info['success'])", &["success"]),
            episode_return: m.gauge("actor_episode_return", "Ground-truth return of the latest training episode"),
            evaluations: counter("actor_evaluations_total", "Evaluations run (deterministic policy)"),
            eval_success: m.gauge("actor_eval_success_rate", "Success rate of the latest evaluation"),
            eval_return: m.gauge("actor_eval_return", "Mean ground-truth return of the latest evaluation's episodes"),
            policy_version: m.gauge("actor_eval_policy_version", "Policy version the latest evaluation ran"),
        }
    }

    /// Counts what the actor is about to send.
    pub fn observe(&self, o: &Outgoing) {
        match o {
            Outgoing::Transitions(b) => self.steps.inc_by(b.transitions.len() as u64),
            Outgoing::States(s) => self.states.inc_by(s.frames.len() as u64),
            Outgoing::Episode(e) => {
                self.episodes.with_label_values(&[if e.success { "true" } else { "false" }]).inc();
                self.episode_return.set(e.gt_return as f64);
            }
            Outgoing::Eval(e) => {
                self.evaluations.inc();
                self.eval_success.set(e.success_rate as f64);
                self.eval_return.set(e.mean_return as f64);
                self.policy_version.set(e.policy_version as f64);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use roved_proto::{EpisodeResult, EvalResult, Transition, TransitionBatch};

    #[test]
    fn steps_episodes_and_evaluations_are_counted_as_they_are_sent() {
        let m = Metrics::new("actor");
        let a = ActorMetrics::new(&m);
        a.observe(&Outgoing::Transitions(TransitionBatch { actor: 0, transitions: vec![Transition::default(); 7], learner_epoch: 0 }));
        let ep = |success, gt_return| EpisodeResult { actor: 0, episode: 0, env_steps: 500, length: 500, gt_return, success };
        a.observe(&Outgoing::Episode(ep(true, 40.0)));
        a.observe(&Outgoing::Episode(ep(false, 12.5)));
        a.observe(&Outgoing::Eval(EvalResult { actor: 0, env_steps: 500, policy_version: 9, episodes: 10, success_rate: 0.3, mean_return: 81.0 }));
        let text = m.render();
        for want in [
            "roved_actor_env_steps_total{service=\"actor\"} 7",
            "roved_actor_episodes_total{success=\"true\",service=\"actor\"} 1",
            "roved_actor_episodes_total{success=\"false\",service=\"actor\"} 1",
            "roved_actor_episode_return{service=\"actor\"} 12.5",
            "roved_actor_evaluations_total{service=\"actor\"} 1",
            "roved_actor_eval_success_rate{service=\"actor\"} 0.3",
            "roved_actor_eval_return{service=\"actor\"} 81",
            "roved_actor_eval_policy_version{service=\"actor\"} 9",
        ] {
            assert!(text.contains(want), "{want} not in\n{text}");
        }
    }
}
