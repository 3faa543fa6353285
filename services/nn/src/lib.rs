//! Neural-network pieces shared by the learner and the actor.
//!
//! - [`Mlp`]: a plain multi-layer perceptron;
//! - [`fused`]: the same MLPs with hand-fused CPU forward/backward passes
//!   and an in-place Adam (the learner's fast path);
//! - [`GaussianPolicy`]: SAC's tanh-squashed diagonal Gaussian actor;
//! - [`snapshot`]: model weights to and from the wire's
//!   [`roved_proto::WeightSnapshot`].

pub mod bt;
pub mod fused;
pub mod mlp;
pub mod policy;
pub mod snapshot;

pub use candle_core::{DType, Device, Result, Tensor};
pub use fused::{Adam, FusedMlp, Tape};
pub use mlp::{Activation, Mlp};
pub use policy::GaussianPolicy;

/// Tensor of shape `[rows, cols]` from a row-major f32 slice.
pub fn matrix(data: Vec<f32>, rows: usize, cols: usize) -> Result<Tensor> {
    Tensor::from_vec(data, (rows, cols), &Device::Cpu)
}

/// Standard normal noise from a seeded generator (candle's own RNG cannot
/// be seeded per stream, so every random draw of roved comes from here).
pub fn randn(rng: &mut impl rand::Rng, rows: usize, cols: usize) -> Result<Tensor> {
    matrix(randn_vec(rng, rows * cols), rows, cols)
}

/// `n` standard normal draws, in the order [`randn`] makes them.
pub fn randn_vec(rng: &mut impl rand::Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.sample::<f32, _>(rand_distr::StandardNormal)).collect()
}

/// Sizes the rayon pool of the fused MLP to `threads` (0: one per core).
/// Call once, before any such work; a second call keeps the first size.
/// candle's own CPU kernels (engine `candle`) read `RAYON_NUM_THREADS`
/// from the environment instead: the launcher sets it for the learner, and
/// a process that wants it must set it before starting other threads.
pub fn set_threads(threads: usize) {
    let _ = rayon::ThreadPoolBuilder::new().num_threads(threads).build_global();
}
