//! Which of the learner's heartbeat figures an operator watches on
//! `/metrics`, under Prometheus names (`roved_learner_*`), and the
//! families that count rounds and labels as they are taken.

use prometheus::{Histogram, IntCounterVec};
use roved_proto::{LabelBatch, LabelSource};
use roved_runtime::metrics::{Export, Metrics};
use std::time::Duration;

/// The learner's figures on `/metrics`.
pub const EXPORTS: &[Export] = &[
    Export::counter("env_steps", "learner_env_steps_total", "Environment steps the learner has stored and trained on"),
    Export::counter("received", "learner_transitions_received_total", "Transitions received from the actors"),
    Export::counter("rejected_transitions", "learner_transitions_dropped_total", "Transitions dropped, by reason").label("reason", "out_of_order"),
    Export::counter("foreign_epoch_steps", "learner_transitions_dropped_total", "Transitions dropped, by reason").label("reason", "foreign_epoch"),
    Export::counter("updates", "learner_sac_updates_total", "SAC gradient updates"),
    Export::gauge("critic_loss", "learner_sac_critic_loss", "The critic's loss at the latest SAC update"),
    Export::gauge("alpha", "learner_sac_alpha", "SAC's entropy temperature at the latest update"),
    Export::gauge("sac_batch_reward", "learner_sac_batch_reward", "The mean reward of the latest SAC batch, as SAC trained on it (times sac.reward_scale)"),
    Export::counter("reward_rounds", "learner_reward_updates_total", "Reward-model trainings (one a feedback round)"),
    Export::gauge("reward_last_loss", "learner_reward_loss", "The reward ensemble's Bradley-Terry loss over the last tenth of its latest training's steps"),
    Export::gauge("reward_accuracy", "learner_reward_accuracy", "The reward ensemble's accuracy on its preference buffer after its latest training"),
    Export::gauge("prefs", "learner_preferences", "Labelled pairs in the preference buffer"),
    Export::gauge("oracle_used", "learner_oracle_used", "Oracle queries spent, as the router last reported"),
    Export::gauge("oracle_budget", "learner_oracle_budget", "The oracle budget, as the router last reported"),
    Export::counter("label_rounds", "learner_label_rounds_total", "Feedback rounds by outcome").label("outcome", "answered"),
    Export::counter("label_rounds_abandoned", "learner_label_rounds_total", "Feedback rounds by outcome").label("outcome", "abandoned"),
    Export::gauge("labels_pending", "learner_labels_pending", "Pairs of the round waiting for labels"),
    Export::counter("vle_trusted", "learner_vle_verdicts_total", "ROVED: VLE-labelled pairs by the filter's verdict (Eq. 7-9)").label("verdict", "trusted"),
    Export::counter("vle_flipped", "learner_vle_verdicts_total", "ROVED: VLE-labelled pairs by the filter's verdict (Eq. 7-9)").label("verdict", "flipped"),
    Export::counter("vle_uncertain", "learner_vle_verdicts_total", "ROVED: VLE-labelled pairs by the filter's verdict (Eq. 7-9)").label("verdict", "uncertain"),
    Export::counter("vle_pairs_labelled", "learner_vle_pairs_labelled_total", "ROVED: pairs the VLE labelled (Eq. 4-5)"),
    Export::gauge("tau_lower", "learner_filter_tau_lower", "ROVED: the filter's lower threshold (Eq. 8)"),
    Export::gauge("adapt_pref_loss", "learner_adapter_loss", "ROVED: the adapters' losses at their latest training").label("loss", "preference"),
    Export::gauge("adapt_invdyn_loss", "learner_adapter_loss", "ROVED: the adapters' losses at their latest training").label("loss", "inverse_dynamics"),
    Export::counter("sac_s", "learner_compute_seconds_total", "Learner thread time by part").label("part", "sac"),
    Export::counter("entropy_s", "learner_compute_seconds_total", "Learner thread time by part").label("part", "entropy"),
    Export::counter("reward_train_s", "learner_compute_seconds_total", "Learner thread time by part").label("part", "reward_train"),
    Export::counter("relabel_s", "learner_compute_seconds_total", "Learner thread time by part").label("part", "relabel"),
    Export::counter("pair_sampling_s", "learner_compute_seconds_total", "Learner thread time by part").label("part", "pair_sampling"),
    Export::counter("adapt_s", "learner_compute_seconds_total", "Learner thread time by part").label("part", "adapt"),
    Export::counter("vle_label_s", "learner_compute_seconds_total", "Learner thread time by part").label("part", "vle_label"),
    Export::counter("frame_wait_s", "learner_compute_seconds_total", "Learner thread time by part").label("part", "frame_wait"),
    Export::counter("label_wait_s", "learner_compute_seconds_total", "Learner thread time by part").label("part", "label_wait"),
    Export::counter("ingest_s", "learner_compute_seconds_total", "Learner thread time by part").label("part", "ingest"),
    Export::counter("publish_s", "learner_compute_seconds_total", "Learner thread time by part").label("part", "publish"),
    Export::counter("idle_s", "learner_compute_seconds_total", "Learner thread time by part").label("part", "idle"),
    Export::counter(
        "frame_wait_timeouts",
        "learner_frame_wait_timeouts_total",
        "ROVED rounds begun after vle.drain_timeout_s with frames still unembedded (lost frames, or labellers far behind)",
    ),
    Export::gauge("embedded", "learner_frames_embedded", "Stored transitions that hold their frame's embedding"),
    Export::gauge("embedding_missing", "learner_frames_missing", "Stored transitions still waiting for their frame's embedding"),
    Export::gauge(
        "embedding_missing_before_resume",
        "learner_frames_not_waited_for",
        "Steps taken from a checkpoint without their frame's embedding: no round waits for them (lost with a router stopped too)",
    ),
    Export::counter("embeddings_stored", "learner_frame_embeddings_total", "Frame embeddings stored with their transitions"),
    Export::counter("embedding_duplicates", "learner_frame_embeddings_dropped_total", "Frame embeddings dropped, by reason").label("reason", "duplicate"),
    Export::counter("embedding_unknown", "learner_frame_embeddings_dropped_total", "Frame embeddings dropped, by reason").label("reason", "unknown"),
    Export::counter("embedding_out_of_range", "learner_frame_embeddings_dropped_total", "Frame embeddings dropped, by reason").label("reason", "out_of_range"),
    Export::counter("embedding_malformed", "learner_frame_embeddings_dropped_total", "Frame embeddings dropped, by reason").label("reason", "malformed"),
    Export::counter("embedding_foreign_epoch", "learner_frame_embeddings_dropped_total", "Frame embeddings dropped, by reason")
        .label("reason", "foreign_epoch"),
    Export::counter("transition_bytes_received", "learner_transition_bytes_total", "Payload bytes of transition batches received"),
];

