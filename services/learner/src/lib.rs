//! The roved learner: replay buffer, SAC, PEBBLE's unsupervised
//! pre-training and the preference-trained reward ensemble. Plain library
//! code, tested without Zenoh; `main.rs` wires it to the other services.

pub mod bench;
pub mod checkpoint;
pub mod entropy;
pub mod learner;
pub mod pairs;
pub mod replay;
pub mod reward_model;
pub mod sac;

pub use learner::{Learner, Work};
