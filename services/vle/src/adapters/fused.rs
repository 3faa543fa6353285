//! The adapters' training step written out by hand on `roved_nn`'s fused
//! MLPs, the default engine: candle's autograd runs it as a few hundred
//! small ops; here it is one forward and one backward pass per network.
//!
//! One step, for the task sentence's embedding `t`, `P` frames of
//! oracle-labelled pairs and `n` replay transitions:
//!
//! 1. `u = G_L(t)`, and `v_j = G_I(x_j)` for the `P + 2n` frame rows stacked
//!    in one pass (the pairs' frames, then `F_I(o_t)`, then `F_I(o_t+1)`);
//! 2. Eq. 5: `c_j = v_j . u / (|v_j| |u|)`, `R = sum_j c_j / T` per segment,
//!    and the Bradley-Terry loss (Eq. 1-2) averaged over the pairs, whose
//!    gradient is `dL/dR_1 = (P[sigma_1 > sigma_0] - y(1)) / B = -dL/dR_0`;
//! 3. Eq. 6: `w |f([v_t, v_t+1]) - a_t|^2` averaged over the transitions;
//! 4. through the normalisations: with `v^ = v / |v|`,
//!    `dL/dv = (g - v^ (v^ . g)) / |v|` for `g = dL/dv^`;
//! 5. one backward pass per network and an in-place Adam step each
//!    ([`FusedNets::gradients`], then [`FusedNets::step`]).
//!
//! The residual form adds the input to an MLP's output; the gradient of
//! the MLP's output is then the same `dL/dv`, the frozen input needs none.

use super::{AdapterParams, AdapterShape, PairBatch, TransitionBatch};
use candle_core::{Result, Tensor};
use candle_nn::VarMap;
use roved_nn::fused::{Adam, Tape};
use roved_nn::{Activation, FusedMlp};
use std::collections::HashMap;

/// Norms below this are taken as this (candle's `clamp(1e-12, ..)` in the
/// reference engine): the cosine of a zero vector is 0, not NaN.
const MIN_NORM: f32 = 1e-12;

/// The three networks, their optimizers, and the scratch of one step
/// (its per-row buffers are reused: once grown to a batch size, steps of
/// that size allocate only a few vectors of the adapted width).
#[derive(Debug, Clone)]
pub(super) struct FusedNets {
    g_l: FusedMlp,
    g_i: FusedMlp,
    f: FusedMlp,
    opt_l: Adam,
    opt_i: Adam,
    opt_f: Adam,
    residual: bool,
    scratch: Scratch,
}

#[derive(Debug, Clone, Default)]
struct Scratch {
    tape_l: Tape,
    tape_i: Tape,
    tape_f: Tape,
    /// G_I's input rows: the pairs' frames, then now, then next.
    x: Vec<f32>,
    /// G_I's output rows (with the residual added), then `dL/dv` of each.
    v: Vec<f32>,
    d_v: Vec<f32>,
    /// The pairs' frames: `v^`, `|v|` and the cosine with `u^` per row.
    unit: Vec<f32>,
    norms: Vec<f32>,
    cos: Vec<f32>,
    /// f's input `[v_t, v_t+1]` rows and its gradient.
    f_in: Vec<f32>,
    d_f_in: Vec<f32>,
    d_pred: Vec<f32>,
    grads_l: Vec<f32>,
    grads_i: Vec<f32>,
    grads_f: Vec<f32>,
}

/// The three networks' layer sizes.
fn dims(s: &AdapterShape) -> [Vec<usize>; 3] {
    [FusedMlp::dims(s.text_dim, s.hidden, 1, s.out), FusedMlp::dims(s.image_dim, s.hidden, 1, s.out), FusedMlp::dims(2 * s.out, s.invdyn_hidden, 1, s.act_dim)]
}

/// `G(x)` from the MLP's output `y`: `y + x` in the residual form, else
/// `y` as it is.
fn add_input(residual: bool, y: &mut [f32], x: &[f32]) {
    if residual {
        y.iter_mut().zip(x).for_each(|(y, x)| *y += x);
    }
}

