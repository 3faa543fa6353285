//! The Bradley-Terry preference model of one pair (paper Eq. 1-2).
//!
//! With segment returns `R0 = sum_t r(s_t^0, a_t^0)` and `R1` likewise,
//! Eq. 1 is `P[sigma_1 > sigma_0] = exp R1 / (exp R0 + exp R1)`, the
//! softmax of the two returns; Eq. 2 is the cross-entropy
//! `-(y(0) ln P[sigma_0 > sigma_1] + y(1) ln P[sigma_1 > sigma_0])`.

/// Eq. 1: `P[sigma_1 > sigma_0]` from the returns `(r0, r1)`.
pub fn prob_right(r0: f32, r1: f32) -> f32 {
    1.0 / (1.0 + (r0 - r1).exp())
}

/// Eq. 2 for one pair, computed stably (log-sum-exp), with what training
/// needs: the loss, `P[sigma_1 > sigma_0]` and the gradient of the loss
/// with respect to each return, `dL/dR_k = P_k - y(k)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairLoss {
    pub loss: f32,
    pub p_right: f32,
    pub d_r0: f32,
    pub d_r1: f32,
}

/// [`PairLoss`] of returns `(r0, r1)` against the label `y1` = y(1).
pub fn pair_loss(r0: f32, r1: f32, y1: f32) -> PairLoss {
    let top = r0.max(r1);
    let lse = top + ((r0 - top).exp() + (r1 - top).exp()).ln();
    let (lp0, lp1) = (r0 - lse, r1 - lse);
    let p_right = lp1.exp();
    PairLoss { loss: -((1.0 - y1) * lp0 + y1 * lp1), p_right, d_r0: (1.0 - p_right) - (1.0 - y1), d_r1: p_right - y1 }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() < 1e-6
    }

    #[test]
    fn equal_returns_are_a_coin_flip() {
        let l = pair_loss(3.0, 3.0, 1.0);
        assert!(close(l.p_right, 0.5) && close(prob_right(3.0, 3.0), 0.5));
        // -ln 0.5 = ln 2, whatever the label.
        assert!(close(l.loss, std::f32::consts::LN_2));
        assert!(close(pair_loss(3.0, 3.0, 0.5).loss, std::f32::consts::LN_2));
        assert!(close(l.d_r0, 0.5) && close(l.d_r1, -0.5));
    }

    #[test]
    fn a_return_gap_of_ln_3_gives_three_to_one() {
        // R1 - R0 = ln 3: P = 3 / (1 + 3) = 0.75.
        let (r0, r1) = (0.0, 3f32.ln());
        let l = pair_loss(r0, r1, 1.0);
        assert!(close(l.p_right, 0.75) && close(prob_right(r0, r1), 0.75));
        assert!(close(l.loss, -(0.75f32).ln()), "{l:?}");
        // The wrong label costs -ln 0.25.
        assert!(close(pair_loss(r0, r1, 0.0).loss, -(0.25f32).ln()));
        // A tie label: -(0.5 ln 0.25 + 0.5 ln 0.75).
        assert!(close(pair_loss(r0, r1, 0.5).loss, -(0.5 * 0.25f32.ln() + 0.5 * 0.75f32.ln())));
        // dL/dR = P - y: (0.25 - 0, 0.75 - 1).
        assert!(close(l.d_r0, 0.25) && close(l.d_r1, -0.25));
    }

    #[test]
    fn large_returns_stay_finite() {
        let l = pair_loss(1000.0, -1000.0, 1.0);
        assert!(l.loss.is_finite() && close(l.loss, 2000.0), "{l:?}");
        assert_eq!(prob_right(1000.0, -1000.0), 0.0);
        assert!(close(pair_loss(-1000.0, 1000.0, 1.0).loss, 0.0));
    }

    #[test]
    fn the_gradient_is_the_finite_difference() {
        let (r0, r1, y1, h) = (0.3f32, -0.4f32, 0.5f32, 1e-2f32);
        let l = pair_loss(r0, r1, y1);
        let d0 = (pair_loss(r0 + h, r1, y1).loss - pair_loss(r0 - h, r1, y1).loss) / (2.0 * h);
        let d1 = (pair_loss(r0, r1 + h, y1).loss - pair_loss(r0, r1 - h, y1).loss) / (2.0 * h);
        assert!((d0 - l.d_r0).abs() < 1e-3 && (d1 - l.d_r1).abs() < 1e-3, "{d0} {d1} {l:?}");
    }
}
