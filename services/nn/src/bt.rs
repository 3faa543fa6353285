//! The Bradley-Terry loss on tensors (paper Eq. 1-2), for candle's
//! autograd: the reward ensemble's candle engine and the VLE adapters.

use candle_core::{Result, Tensor, D};

/// Bradley-Terry cross-entropy (Eq. 1-2). `returns` is `[batch, 2]`, the
/// summed rewards of (sigma_0, sigma_1); `right_mass` is y(1), `[batch]`.
/// Returns the mean over the batch of
/// `-(y(0) ln P[sigma_0 > sigma_1] + y(1) ln P[sigma_1 > sigma_0])`,
/// where P is the softmax of the two returns.
pub fn bt_loss(returns: &Tensor, right_mass: &Tensor) -> Result<Tensor> {
    let logp = candle_nn::ops::log_softmax(returns, D::Minus1)?;
    let y1 = right_mass.unsqueeze(1)?;
    let y0 = (y1.ones_like()? - &y1)?;
    let y = Tensor::cat(&[&y0, &y1], 1)?;
    (y * logp)?.sum(1)?.mean_all()?.neg()
}

/// P[sigma_1 > sigma_0] from the two returns (Eq. 1).
pub fn prob_right(returns: &Tensor) -> Result<Tensor> {
    candle_nn::ops::softmax(returns, D::Minus1)?.narrow(1, 1, 1)?.squeeze(1)
}
