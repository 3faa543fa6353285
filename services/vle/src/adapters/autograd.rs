//! The adapters on candle's autograd (engine `candle`): the losses written
//! as tensor expressions, differentiated by candle, stepped by candle's
//! AdamW without weight decay. The reference the fused engine is tested
//! against.

use super::{AdapterParams, AdapterShape, PairBatch, TransitionBatch};
use candle_core::{DType, Device, Result, Tensor, D};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use roved_nn::bt::bt_loss;
use roved_nn::{Activation, Mlp};
use std::collections::HashMap;

pub(super) struct CandleNets {
    device: Device,
    pub(super) vars: VarMap,
    g_l: Mlp,
    g_i: Mlp,
    f: Mlp,
    opt: AdamW,
    shape: AdapterShape,
}

impl CandleNets {
    /// Freshly initialised networks (candle's initialisation; in the
    /// residual form the last layers at zero, so G_L and G_I start as the
    /// identity).
    pub(super) fn new(cfg: &AdapterParams, shape: &AdapterShape) -> Result<Self> {
        let device = Device::Cpu;
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &device);
        let g_l = Mlp::new(vb.pp("g_l"), shape.text_dim, shape.hidden, 1, shape.out, Activation::Relu, Activation::Identity)?;
        let g_i = Mlp::new(vb.pp("g_i"), shape.image_dim, shape.hidden, 1, shape.out, Activation::Relu, Activation::Identity)?;
        let f = Mlp::new(vb.pp("f"), 2 * shape.out, shape.invdyn_hidden, 1, shape.act_dim, Activation::Relu, Activation::Identity)?;
        if shape.residual {
            let data = vars.data().lock().map_err(|_| candle_core::Error::Msg("adapter variables poisoned".into()))?;
            for name in ["g_l.l1.weight", "g_l.l1.bias", "g_i.l1.weight", "g_i.l1.bias"] {
                let var = data.get(name).ok_or_else(|| candle_core::Error::Msg(format!("no adapter variable {name}")))?;
                var.set(&var.as_tensor().zeros_like()?)?;
            }
        }
        let opt = AdamW::new(vars.all_vars(), ParamsAdamW { lr: cfg.lr, weight_decay: 0.0, ..Default::default() })?;
        Ok(CandleNets { device, vars, g_l, g_i, f, opt, shape: shape.clone() })
    }

    /// G(x): the MLP's output, plus `x` in the residual form.
    fn adapt(&self, net: &Mlp, x: &Tensor) -> Result<Tensor> {
        let y = net.forward(x)?;
        if self.shape.residual {
            y + x
        } else {
            Ok(y)
        }
    }

    fn normalised(x: &Tensor) -> Result<Tensor> {
        let norm = x.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?.clamp(1e-12, f64::MAX)?;
        x.broadcast_div(&norm)
    }

    /// Eq. 5 as a tensor: the cosine of G_L(text) with G_I of each row of
    /// `frames` (`[n, image_dim]`), `[n]`.
    fn cosines(&self, frames: &Tensor, text: &Tensor) -> Result<Tensor> {
        let t = Self::normalised(&self.adapt(&self.g_l, text)?)?;
        let f = Self::normalised(&self.adapt(&self.g_i, frames)?)?;
        f.matmul(&t.t()?)?.squeeze(1)
    }

    fn text(&self, text: &[f32]) -> Result<Tensor> {
        Tensor::from_slice(text, (1, self.shape.text_dim), &self.device)
    }

    pub(super) fn rewards(&self, frames: &[f32], rows: usize, text: &[f32]) -> Result<Vec<f32>> {
        let x = Tensor::from_slice(frames, (rows, self.shape.image_dim), &self.device)?;
        self.cosines(&x, &self.text(text)?)?.to_vec1()
    }

    /// The step's loss: Bradley-Terry on the VLE returns of `pairs` plus,
    /// with `transitions`, the weighted inverse-dynamics loss; also the two
    /// parts.
    pub(super) fn loss(
        &self,
        cfg: &AdapterParams,
        text: &[f32],
        pairs: Option<&PairBatch>,
        transitions: Option<&TransitionBatch>,
    ) -> Result<(Tensor, f32, f32)> {
        let mut total = Tensor::zeros((), DType::F32, &self.device)?;
        let (mut pref, mut inv) = (0.0, 0.0);
        if let Some(p) = pairs {
            let b = p.right_mass.len();
            let x = Tensor::from_slice(p.frames, (b * 2 * p.seg_len, self.shape.image_dim), &self.device)?;
            let returns = (self.cosines(&x, &self.text(text)?)?.reshape((b, 2, p.seg_len))?.sum(2)? / cfg.temperature)?;
            let l = bt_loss(&returns, &Tensor::from_slice(p.right_mass, b, &self.device)?)?;
            pref = l.to_scalar::<f32>()?;
            total = (total + l)?;
        }
        if let Some(t) = transitions {
            let n = t.actions.len() / self.shape.act_dim;
            let d = self.shape.image_dim;
            let now = self.adapt(&self.g_i, &Tensor::from_slice(t.now, (n, d), &self.device)?)?;
            let next = self.adapt(&self.g_i, &Tensor::from_slice(t.next, (n, d), &self.device)?)?;
            let predicted = self.f.forward(&Tensor::cat(&[&now, &next], 1)?)?;
            let a = Tensor::from_slice(t.actions, (n, self.shape.act_dim), &self.device)?;
            let l = (predicted - a)?.sqr()?.sum(1)?.mean_all()?;
            inv = l.to_scalar::<f32>()?;
            total = (total + (l * cfg.invdyn_weight)?)?;
        }
        Ok((total, pref, inv))
    }

    /// One AdamW step on [`CandleNets::loss`]; returns the two losses.
    pub(super) fn step(&mut self, cfg: &AdapterParams, text: &[f32], pairs: Option<&PairBatch>, transitions: Option<&TransitionBatch>) -> Result<(f32, f32)> {
        let (total, pref, inv) = self.loss(cfg, text, pairs, transitions)?;
        self.opt.backward_step(&total)?;
        Ok((pref, inv))
    }

    pub(super) fn params(&self, prefix: &str, out: &mut HashMap<String, Tensor>) -> Result<()> {
        roved_nn::snapshot::insert_prefixed(&self.vars, prefix, out)
    }

    /// Sets every parameter (names `{prefix}g_l.l0.weight` ...); checks them
    /// all before changing any.
    pub(super) fn set(&mut self, prefix: &str, t: &HashMap<String, Tensor>) -> Result<()> {
        for (var, value) in roved_nn::snapshot::stage_prefixed(&self.vars, prefix, t, &self.device)? {
            var.set(&value)?;
        }
        Ok(())
    }
}