/// `v / max(|v|, MIN_NORM)` into `unit`; returns the norm used.
fn normalise(v: &[f32], unit: &mut [f32]) -> f32 {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(MIN_NORM);
    for (u, x) in unit.iter_mut().zip(v) {
        *u = x / n;
    }
    n
}

/// `dL/dv` from `g = dL/dv^` for `v^ = v / n` (`n` as [`normalise`]
/// returned it): `(g - v^ (v^ . g)) / n`, or `g / n` where the norm was
/// clamped (it is then a constant).
fn through_normalisation(g: &mut [f32], unit: &[f32], n: f32) {
    let dot: f32 = if n <= MIN_NORM { 0.0 } else { g.iter().zip(unit).map(|(a, b)| a * b).sum() };
    for (gi, ui) in g.iter_mut().zip(unit) {
        *gi = (*gi - ui * dot) / n;
    }
}

impl FusedNets {
    /// Copies of the candle networks in `vars` (`g_l.`, `g_i.`, `f.`), so
    /// that both engines start from the same initialisation.
    pub(super) fn from_varmap(vars: &VarMap, shape: &AdapterShape, cfg: &AdapterParams) -> Result<Self> {
        let [dl, di, df] = dims(shape);
        let g_l = FusedMlp::from_varmap(vars, "g_l.", &dl, Activation::Relu, Activation::Identity)?;
        let g_i = FusedMlp::from_varmap(vars, "g_i.", &di, Activation::Relu, Activation::Identity)?;
        let f = FusedMlp::from_varmap(vars, "f.", &df, Activation::Relu, Activation::Identity)?;
        let (opt_l, opt_i, opt_f) = (Adam::new(g_l.params.len(), cfg.lr), Adam::new(g_i.params.len(), cfg.lr), Adam::new(f.params.len(), cfg.lr));
        Ok(FusedNets { g_l, g_i, f, opt_l, opt_i, opt_f, residual: shape.residual, scratch: Scratch::default() })
    }

    /// `G(x)` of `rows` rows.
    fn adapt(&self, net: &FusedMlp, x: &[f32], rows: usize) -> Vec<f32> {
        let mut y = net.predict(x, rows);
        add_input(self.residual, &mut y, x);
        y
    }

    /// Eq. 5: the cosine of `G_L(text)` with `G_I` of each of `rows` frames.
    pub(super) fn rewards(&self, frames: &[f32], rows: usize, text: &[f32]) -> Vec<f32> {
        let u = self.adapt(&self.g_l, text, 1);
        let mut unit = vec![0.0; u.len()];
        normalise(&u, &mut unit);
        let v = self.adapt(&self.g_i, frames, rows);
        let mut row = vec![0.0; unit.len()];
        v.chunks_exact(unit.len())
            .map(|vj| {
                normalise(vj, &mut row);
                row.iter().zip(&unit).map(|(a, b)| a * b).sum()
            })
            .collect()
    }

    /// One Adam step on the Bradley-Terry loss of `pairs` plus the
    /// weighted inverse-dynamics loss of `trans` (either may be absent, not
    /// both; an absent one is `None`, not empty). Returns the two losses. A
    /// network that has no gradient in this step (G_L without pairs, f
    /// without transitions) is not stepped.
    pub(super) fn step(&mut self, cfg: &AdapterParams, text: &[f32], pairs: Option<&PairBatch>, trans: Option<&TransitionBatch>) -> (f32, f32) {
        let losses = self.gradients(cfg, text, pairs, trans);
        let s = &self.scratch;
        self.opt_i.step(&mut self.g_i.params, &s.grads_i);
        if pairs.is_some() {
            self.opt_l.step(&mut self.g_l.params, &s.grads_l);
        }
        if trans.is_some() {
            self.opt_f.step(&mut self.f.params, &s.grads_f);
        }
        losses
    }

