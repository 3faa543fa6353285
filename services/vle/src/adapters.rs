//! The VLE's trainable adapters (paper Sec. IV-B): G_L on the frozen text
//! embedding F_L(l), G_I on each frozen frame embedding F_I(o_t), and the
//! inverse-dynamics head f, trained with candle's autograd on
//!
//! - the Bradley-Terry loss (Eq. 1-2) of oracle-labelled pairs, whose
//!   logits are the segments' VLE returns `R_i = sum_t r_t` (Eq. 5) divided
//!   by `adapt.temperature`;
//! - the inverse-dynamics loss (Eq. 6)
//!   `|| f(G_I(F_I(o_t)), G_I(F_I(o_t+1))) - a_t ||^2` on consecutive
//!   frames of one episode, weighted by `adapt.invdyn_weight`.
//!
//! G_L and G_I are `in -> 256 -> 64` MLPs with ReLU, f is
//! `128 -> 64 -> action` with ReLU (Sec. V-A); Adam, lr 3e-4. The frozen
//! backbone is never touched: its embeddings are inputs.
//!
//! The residual form (`adapt.residual`, not in the paper) is
//! `G(x) = x + MLP(x)` with the MLP's last layer started at zero, its
//! output of the backbone's size: at the start the adapted reward (Eq. 5)
//! is the frozen one (Eq. 3), and training moves it from there instead of
//! from a random mapping.

use candle_core::{DType, Device, Result, Tensor, D};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use roved_nn::bt::bt_loss;
use roved_nn::{Activation, Mlp};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// What the adapters were made for: a checkpoint of other sizes or of
/// another backbone cannot start them.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct AdapterShape {
    pub backbone: String,
    pub text_dim: usize,
    pub image_dim: usize,
    pub act_dim: usize,
    pub hidden: usize,
    pub out: usize,
    pub invdyn_hidden: usize,
    /// `G(x) = x + MLP(x)`, started at the identity (then `out`,
    /// `text_dim` and `image_dim` are equal). Absent in shapes saved
    /// before the form existed: those are plain MLPs.
    #[serde(default)]
    pub residual: bool,
}

/// Oracle-labelled pairs for one step: frame embeddings `pairs x 2 x
/// seg_len x image_dim` (left segment, then right) and y(1) per pair.
pub struct PairBatch<'a> {
    pub frames: &'a [f32],
    pub right_mass: &'a [f32],
    pub seg_len: usize,
}

/// Consecutive frames of one episode: `F_I(o_t)`, `F_I(o_t+1)` (`n x
/// image_dim` each) and `a_t` (`n x act_dim`).
pub struct TransitionBatch<'a> {
    pub now: &'a [f32],
    pub next: &'a [f32],
    pub actions: &'a [f32],
}

/// How the adapters learn (`adapt.lr`, `adapt.invdyn_weight`,
/// `adapt.temperature`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdapterParams {
    pub lr: f64,
    /// Weight of the inverse-dynamics loss against the preference loss.
    pub invdyn_weight: f64,
    /// The Bradley-Terry logits are the VLE returns divided by this.
    pub temperature: f64,
}

impl Default for AdapterParams {
    fn default() -> Self {
        AdapterParams { lr: 3e-4, invdyn_weight: 1.0, temperature: 1.0 }
    }
}

/// The losses of one step (0 where a part had no data).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct AdaptStats {
    pub pref_loss: f32,
    pub invdyn_loss: f32,
    pub steps: u64,
}

pub struct Adapters {
    shape: AdapterShape,
    cfg: AdapterParams,
    device: Device,
    vars: VarMap,
    g_l: Mlp,
    g_i: Mlp,
    f: Mlp,
    opt: AdamW,
    steps: u64,
}

/// The file names of saved adapters inside a checkpoint directory.
pub const WEIGHTS_FILE: &str = "adapters.safetensors";
pub const SHAPE_FILE: &str = "adapters.json";

