//! ROVED's selection of VLE labels (paper Sec. IV-C, Eq. 7-9), as RIME's
//! code computes it.
//!
//! For a VLE-labelled pair with label y and the reward ensemble's mean
//! P_theta, the loss is the cross-entropy `l = -(y(0) ln P_0 + y(1) ln P_1)`
//! (the KL divergence of Eq. 7 for a hard label). With rho the running max
//! of the trusted pairs' losses and var their running variance,
//!
//! - `tau_lower = -ln(rho + 1e-8) + alpha rho + min(beta_t var, cap)`,
//!   `beta_t = max(beta_min, beta_max - k t)` (the paper's tau_base +
//!   tau_unc; the paper says s_KL is a standard deviation, RIME's code
//!   uses the variance and caps the term at 3: this follows the code);
//! - `tau_upper` is fixed (3 ln 10 = -ln 0.001).
//!
//! A pair is flipped when `l > tau_upper` (Eq. 9, trained with 1 - y),
//! trusted when `l < tau_lower` (Eq. 8) and not flipped, uncertain
//! otherwise. When the two sets overlap (rho = 0 makes tau_lower about 21)
//! flipping wins, as in RIME, which flips the stored label before it
//! trains on both sets. After each evaluation the statistics are updated
//! with the losses of the pairs below tau_lower.

use serde::{Deserialize, Serialize};

/// The filter's hyper-parameters (paper Sec. V-A, RIME's values).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterParams {
    pub alpha: f32,
    pub beta_min: f32,
    pub beta_max: f32,
    /// k of beta_t.
    pub beta_decay: f32,
    pub tau_upper: f32,
    /// Step of the running max and mean (RIME: 0.1).
    pub momentum: f32,
    /// Cap on beta_t * var (RIME: 3).
    pub uncertainty_cap: f32,
}

impl Default for FilterParams {
    fn default() -> Self {
        FilterParams {
            alpha: 0.5,
            beta_min: 1.0,
            beta_max: 3.0,
            beta_decay: 1.0 / 300.0,
            tau_upper: 3.0 * std::f32::consts::LN_10,
            momentum: 0.1,
            uncertainty_cap: 3.0,
        }
    }
}

/// The cross-entropy of label `y1` = y(1) against `p_right`, the model's
/// P_theta that sigma_1 is preferred; P is kept in [1e-7, 1 - 1e-7] so a
/// confident model gives a large finite loss.
pub fn loss(y1: f32, p_right: f32) -> f32 {
    let p = p_right.clamp(1e-7, 1.0 - 1e-7);
    -((1.0 - y1) * (1.0 - p).ln() + y1 * p.ln())
}

/// beta_t = max(beta_min, beta_max - k t).
pub fn beta(params: &FilterParams, t: f32) -> f32 {
    (params.beta_max - params.beta_decay * t).max(params.beta_min)
}

/// What the filter makes of one VLE label.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Verdict {
    /// Trained with the VLE's label (D_tau_l, Eq. 8).
    Trusted,
    /// Trained with the flipped label 1 - y (D_tau_u, Eq. 9).
    Flipped,
    /// Neither: a candidate for the oracle.
    Uncertain,
}

impl Verdict {
    pub fn as_str(self) -> &'static str {
        match self {
            Verdict::Trusted => "trusted",
            Verdict::Flipped => "flipped",
            Verdict::Uncertain => "uncertain",
        }
    }
}

/// The two thresholds of one evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds {
    pub tau_lower: f32,
    pub tau_upper: f32,
    pub rho: f32,
    pub beta: f32,
    pub var: f32,
}

impl Bounds {
    /// The verdict on a pair of loss `l` (flipping wins where both apply).
    pub fn verdict(&self, l: f32) -> Verdict {
        if l > self.tau_upper {
            Verdict::Flipped
        } else if l < self.tau_lower {
            Verdict::Trusted
        } else {
            Verdict::Uncertain
        }
    }
}

/// RIME's running statistics of the trusted losses: max and mean move by
/// `momentum` towards each batch's; the variance pools all batches seen
/// (starting from 1 with no weight).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LossStats {
    pub max: f32,
    pub mean: f32,
    pub var: f32,
    pub count: f64,
}

impl Default for LossStats {
    fn default() -> Self {
        LossStats { max: 0.0, mean: 0.0, var: 1.0, count: 0.0 }
    }
}

impl LossStats {
    /// The thresholds at time `t` (see the module docs).
    pub fn bounds(&self, params: &FilterParams, t: f32) -> Bounds {
        let rho = self.max;
        let beta = beta(params, t);
        let base = -(rho + 1e-8).ln() + params.alpha * rho;
        let tau_lower = base + (beta * self.var).min(params.uncertainty_cap);
        Bounds { tau_lower, tau_upper: params.tau_upper, rho, beta, var: self.var }
    }