/// The rounds' families: counted when a round's labels are trained on.
#[derive(Clone)]
pub struct RoundMetrics {
    /// `roved_learner_labels_total{source}`: labels trained on by source
    /// (`oracle`, `vle`, `vle-flipped`) and pairs left unlabelled (`none`).
    labels: IntCounterVec,
    /// `roved_learner_label_round_seconds`: from a round's first ask to
    /// its labels, retries included.
    seconds: Histogram,
}

impl RoundMetrics {
    pub fn new(m: &Metrics) -> Self {
        RoundMetrics {
            labels: m.counter_vec("learner_labels_total", "Labels of the feedback rounds trained on, by source (none: the pair got no label)", &["source"]),
            seconds: m.histogram(
                "learner_label_round_seconds",
                "Time from a feedback round's first ask to its labels",
                vec![0.01, 0.1, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0],
            ),
        }
    }

    /// Counts one round's labels and its time.
    pub fn round(&self, batch: &LabelBatch, waited: Duration) {
        for l in &batch.labels {
            let source = match (l.preference, l.source) {
                (None, _) => "none",
                (Some(_), LabelSource::Oracle(_)) => "oracle",
                (Some(_), LabelSource::Vle) => "vle",
                (Some(_), LabelSource::VleFlipped) => "vle-flipped",
            };
            self.labels.with_label_values(&[source]).inc();
        }
        self.seconds.observe(waited.as_secs_f64());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{steps, tiny_config};
    use crate::Learner;
    use roved_proto::{Label, OracleBackend, OracleOutcome, Preference};
    use roved_runtime::config::Method;
    use roved_runtime::metrics::FigureExport;

    #[test]
    fn every_exported_figure_is_one_the_learner_reports_and_the_table_registers() {
        let cfg = tiny_config(Method::Pebble);
        let mut l = Learner::new(&cfg, 3, 2).unwrap();
        l.add_transitions(&steps(0, 10)).unwrap();
        let mut names: Vec<String> = l.figures().into_iter().map(|(n, _)| n).collect();
        // The driver's clock, the wiring's byte count and ROVED's figures.
        names.extend(["label_wait_s", "ingest_s", "publish_s", "idle_s", "transition_bytes_received"].map(String::from));
        names.extend(["vle_trusted", "vle_flipped", "vle_uncertain", "tau_lower", "adapt_pref_loss", "adapt_invdyn_loss"].map(String::from));
        for e in EXPORTS {
            assert!(names.iter().any(|n| n == e.figure), "{} is exported but no figure has that name", e.figure);
        }
        let m = Metrics::new("learner");
        let mut export = FigureExport::new(&m, EXPORTS).unwrap();
        export.update(&l.figures());
        assert!(m.render().contains("roved_learner_transitions_received_total{service=\"learner\"} 10"), "{}", m.render());
    }

    #[test]
    fn a_round_counts_its_labels_by_source_and_its_time() {
        let m = Metrics::new("learner");
        let r = RoundMetrics::new(&m);
        let label = |pair_id, preference: Option<Preference>, source| Label {
            pair_id,
            preference,
            source,
            outcome: preference.map_or(OracleOutcome::Skipped, OracleOutcome::Answered),
        };
        let batch = LabelBatch {
            request_id: 1,
            labels: vec![
                label(0, Some(Preference::Right), LabelSource::Oracle(OracleBackend::Scripted)),
                label(1, Some(Preference::Left), LabelSource::Vle),
                label(2, Some(Preference::Left), LabelSource::Vle),
                label(3, Some(Preference::Right), LabelSource::VleFlipped),
                label(4, None, LabelSource::Oracle(OracleBackend::Scripted)),
            ],
            oracle_used: 1,
            oracle_budget: 10,
            oracle_exhausted: false,
        };
        r.round(&batch, Duration::from_secs(3));
        let text = m.render();
        for want in [
            "roved_learner_labels_total{source=\"oracle\",service=\"learner\"} 1",
            "roved_learner_labels_total{source=\"vle\",service=\"learner\"} 2",
            "roved_learner_labels_total{source=\"vle-flipped\",service=\"learner\"} 1",
            "roved_learner_labels_total{source=\"none\",service=\"learner\"} 1",
            "roved_learner_label_round_seconds_count{service=\"learner\"} 1",
            "roved_learner_label_round_seconds_sum{service=\"learner\"} 3",
        ] {
            assert!(text.contains(want), "{want} not in\n{text}");
        }
    }
}