impl Adapters {
    pub fn new(cfg: &AdapterParams, shape: AdapterShape) -> Result<Self> {
        let device = Device::Cpu;
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &device);
        let g_l = Mlp::new(vb.pp("g_l"), shape.text_dim, shape.hidden, 1, shape.out, Activation::Relu, Activation::Identity)?;
        let g_i = Mlp::new(vb.pp("g_i"), shape.image_dim, shape.hidden, 1, shape.out, Activation::Relu, Activation::Identity)?;
        let f = Mlp::new(vb.pp("f"), 2 * shape.out, shape.invdyn_hidden, 1, shape.act_dim, Activation::Relu, Activation::Identity)?;
        if shape.residual {
            if shape.text_dim != shape.image_dim || shape.out != shape.image_dim {
                return Err(candle_core::Error::Msg(format!(
                    "residual adapters need equal text ({}), image ({}) and output ({}) sizes",
                    shape.text_dim, shape.image_dim, shape.out
                )));
            }
            // The last layers at zero: G_L and G_I start as the identity.
            let data = vars.data().lock().map_err(|_| candle_core::Error::Msg("adapter variables poisoned".into()))?;
            for name in ["g_l.l1.weight", "g_l.l1.bias", "g_i.l1.weight", "g_i.l1.bias"] {
                let var = data.get(name).ok_or_else(|| candle_core::Error::Msg(format!("no adapter variable {name}")))?;
                var.set(&var.as_tensor().zeros_like()?)?;
            }
        }
        let opt = AdamW::new(vars.all_vars(), ParamsAdamW { lr: cfg.lr, weight_decay: 0.0, ..Default::default() })?;
        Ok(Adapters { shape, cfg: *cfg, device, vars, g_l, g_i, f, opt, steps: 0 })
    }

    pub fn shape(&self) -> &AdapterShape {
        &self.shape
    }

    pub fn steps(&self) -> u64 {
        self.steps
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

    /// Eq. 5: the adapted VLE reward of each of `frames` (`n x image_dim`)
    /// for the task sentence's embedding `text`.
    pub fn rewards(&self, frames: &[f32], text: &[f32]) -> Result<Vec<f32>> {
        let n = frames.len() / self.shape.image_dim;
        if n == 0 {
            return Ok(vec![]);
        }
        let x = Tensor::from_slice(frames, (n, self.shape.image_dim), &self.device)?;
        self.cosines(&x, &self.text(text)?)?.to_vec1()
    }

    /// The step's loss: Bradley-Terry on the VLE returns of `pairs` plus,
    /// with `transitions`, the weighted inverse-dynamics loss; also the two
    /// parts.
    fn loss(&self, text: &[f32], pairs: Option<&PairBatch>, transitions: Option<&TransitionBatch>) -> Result<(Tensor, f32, f32)> {
        let mut total = Tensor::zeros((), DType::F32, &self.device)?;
        let (mut pref, mut inv) = (0.0, 0.0);
        if let Some(p) = pairs.filter(|p| !p.right_mass.is_empty()) {
            let b = p.right_mass.len();
            let x = Tensor::from_slice(p.frames, (b * 2 * p.seg_len, self.shape.image_dim), &self.device)?;
            let returns = (self.cosines(&x, &self.text(text)?)?.reshape((b, 2, p.seg_len))?.sum(2)? / self.cfg.temperature)?;
            let l = bt_loss(&returns, &Tensor::from_slice(p.right_mass, b, &self.device)?)?;
            pref = l.to_scalar::<f32>()?;
            total = (total + l)?;
        }
        if let Some(t) = transitions.filter(|t| !t.actions.is_empty()) {
            let n = t.actions.len() / self.shape.act_dim;
            let d = self.shape.image_dim;
            let now = self.adapt(&self.g_i, &Tensor::from_slice(t.now, (n, d), &self.device)?)?;
            let next = self.adapt(&self.g_i, &Tensor::from_slice(t.next, (n, d), &self.device)?)?;
            let predicted = self.f.forward(&Tensor::cat(&[&now, &next], 1)?)?;
            let a = Tensor::from_slice(t.actions, (n, self.shape.act_dim), &self.device)?;
            let l = (predicted - a)?.sqr()?.sum(1)?.mean_all()?;
            inv = l.to_scalar::<f32>()?;
            total = (total + (l * self.cfg.invdyn_weight)?)?;
        }
        Ok((total, pref, inv))
    }

    /// One Adam step on the loss of [`Adapters::loss`].
    pub fn step(&mut self, text: &[f32], pairs: Option<&PairBatch>, transitions: Option<&TransitionBatch>) -> Result<AdaptStats> {
        let (total, pref_loss, invdyn_loss) = self.loss(text, pairs, transitions)?;
        if pairs.is_some_and(|p| !p.right_mass.is_empty()) || transitions.is_some_and(|t| !t.actions.is_empty()) {
            self.opt.backward_step(&total)?;
            self.steps += 1;
        }
        Ok(AdaptStats { pref_loss, invdyn_loss, steps: self.steps })
    }

    /// Every parameter, named `adapt.<net>.l<i>.weight/bias`.
    pub fn tensors(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        roved_nn::snapshot::insert_prefixed(&self.vars, "adapt.", &mut out)?;
        Ok(out)
    }

    /// Sets every parameter from `t` (names as [`Adapters::tensors`]).
    pub fn set_tensors(&mut self, t: &HashMap<String, Tensor>) -> Result<()> {
        for (var, value) in roved_nn::snapshot::stage_prefixed(&self.vars, "adapt.", t, &self.device)? {
            var.set(&value)?;
        }
        Ok(())
    }

    /// The adapters saved in `dir` by [`Adapters::save`], whatever their
    /// shape (for inspection and the VLE report; training parameters are
    /// the defaults).
    pub fn from_dir(dir: &Path) -> std::result::Result<Self, AdapterFileError> {
        let mut a = Adapters::new(&AdapterParams::default(), read_shape(dir)?).map_err(|e| io_error(&dir.join(SHAPE_FILE), e))?;
        a.load_weights(dir)?;
        Ok(a)
    }

    /// Writes the weights and their shape into `dir`.
    pub fn save(&self, dir: &Path) -> std::result::Result<(), AdapterFileError> {
        std::fs::create_dir_all(dir).map_err(|e| io_error(dir, e))?;
        let shape = serde_json::to_string_pretty(&self.shape).expect("shape serialises");
        let path = dir.join(SHAPE_FILE);
        std::fs::write(&path, shape).map_err(|e| io_error(&path, e))?;
        let path = dir.join(WEIGHTS_FILE);
        let tensors = self.tensors().map_err(|e| io_error(&path, e))?;
        candle_core::safetensors::save(&tensors, &path).map_err(|e| io_error(&path, e))
    }

    /// Loads the weights saved in `dir` by [`Adapters::save`]; refuses
    /// adapters made for another backbone or of other sizes.
    pub fn load(&mut self, dir: &Path) -> std::result::Result<(), AdapterFileError> {
        let theirs = read_shape(dir)?;
        if theirs != self.shape {
            let path = dir.join(SHAPE_FILE).display().to_string();
            return Err(AdapterFileError::Mismatch { path, ours: Box::new(self.shape.clone()), theirs: Box::new(theirs) });
        }
        self.load_weights(dir)
    }

    fn load_weights(&mut self, dir: &Path) -> std::result::Result<(), AdapterFileError> {
        let path = dir.join(WEIGHTS_FILE);
        let tensors = candle_core::safetensors::load(&path, &self.device).map_err(|e| io_error(&path, e))?;
        self.set_tensors(&tensors).map_err(|e| io_error(&path, e))
    }
}

