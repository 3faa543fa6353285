//! The roved actor: the acting loop ([`actor`]), plain code tested without
//! Zenoh on any [`roved_sim::Env`], and the log of its ground-truth
//! rewards ([`gt_log`]), what it puts on `/metrics` ([`metrics`]); `main.rs` runs it on real Meta-World.

pub mod actor;
pub mod gt_log;
pub mod metrics;