    /// The gradients of G_L, G_I and f of the last [`FusedNets::gradients`].
    #[cfg(test)]
    pub(super) fn last_gradients(&self) -> [&[f32]; 3] {
        [&self.scratch.grads_l, &self.scratch.grads_i, &self.scratch.grads_f]
    }

    /// The step's losses (preference, inverse dynamics), with the
    /// parameters' gradients left in the scratch (zero for a network
    /// without a gradient).
    pub(super) fn gradients(&mut self, cfg: &AdapterParams, text: &[f32], pairs: Option<&PairBatch>, trans: Option<&TransitionBatch>) -> (f32, f32) {
        let s = &mut self.scratch;
        let out = self.g_i.output_dim();
        let (p_rows, n) = (pairs.map_or(0, |p| p.frames.len() / self.g_i.input_dim()), trans.map_or(0, |t| t.actions.len() / self.f.output_dim()));
        let rows = p_rows + 2 * n;

        // 1. G_L(t) and G_I of every frame row, in one pass.
        let mut u = self.g_l.forward(text, 1, &mut s.tape_l).to_vec();
        add_input(self.residual, &mut u, text);
        s.x.clear();
        if let Some(p) = pairs {
            s.x.extend_from_slice(p.frames);
        }
        if let Some(t) = trans {
            s.x.extend_from_slice(t.now);
            s.x.extend_from_slice(t.next);
        }
        s.v.clear();
        s.v.extend_from_slice(self.g_i.forward(&s.x, rows, &mut s.tape_i));
        add_input(self.residual, &mut s.v, &s.x);
        s.d_v.clear();
        s.d_v.resize(rows * out, 0.0);

        // 2. The preference loss and its gradient down to each frame's v.
        let mut pref = 0.0;
        let mut d_unit_u = vec![0.0; out];
        let mut unit_u = vec![0.0; out];
        let n_u = normalise(&u, &mut unit_u);
        if let Some(p) = pairs {
            let (b, len) = (p.right_mass.len(), p.seg_len);
            s.unit.resize(p_rows * out, 0.0);
            s.norms.clear();
            s.cos.clear();
            for (vj, uj) in s.v[..p_rows * out].chunks_exact(out).zip(s.unit.chunks_exact_mut(out)) {
                s.norms.push(normalise(vj, uj));
                s.cos.push(uj.iter().zip(&unit_u).map(|(a, b)| a * b).sum());
            }
            let temp = cfg.temperature as f32;
            for (k, &y1) in p.right_mass.iter().enumerate() {
                let span = |side: usize| (2 * k + side) * len..(2 * k + side + 1) * len;
                let (r0, r1) = (s.cos[span(0)].iter().sum::<f32>() / temp, s.cos[span(1)].iter().sum::<f32>() / temp);
                // ln P[sigma_i] = r_i - logsumexp(r_0, r_1).
                let m = r0.max(r1);
                let lse = m + ((r0 - m).exp() + (r1 - m).exp()).ln();
                pref -= ((1.0 - y1) * (r0 - lse) + y1 * (r1 - lse)) / b as f32;
                let d_r1 = ((r1 - lse).exp() - y1) / b as f32;
                for (side, d_r) in [(0, -d_r1), (1, d_r1)] {
                    let d_c = d_r / temp;
                    for j in span(side) {
                        let (uj, dv) = (&s.unit[j * out..(j + 1) * out], &mut s.d_v[j * out..(j + 1) * out]);
                        // dc/dv^ = u^, dc/du^ = v^.
                        for (d, &a) in dv.iter_mut().zip(&unit_u) {
                            *d = d_c * a;
                        }
                        for (g, &vj) in d_unit_u.iter_mut().zip(uj) {
                            *g += d_c * vj;
                        }
                        through_normalisation(dv, uj, s.norms[j]);
                    }
                }
            }
        }

        // 3. The inverse-dynamics loss and its gradient down to v_t, v_t+1.
        let mut inv = 0.0;
        if let Some(t) = trans {
            s.f_in.clear();
            for i in 0..n {
                s.f_in.extend_from_slice(&s.v[(p_rows + i) * out..(p_rows + i + 1) * out]);
                s.f_in.extend_from_slice(&s.v[(p_rows + n + i) * out..(p_rows + n + i + 1) * out]);
            }
            let pred = self.f.forward(&s.f_in, n, &mut s.tape_f);
            s.d_pred.clear();
            let w = cfg.invdyn_weight as f32;
            for (p, a) in pred.iter().zip(t.actions) {
                let e = p - a;
                inv += e * e / n as f32;
                s.d_pred.push(2.0 * w * e / n as f32);
            }
            s.grads_f.resize(self.f.params.len(), 0.0);
            s.d_f_in.resize(n * 2 * out, 0.0);
            self.f.backward(&s.f_in, &mut s.tape_f, &s.d_pred, Some(&mut s.grads_f), Some(&mut s.d_f_in));
            for i in 0..n {
                let row = &s.d_f_in[i * 2 * out..(i + 1) * 2 * out];
                s.d_v[(p_rows + i) * out..(p_rows + i + 1) * out].copy_from_slice(&row[..out]);
                s.d_v[(p_rows + n + i) * out..(p_rows + n + i + 1) * out].copy_from_slice(&row[out..]);
            }
        }

        // 4. The backward passes.
        s.grads_i.resize(self.g_i.params.len(), 0.0);
        self.g_i.backward(&s.x, &mut s.tape_i, &s.d_v, Some(&mut s.grads_i), None);
        s.grads_l.resize(self.g_l.params.len(), 0.0);
        if pairs.is_some() {
            through_normalisation(&mut d_unit_u, &unit_u, n_u);
            self.g_l.backward(text, &mut s.tape_l, &d_unit_u, Some(&mut s.grads_l), None);
        } else {
            s.grads_l.fill(0.0);
        }
        if trans.is_none() {
            s.grads_f.resize(self.f.params.len(), 0.0);
            s.grads_f.fill(0.0);
        }
        (pref, inv)
    }