fn io_error(path: &Path, message: impl std::fmt::Display) -> AdapterFileError {
    AdapterFileError::Io { path: path.display().to_string(), message: message.to_string() }
}

/// The shape of the adapters saved in `dir` (its `adapters.json`).
pub fn read_shape(dir: &Path) -> std::result::Result<AdapterShape, AdapterFileError> {
    let path = dir.join(SHAPE_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| io_error(&path, format!("{e} (a ROVED run writes it at its end)")))?;
    serde_json::from_str(&text).map_err(|e| io_error(&path, format!("not an adapter shape: {e}")))
}

/// Why saved adapters cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum AdapterFileError {
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error(
        "{path}: the adapters were trained for backbone {:?} ({} text, {} image dims, action {}, sizes {}/{}/{}, residual {}), this run has backbone {:?} ({} text, {} image dims, action {}, sizes {}/{}/{}, residual {}); start from a run with the same vle.backbone and adapt sizes and form, or clear adapt.init_from",
        theirs.backbone, theirs.text_dim, theirs.image_dim, theirs.act_dim, theirs.hidden, theirs.out, theirs.invdyn_hidden, theirs.residual,
        ours.backbone, ours.text_dim, ours.image_dim, ours.act_dim, ours.hidden, ours.out, ours.invdyn_hidden, ours.residual
    )]
    Mismatch { path: String, ours: Box<AdapterShape>, theirs: Box<AdapterShape> },
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn shape() -> AdapterShape {
        AdapterShape { backbone: "test".into(), text_dim: 6, image_dim: 5, act_dim: 2, hidden: 8, out: 4, invdyn_hidden: 3, residual: false }
    }

    fn residual_shape() -> AdapterShape {
        AdapterShape { text_dim: 5, out: 5, residual: true, ..shape() }
    }

    fn random(rng: &mut impl Rng, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.gen_range(-1.0..1.0)).collect()
    }

    #[test]
    fn rewards_are_cosines_of_the_adapted_embeddings() {
        let a = Adapters::new(&AdapterParams::default(), shape()).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let (text, frames) = (random(&mut rng, 6), random(&mut rng, 15));
        let r = a.rewards(&frames, &text).unwrap();
        // By hand: G_L(text) and G_I(frame) through the same layers.
        let t = a.g_l.forward(&Tensor::from_slice(&text, (1, 6), &Device::Cpu).unwrap()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (i, &ri) in r.iter().enumerate() {
            let x = Tensor::from_slice(&frames[i * 5..(i + 1) * 5], (1, 5), &Device::Cpu).unwrap();
            let g = a.g_i.forward(&x).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let cos = roved_pref::vle::rewards(&g, &t).unwrap()[0];
            assert!((ri - cos).abs() < 1e-5, "{ri} vs {cos}");
        }
    }

    /// The loss at a perturbed value of one parameter.
    fn loss_with(a: &Adapters, name: &str, index: usize, delta: f32, text: &[f32], p: &PairBatch, t: &TransitionBatch) -> f32 {
        let mut all = a.tensors().unwrap();
        let orig = all[name].clone();
        let mut v = orig.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        v[index] += delta;
        all.insert(name.to_string(), Tensor::from_vec(v, orig.shape(), &Device::Cpu).unwrap());
        let mut b = Adapters::new(&a.cfg, a.shape.clone()).unwrap();
        b.set_tensors(&all).unwrap();
        b.loss(text, Some(p), Some(t)).unwrap().0.to_scalar::<f32>().unwrap()
    }

    #[test]
    fn the_gradients_of_both_losses_are_the_finite_differences() {
        for (s, seed) in [(shape(), 2), (residual_shape(), 3)] {
            gradients_match_finite_differences(s, seed);
        }
    }

    fn gradients_match_finite_differences(s: AdapterShape, seed: u64) {
        let (td, d, ad) = (s.text_dim, s.image_dim, s.act_dim);
        let cfg = AdapterParams { invdyn_weight: 0.7, temperature: 0.5, ..AdapterParams::default() };
        let mut a = Adapters::new(&cfg, s).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        // Weights from a seeded generator (candle's own initialisation is
        // not seeded), so that no run meets a ReLU kink within the step.
        let sorted: std::collections::BTreeMap<String, Tensor> = a.tensors().unwrap().into_iter().collect();
        let seeded: HashMap<String, Tensor> = sorted
            .into_iter()
            .map(|(k, t)| {
                let v = random(&mut rng, t.elem_count());
                (k, Tensor::from_vec(v, t.shape(), &Device::Cpu).unwrap())
            })
            .collect();
        a.set_tensors(&seeded).unwrap();
        let text = random(&mut rng, td);
        let frames = random(&mut rng, 3 * 2 * 4 * d);
        let pairs = PairBatch { frames: &frames, right_mass: &[1.0, 0.0, 0.5], seg_len: 4 };
        let (now, next, actions) = (random(&mut rng, 7 * d), random(&mut rng, 7 * d), random(&mut rng, 7 * ad));
        let trans = TransitionBatch { now: &now, next: &next, actions: &actions };
        let (loss, _, _) = a.loss(&text, Some(&pairs), Some(&trans)).unwrap();
        let grads = loss.backward().unwrap();
        let vars = a.vars.data().lock().unwrap().clone();
        // Small enough that no ReLU kink lies within the step here (at
        // 1e-2 one did for the residual form: the differences of one hidden
        // unit's weights changed with the step), large enough for f32.
        let h = 1e-3f32;
        let mut checked = 0;
        for name in ["g_l.l0.weight", "g_l.l1.bias", "g_i.l0.weight", "g_i.l1.weight", "f.l0.weight", "f.l1.bias"] {
            let g = grads.get(vars[name].as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for index in [0, g.len() / 2, g.len() - 1] {
                let fd = (loss_with(&a, &format!("adapt.{name}"), index, h, &text, &pairs, &trans)
                    - loss_with(&a, &format!("adapt.{name}"), index, -h, &text, &pairs, &trans))
                    / (2.0 * h);
                assert!(
                    (fd - g[index]).abs() < 2e-3 + 2e-2 * fd.abs(),
                    "{name}[{index}] (residual {}): autograd {} vs finite difference {fd}",
                    a.shape.residual,
                    g[index]
                );
                checked += 1;
            }
        }
        assert_eq!(checked, 18);
    }

    #[test]
    fn training_on_labelled_pairs_ranks_them_and_inverse_dynamics_learns_the_action() {
        let s = AdapterShape { text_dim: 3, image_dim: 3, act_dim: 1, ..shape() };
        let cfg = AdapterParams { lr: 1e-2, ..AdapterParams::default() };
        let mut a = Adapters::new(&cfg, s).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let text = [1.0, 0.0, 0.0];
        // Frames whose first coordinate is the progress: the right segment
        // is preferred when its frames are further on.
        let (mut frames, mut y) = (Vec::new(), Vec::new());
        for _ in 0..16 {
            let (l, r): (f32, f32) = (rng.gen_range(0.0..1.0), rng.gen_range(0.0..1.0));
            for p in [l, r] {
                for _ in 0..4 {
                    frames.extend([p, rng.gen_range(-0.1..0.1), rng.gen_range(-0.1..0.1)]);
                }
            }
            y.push(if r > l { 1.0 } else { 0.0 });
        }
        // The action is the change of the second coordinate.
        let now = random(&mut rng, 32 * 3);
        let acts: Vec<f32> = (0..32).map(|_| rng.gen_range(-0.5..0.5)).collect();
        let next: Vec<f32> = now.chunks(3).zip(&acts).flat_map(|(c, a)| [c[0], c[1] + a, c[2]]).collect();
        let pairs = PairBatch { frames: &frames, right_mass: &y, seg_len: 4 };
        let trans = TransitionBatch { now: &now, next: &next, actions: &acts };
        let first = a.step(&text, Some(&pairs), Some(&trans)).unwrap();
        let mut last = first;
        for _ in 0..300 {
            last = a.step(&text, Some(&pairs), Some(&trans)).unwrap();
        }
        assert!(last.pref_loss < 0.5 * first.pref_loss, "{first:?} -> {last:?}");
        assert!(last.invdyn_loss < 0.5 * first.invdyn_loss, "{first:?} -> {last:?}");
        assert_eq!(last.steps, 301);
    }

    #[test]
    fn residual_adapters_start_at_the_frozen_vle_and_move_from_it() {
        let mut a = Adapters::new(&AdapterParams { lr: 1e-2, ..AdapterParams::default() }, residual_shape()).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let (text, frames) = (random(&mut rng, 5), random(&mut rng, 2 * 2 * 3 * 5));
        let frozen = roved_pref::vle::rewards(&frames, &text).unwrap();
        let start = a.rewards(&frames, &text).unwrap();
        for (s, f) in start.iter().zip(&frozen) {
            assert!((s - f).abs() < 1e-6, "{start:?} vs frozen {frozen:?}");
        }
        // Labels against the frozen ranking: training moves the rewards.
        let returns: Vec<f32> = frozen.chunks(3).map(|c| c.iter().sum()).collect();
        let y: Vec<f32> = returns.chunks(2).map(|r| if r[1] > r[0] { 0.0 } else { 1.0 }).collect();
        let pairs = PairBatch { frames: &frames, right_mass: &y, seg_len: 3 };
        let first = a.step(&text, Some(&pairs), None).unwrap();
        let mut last = first;
        for _ in 0..100 {
            last = a.step(&text, Some(&pairs), None).unwrap();
        }
        assert!(last.pref_loss < first.pref_loss, "{first:?} -> {last:?}");
        let moved = a.rewards(&frames, &text).unwrap();
        assert!(moved.iter().zip(&frozen).any(|(m, f)| (m - f).abs() > 1e-3), "{moved:?} vs frozen {frozen:?}");
    }

    #[test]
    fn residual_adapters_need_one_size_and_old_shapes_are_plain_mlps() {
        let e = Adapters::new(&AdapterParams::default(), AdapterShape { residual: true, ..shape() }).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("residual adapters need equal text (6), image (5) and output (4) sizes"), "{e}");
        let old = r#"{"backbone":"roved","text_dim":128,"image_dim":128,"act_dim":4,"hidden":256,"out":64,"invdyn_hidden":64}"#;
        let s: AdapterShape = serde_json::from_str(old).unwrap();
        assert!(!s.residual);
    }

    #[test]
    fn saved_adapters_load_and_another_backbone_is_refused() {
        let dir = std::env::temp_dir().join(format!("roved-adapters-{}", std::process::id()));
        let a = Adapters::new(&AdapterParams::default(), shape()).unwrap();
        a.save(&dir).unwrap();
        let mut b = Adapters::new(&AdapterParams::default(), shape()).unwrap();
        b.load(&dir).unwrap();
        let c = Adapters::from_dir(&dir).unwrap();
        assert_eq!(c.shape(), a.shape());
        let (x, t) = ([0.1, 0.2, 0.3, 0.4, 0.5], [1.0, 0.0, 0.0, 0.5, 0.0, 0.0]);
        assert_eq!(a.rewards(&x, &t).unwrap(), b.rewards(&x, &t).unwrap());
        assert_eq!(a.rewards(&x, &t).unwrap(), c.rewards(&x, &t).unwrap());
        let mut other = Adapters::new(&AdapterParams::default(), AdapterShape { backbone: "clip-rn50".into(), ..shape() }).unwrap();
        let e = other.load(&dir).unwrap_err().to_string();
        assert!(e.contains("adapters.json") && e.contains("\"test\"") && e.contains("\"clip-rn50\"") && e.contains("adapt.init_from"), "{e}");
        let mut residual = Adapters::new(&AdapterParams::default(), residual_shape()).unwrap();
        let e = residual.load(&dir).unwrap_err().to_string();
        assert!(e.contains("residual false") && e.contains("residual true"), "{e}");
        let e = other.load(&dir.join("missing")).unwrap_err().to_string();
        assert!(e.contains("missing/adapters.json"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
