//! The roved learner: replay buffer, SAC, PEBBLE's unsupervised
//! pre-training and the preference-trained reward ensemble. Plain library
//! code, tested without Zenoh; `main.rs` wires it to the other services.
//!
//! - [`learner`]: the algorithm as a state machine ([`Learner`]), with its
//!   parts: [`feedback`] (label rounds and budget), [`embeddings`] (frame
//!   embeddings joined to their transitions), [`stats`] (figures);
//! - [`driver`]: the learner thread's loop ([`Driver`]): inbox, outbox,
//!   label requests that never stall it, and [`cadence`] (weights and
//!   checkpoints);
//! - ROVED (paper Sec. IV): [`roved`] (VLE labels, the filter's evidence
//!   and the buffer's re-filtering), with the adapters G_L, G_I and the
//!   inverse-dynamics head of `roved_vle::adapters`;
//! - the maths: [`replay`], [`sac`], [`entropy`], [`reward_model`],
//!   [`pairs`]; persistence: [`checkpoint`].

pub mod admit;
pub mod bench;
pub mod cadence;
pub mod checkpoint;
pub mod driver;
pub mod embeddings;
pub mod entropy;
pub mod epochs;
pub mod error;
pub mod feedback;
pub mod journal;
pub mod learner;
pub mod metrics;
pub mod pairs;
pub mod replay;
pub mod reward_model;
pub mod roved;
#[cfg(test)]
mod roved_tests;
pub mod sac;
pub mod stats;
#[cfg(test)]
mod testing;

pub use driver::{Driver, Inbox, LabelAnswer, Outbox};
pub use error::LearnerError;
pub use learner::{Learner, Work};

/// The VLE backbone a run's config names (`vle.backbone`, `vle.weights`,
/// `python.venv`); `None` for a backbone roved cannot load.
pub fn backbone_spec(cfg: &roved_runtime::RunConfig) -> Option<roved_vle::BackboneSpec> {
    roved_vle::BackboneSpec::named(cfg.vle.backbone.as_str(), std::path::Path::new(&cfg.vle.weights), std::path::Path::new(&cfg.python.venv))
}