    /// The parameters, `{prefix}g_l.l0.weight` ...
    pub(super) fn params(&self, prefix: &str) -> Result<Vec<(String, Tensor)>> {
        let mut out = self.g_l.tensors(&format!("{prefix}g_l."))?;
        out.extend(self.g_i.tensors(&format!("{prefix}g_i."))?);
        out.extend(self.f.tensors(&format!("{prefix}f."))?);
        Ok(out)
    }

    /// The optimizers' moments and step counts, `{prefix}g_l.m` ...
    pub(super) fn optimizer(&self, prefix: &str) -> Result<Vec<(String, Tensor)>> {
        let mut out = self.opt_l.tensors(&format!("{prefix}g_l."))?;
        out.extend(self.opt_i.tensors(&format!("{prefix}g_i."))?);
        out.extend(self.opt_f.tensors(&format!("{prefix}f."))?);
        Ok(out)
    }

    /// Sets the parameters (names as [`FusedNets::params`]) and, when `t`
    /// has them, the optimizers' state; a missing tensor or a wrong shape is
    /// an error and changes nothing.
    pub(super) fn set(&mut self, params: &str, optimizer: &str, t: &HashMap<String, Tensor>) -> Result<()> {
        let mut next = self.clone();
        next.g_l.set_tensors(&format!("{params}g_l."), t)?;
        next.g_i.set_tensors(&format!("{params}g_i."), t)?;
        next.f.set_tensors(&format!("{params}f."), t)?;
        if t.contains_key(&format!("{optimizer}g_l.m")) {
            next.opt_l.set_tensors(&format!("{optimizer}g_l."), t)?;
            next.opt_i.set_tensors(&format!("{optimizer}g_i."), t)?;
            next.opt_f.set_tensors(&format!("{optimizer}f."), t)?;
        }
        *self = next;
        Ok(())
    }
}
