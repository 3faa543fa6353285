//! The oracles the gateway can ask, behind one call: [`Backend::judge`]
//! takes one comparison the gateway has decided to pay for and returns
//! what came of it. The call is asynchronous and the gateway holds no lock
//! while it runs, so several can be in flight (up to the limiter's
//! concurrency); each backend takes its requests' places under the
//! [`Limiter`] itself (the scripted teacher one per query, Gemini one per
//! HTTP call).

use crate::gemini::oracle::GeminiOracle;
use crate::human::HumanOracle;
use crate::limiter::Limiter;
use crate::render::Renderer;
use crate::teacher::{ScriptedTeacher, TeacherLabel};
use crate::Ask;
use roved_proto::{OracleBackend, OracleOutcome};
use std::time::Duration;

pub enum Backend {
    /// B-Pref's scripted teacher on the ground-truth rewards.
    Scripted(ScriptedTeacher),
    /// Gemini on the segments' frames, rendered here (RL-VLM-F).
    Gemini(Box<GeminiOracle>, Renderer),
    /// A person on the labelling page, shown clips rendered here.
    Human(HumanOracle, Renderer),
}

impl Backend {
    /// The backend's name on the wire and in metrics.
    pub fn kind(&self) -> OracleBackend {
        match self {
            Backend::Scripted(_) => OracleBackend::Scripted,
            Backend::Gemini(..) => OracleBackend::Gemini,
            Backend::Human(..) => OracleBackend::Human,
        }
    }

    /// The metric label of this backend.
    pub fn label(&self) -> &'static str {
        self.kind().as_str()
    }

    /// Whether the backend judges images (the gateway then keeps the
    /// simulator states its queries need).
    pub fn needs_frames(&self) -> bool {
        matches!(self, Backend::Gemini(..) | Backend::Human(..))
    }

    /// Whether the backend can answer no more new queries (a per-day
    /// quota spent).
    pub fn exhausted(&self) -> bool {
        match self {
            Backend::Scripted(_) | Backend::Human(..) => false,
            Backend::Gemini(g, _) => g.exhausted(),
        }
    }

    /// Judges one comparison: `Answered` or `Skipped` (both charged), or
    /// `Unavailable` when the oracle could not answer (not charged); and
    /// the time it waited on the limits.
    pub async fn judge(&self, ask: &Ask, limiter: &Limiter) -> (OracleOutcome, Duration) {
        match self {
            Backend::Scripted(t) => {
                let admitted = limiter.admit().await;
                (scripted(t, ask), admitted.waited)
            }
            Backend::Gemini(g, renderer) => {
                let Some(frames) = &ask.frames else { return (OracleOutcome::Unavailable, Duration::ZERO) };
                let last = |side: &Vec<roved_sim::SimSnapshot>| side.last().cloned();
                let Some(pair) = last(&frames[0]).zip(last(&frames[1])) else { return (OracleOutcome::Unavailable, Duration::ZERO) };
                match renderer.pngs(vec![pair.0, pair.1]).await {
                    Ok(images) if images.len() == 2 => g.judge([&images[0], &images[1]], limiter).await,
                    Ok(_) | Err(_) => unrendered(ask),
                }
            }
            Backend::Human(h, renderer) => {
                let Some([left, right]) = ask.frames.clone() else { return (OracleOutcome::Unavailable, Duration::ZERO) };
                let admitted = limiter.admit().await;
                let (n, all) = (left.len(), left.into_iter().chain(right).collect());
                match renderer.pngs(all).await {
                    Ok(mut pngs) if pngs.len() > n => {
                        let right = pngs.split_off(n);
                        (h.judge(ask.pair_id, [pngs, right]).await, admitted.waited)
                    }
                    Ok(_) | Err(_) => unrendered(ask),
                }
            }
        }
    }

    /// The judgement of a backend that needs no waiting (the scripted
    /// teacher); `None` for one that does.
    #[cfg(test)]
    pub fn judge_at_once(&self, ask: &Ask) -> Option<OracleOutcome> {
        match self {
            Backend::Scripted(t) => Some(scripted(t, ask)),
            Backend::Gemini(..) | Backend::Human(..) => None,
        }
    }
}

fn unrendered(ask: &Ask) -> (OracleOutcome, Duration) {
    tracing::error!(pair = ask.pair_id, "cannot render the frames of a comparison; its pair is unavailable (not charged)");
    (OracleOutcome::Unavailable, Duration::ZERO)
}

fn scripted(t: &ScriptedTeacher, ask: &Ask) -> OracleOutcome {
    match t.label(ask.pair_id, &ask.left, &ask.right, ask.margin) {
        TeacherLabel::Skip => OracleOutcome::Skipped,
        TeacherLabel::Prefer(p) => OracleOutcome::Answered(p),
    }
}
