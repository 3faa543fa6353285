//! The roved actor: real Meta-World through pyo3 ([`env`]) and the acting
//! loop ([`actor`]), which is plain code tested without Zenoh.

pub mod actor;
pub mod env;