    /// Adds the losses of one evaluation's trusted pairs (nothing if there
    /// are none).
    pub fn update(&mut self, params: &FilterParams, losses: &[f32]) {
        if losses.is_empty() {
            return;
        }
        let n = losses.len() as f64;
        let mean = losses.iter().map(|&l| l as f64).sum::<f64>() / n;
        let var = losses.iter().map(|&l| (l as f64 - mean).powi(2)).sum::<f64>() / n;
        let max = losses.iter().copied().fold(f32::MIN, f32::max);
        let delta = mean - self.mean as f64;
        let total = self.count + n;
        let m2 = self.var as f64 * self.count + var * n + delta * delta * self.count * n / total;
        self.mean += params.momentum * delta as f32;
        self.max += params.momentum * (max - self.max);
        self.var = (m2 / total) as f32;
        self.count = total;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() < 1e-4
    }

    #[test]
    fn the_loss_is_the_cross_entropy_of_the_label() {
        // y = (0, 1), P_1 = 0.8: -ln 0.8.
        assert!(close(loss(1.0, 0.8), 0.223_143_55));
        // y = (1, 0), P_1 = 0.8: -ln 0.2.
        assert!(close(loss(0.0, 0.8), 1.609_438));
        // A tie: -(0.5 ln 0.2 + 0.5 ln 0.8).
        assert!(close(loss(0.5, 0.8), 0.916_290_7));
        // A certain model against the label stays finite: -ln 1e-7.
        assert!(close(loss(1.0, 0.0), 16.118_095));
    }

    #[test]
    fn beta_decays_linearly_to_its_floor() {
        let p = FilterParams::default();
        assert!(close(beta(&p, 0.0), 3.0));
        assert!(close(beta(&p, 300.0), 2.0));
        assert!(close(beta(&p, 600.0), 1.0));
        assert!(close(beta(&p, 6000.0), 1.0));
    }

    #[test]
    fn in_the_first_round_everything_is_trusted_or_flipped() {
        let p = FilterParams::default();
        let b = LossStats::default().bounds(&p, 0.0);
        // rho = 0: -ln 1e-8 = 18.42; uncertainty min(3 * 1, 3) = 3.
        assert!(close(b.tau_lower, 18.420_681 + 3.0), "{b:?}");
        assert!(close(b.tau_upper, 6.907_755));
        for l in [0.0, 0.7, 6.9, 6.91, 15.0, 16.1] {
            assert_ne!(b.verdict(l), Verdict::Uncertain, "loss {l}");
        }
        assert_eq!(b.verdict(0.7), Verdict::Trusted);
        assert_eq!(b.verdict(7.0), Verdict::Flipped, "flipping wins where both apply");
    }

    #[test]
    fn statistics_by_hand_then_an_uncertain_band() {
        let p = FilterParams::default();
        let mut s = LossStats::default();
        // Losses 0.2, 0.4, 0.6: mean 0.4, var 0.08/3, max 0.6.
        s.update(&p, &[0.2, 0.4, 0.6]);
        assert!(close(s.max, 0.06) && close(s.mean, 0.04), "{s:?}");
        // Pooled with the prior's zero weight: the batch variance.
        assert!(close(s.var, 0.08 / 3.0), "{s:?}");
        assert_eq!(s.count, 3.0);
        let b = s.bounds(&p, 300.0);
        // -ln(0.06) + 0.5 * 0.06 + min(2 * 0.02667, 3) = 2.8134 + 0.03 + 0.05333.
        assert!(close(b.tau_lower, 2.813_411 + 0.03 + 2.0 * 0.08 / 3.0), "{b:?}");
        assert_eq!(b.verdict(1.0), Verdict::Trusted);
        assert_eq!(b.verdict(4.0), Verdict::Uncertain);
        assert_eq!(b.verdict(7.0), Verdict::Flipped);
        // A second batch: 1.0 alone (mean moves 0.1 of the way, var pools).
        s.update(&p, &[1.0]);
        assert!(close(s.max, 0.06 + 0.1 * (1.0 - 0.06)) && close(s.mean, 0.04 + 0.1 * 0.96));
        // m2 = 0.02667 * 3 + 0 + 0.96^2 * 3 * 1 / 4 = 0.08 + 0.6912.
        assert!(close(s.var, (0.08 + 0.6912) / 4.0), "{s:?}");
        // Nothing trusted: nothing changes.
        let before = s;
        s.update(&p, &[]);
        assert_eq!(s, before);
    }

    #[test]
    fn the_uncertainty_term_is_capped() {
        let p = FilterParams::default();
        let s = LossStats { max: 1.0, mean: 0.5, var: 10.0, count: 5.0 };
        // -ln 1 + 0.5 + min(3 * 10, 3).
        assert!(close(s.bounds(&p, 0.0).tau_lower, 3.5));
    }
}
