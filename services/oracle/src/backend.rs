//! The oracles the gateway can ask, behind one call: [`Backend::judge`]
//! takes one comparison the gateway has decided to pay for and returns
//! what came of it. The call is asynchronous and the gateway holds no lock
//! while it runs, so several can be in flight (up to the limiter's
//! concurrency).

use crate::teacher::{ScriptedTeacher, TeacherLabel};
use crate::Ask;
use roved_proto::{OracleBackend, OracleOutcome};

pub enum Backend {
    /// B-Pref's scripted teacher on the ground-truth rewards.
    Scripted(ScriptedTeacher),
}

impl Backend {
    /// The backend's name on the wire and in metrics.
    pub fn kind(&self) -> OracleBackend {
        match self {
            Backend::Scripted(_) => OracleBackend::Scripted,
        }
    }

    /// The metric label of this backend.
    pub fn label(&self) -> &'static str {
        match self {
            Backend::Scripted(_) => "scripted",
        }
    }

    /// Judges one comparison: `Answered` or `Skipped` (both charged), or
    /// `Unavailable` when the oracle could not answer (not charged).
    pub async fn judge(&self, ask: &Ask) -> OracleOutcome {
        match self {
            Backend::Scripted(t) => scripted(t, ask),
        }
    }

    /// The judgement of a backend that needs no waiting (the scripted
    /// teacher); `None` for one that does.
    #[cfg(test)]
    pub fn judge_at_once(&self, ask: &Ask) -> Option<OracleOutcome> {
        match self {
            Backend::Scripted(t) => Some(scripted(t, ask)),
        }
    }
}

fn scripted(t: &ScriptedTeacher, ask: &Ask) -> OracleOutcome {
    match t.label(ask.pair_id, &ask.left, &ask.right, ask.margin) {
        TeacherLabel::Skip => OracleOutcome::Skipped,
        TeacherLabel::Prefer(p) => OracleOutcome::Answered(p),
    }
}
