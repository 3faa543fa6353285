//! Neural-network pieces shared by the learner and the actor.
//!
//! - [`Mlp`]: a plain multi-layer perceptron;
//! - [`GaussianPolicy`]: SAC's tanh-squashed diagonal Gaussian actor;
//! - [`snapshot`]: model weights to and from the wire's
//!   [`roved_proto::WeightSnapshot`].

pub mod mlp;
pub mod policy;
pub mod snapshot;

pub use candle_core::{DType, Device, Result, Tensor};
pub use mlp::{Activation, Mlp};
pub use policy::GaussianPolicy;

/// Tensor of shape `[rows, cols]` from a row-major f32 slice.
pub fn matrix(data: Vec<f32>, rows: usize, cols: usize) -> Result<Tensor> {
    Tensor::from_vec(data, (rows, cols), &Device::Cpu)
}

/// Standard normal noise from a seeded generator (candle's own RNG cannot
/// be seeded per stream, so every random draw of roved comes from here).
pub fn randn(rng: &mut impl rand::Rng, rows: usize, cols: usize) -> Result<Tensor> {
    let data: Vec<f32> = (0..rows * cols).map(|_| rng.sample::<f32, _>(rand_distr::StandardNormal)).collect();
    matrix(data, rows, cols)
}
