//! The roved actor: the acting loop ([`actor`]), plain code tested without
//! Zenoh on any [`roved_sim::Env`]; `main.rs` runs it on real Meta-World.

pub mod actor;
