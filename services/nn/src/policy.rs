//! SAC's actor: a diagonal Gaussian squashed by tanh (as in B-Pref's
//! `DiagGaussianActor` and `SquashedNormal`).

use crate::{Activation, Mlp};
use candle_core::{Result, Tensor, D};
use candle_nn::VarBuilder;

#[derive(Debug, Clone)]
pub struct GaussianPolicy {
    trunk: Mlp,
    action_dim: usize,
    log_std_min: f64,
    log_std_max: f64,
}

/// An action sample with what SAC's losses need.
pub struct Sample {
    /// tanh-squashed action, `[batch, action_dim]`.
    pub action: Tensor,
    /// log pi(a|s) summed over action dimensions, `[batch, 1]`.
    pub log_prob: Tensor,
}

impl GaussianPolicy {
    pub fn new(vb: VarBuilder, obs_dim: usize, action_dim: usize, hidden: usize, layers: usize, log_std_min: f64, log_std_max: f64) -> Result<Self> {
        let trunk = Mlp::new(vb, obs_dim, hidden, layers, 2 * action_dim, Activation::Relu, Activation::Identity)?;
        Ok(GaussianPolicy { trunk, action_dim, log_std_min, log_std_max })
    }

    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Mean and log-std; log-std is squashed into `[min, max]` by
    /// `min + (max - min) (tanh(x) + 1) / 2`.
    pub fn dist(&self, obs: &Tensor) -> Result<(Tensor, Tensor)> {
        let out = self.trunk.forward(obs)?;
        let mu = out.narrow(D::Minus1, 0, self.action_dim)?;
        let raw = out.narrow(D::Minus1, self.action_dim, self.action_dim)?.tanh()?;
        let half_range = 0.5 * (self.log_std_max - self.log_std_min);
        let log_std = ((raw + 1.0)? * half_range)? + self.log_std_min;
        Ok((mu, log_std?))
    }

    /// The deterministic action tanh(mu) used for evaluation.
    pub fn mean_action(&self, obs: &Tensor) -> Result<Tensor> {
        self.dist(obs)?.0.tanh()
    }

    /// A reparameterised sample `a = tanh(mu + std * noise)` and its log
    /// probability, with the tanh change of variables
    /// `log|d tanh(u)/du| = 2 (ln 2 - u - softplus(-2u))`.
    /// `noise` is standard normal of shape `[batch, action_dim]`.
    pub fn sample(&self, obs: &Tensor, noise: &Tensor) -> Result<Sample> {
        let (mu, log_std) = self.dist(obs)?;
        let u = (&mu + (log_std.exp()? * noise)?)?;
        let action = u.tanh()?;
        // Normal log density of u: -noise^2/2 - log_std - ln(2 pi)/2.
        let half_ln_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
        let log_normal = (((noise.sqr()? * -0.5)? - &log_std)? - half_ln_2pi)?;
        let log_det = ((((&u * -1.0)? + std::f64::consts::LN_2)? - softplus(&(&u * -2.0)?)?)? * 2.0)?;
        let log_prob = (log_normal - log_det)?.sum_keepdim(D::Minus1)?;
        Ok(Sample { action, log_prob })
    }
}

/// Numerically stable `ln(1 + e^x) = max(x, 0) + ln(1 + e^-|x|)`.
pub fn softplus(x: &Tensor) -> Result<Tensor> {
    let pos = x.relu()?;
    let neg_abs = (x.abs()? * -1.0)?;
    pos + (neg_abs.exp()? + 1.0)?.log()?
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn softplus_matches_formula() {
        let x = Tensor::new(&[-30f32, -1.0, 0.0, 2.0, 40.0], &Device::Cpu).unwrap();
        let got: Vec<f32> = softplus(&x).unwrap().to_vec1().unwrap();
        for (g, v) in got.iter().zip([-30f64, -1.0, 0.0, 2.0, 40.0]) {
            let want = (1.0 + v.exp()).ln();
            assert!((*g as f64 - want).abs() < 1e-5, "{g} vs {want}");
        }
    }

    #[test]
    fn log_prob_is_gaussian_minus_tanh_jacobian() {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let p = GaussianPolicy::new(vb, 3, 2, 8, 2, -5.0, 2.0).unwrap();
        let obs = Tensor::new(&[[0.1f32, -0.2, 0.3]], &Device::Cpu).unwrap();
        let noise = Tensor::new(&[[0.5f32, -1.5]], &Device::Cpu).unwrap();
        let s = p.sample(&obs, &noise).unwrap();
        let (mu, ls) = p.dist(&obs).unwrap();
        let mu: Vec<f32> = mu.squeeze(0).unwrap().to_vec1().unwrap();
        let ls: Vec<f32> = ls.squeeze(0).unwrap().to_vec1().unwrap();
        let mut want = 0.0f64;
        for i in 0..2 {
            assert!((-5.0..=2.0).contains(&ls[i]));
            let n = [0.5f64, -1.5][i];
            let u = mu[i] as f64 + (ls[i] as f64).exp() * n;
            let a = u.tanh();
            want += -0.5 * n * n - ls[i] as f64 - 0.5 * (2.0 * std::f64::consts::PI).ln() - (1.0 - a * a).ln();
            let got_a: f32 = s.action.get(0).unwrap().get(i).unwrap().to_scalar().unwrap();
            assert!((got_a as f64 - a).abs() < 1e-5);
        }
        let got: f32 = s.log_prob.get(0).unwrap().get(0).unwrap().to_scalar().unwrap();
        assert!((got as f64 - want).abs() < 1e-3, "{got} vs {want}");
    }
}
