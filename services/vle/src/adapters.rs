//! The VLE's trainable adapters (paper Sec. IV-B): G_L on the frozen text
//! embedding F_L(l), G_I on each frozen frame embedding F_I(o_t), and the
//! inverse-dynamics head f, trained on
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
//! Two engines compute the same step ([`AdapterEngine`], the learner's
//! `compute.engine`): hand-written passes on `roved_nn`'s fused MLPs
//! (`fused`, the default) and candle's autograd (`autograd`). The tests
//! below compare their gradients, and candle's with finite differences.
//!
//! The residual form (`adapt.residual`, not in the paper) is
//! `G(x) = x + MLP(x)` with the MLP's last layer started at zero, its
//! output of the backbone's size: at the start the adapted reward (Eq. 5)
//! is the frozen one (Eq. 3), and training moves it from there instead of
//! from a random mapping.

mod autograd;
mod fused;

use autograd::CandleNets;
use candle_core::{Result, Tensor};
use fused::FusedNets;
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

/// Which code computes the adapters' training step.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum AdapterEngine {
    /// Hand-written forward and backward passes on fused CPU MLPs and an
    /// in-place Adam.
    #[default]
    Fused,
    /// candle's autograd and AdamW (CPU).
    Candle,
}

/// How the adapters learn (`adapt.lr`, `adapt.invdyn_weight`,
/// `adapt.temperature`) and on which engine.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdapterParams {
    pub lr: f64,
    /// Weight of the inverse-dynamics loss against the preference loss.
    pub invdyn_weight: f64,
    /// The Bradley-Terry logits are the VLE returns divided by this.
    pub temperature: f64,
    pub engine: AdapterEngine,
}

impl Default for AdapterParams {
    fn default() -> Self {
        AdapterParams { lr: 3e-4, invdyn_weight: 1.0, temperature: 1.0, engine: AdapterEngine::Fused }
    }
}

/// The losses of one step (0 where a part had no data).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct AdaptStats {
    pub pref_loss: f32,
    pub invdyn_loss: f32,
    pub steps: u64,
}

enum Nets {
    Fused(Box<FusedNets>),
    Candle(Box<CandleNets>),
}

pub struct Adapters {
    shape: AdapterShape,
    cfg: AdapterParams,
    nets: Nets,
    steps: u64,
}

/// The file names of saved adapters inside a checkpoint directory.
pub const WEIGHTS_FILE: &str = "adapters.safetensors";
pub const SHAPE_FILE: &str = "adapters.json";

/// Parameter names start with this; the fused engine's optimizer state
/// with [`OPTIMIZER_PREFIX`].
const PARAMS_PREFIX: &str = "adapt.";
const OPTIMIZER_PREFIX: &str = "adam.adapt.";

fn invalid(message: String) -> candle_core::Error {
    candle_core::Error::Msg(message)
}

impl Adapters {
    pub fn new(cfg: &AdapterParams, shape: AdapterShape) -> Result<Self> {
        let sizes = [shape.text_dim, shape.image_dim, shape.act_dim, shape.hidden, shape.out, shape.invdyn_hidden];
        if sizes.contains(&0) {
            return Err(invalid(format!("adapter sizes must be positive: {shape:?}")));
        }
        if shape.residual && (shape.text_dim != shape.image_dim || shape.out != shape.image_dim) {
            return Err(invalid(format!(
                "residual adapters need equal text ({}), image ({}) and output ({}) sizes",
                shape.text_dim, shape.image_dim, shape.out
            )));
        }
        // Both engines start from candle's initialisation.
        let candle = CandleNets::new(cfg, &shape)?;
        let nets = match cfg.engine {
            AdapterEngine::Fused => Nets::Fused(Box::new(FusedNets::from_varmap(&candle.vars, &shape, cfg)?)),
            AdapterEngine::Candle => Nets::Candle(Box::new(candle)),
        };
        Ok(Adapters { shape, cfg: *cfg, nets, steps: 0 })
    }

    pub fn shape(&self) -> &AdapterShape {
        &self.shape
    }

    pub fn steps(&self) -> u64 {
        self.steps
    }

    fn check_text(&self, text: &[f32]) -> Result<()> {
        match text.len() == self.shape.text_dim {
            true => Ok(()),
            false => Err(invalid(format!("the sentence embedding has {} values, the adapters take {}", text.len(), self.shape.text_dim))),
        }
    }

    /// Eq. 5: the adapted VLE reward of each of `frames` (`n x image_dim`)
    /// for the task sentence's embedding `text`.
    pub fn rewards(&self, frames: &[f32], text: &[f32]) -> Result<Vec<f32>> {
        self.check_text(text)?;
        let d = self.shape.image_dim;
        if !frames.len().is_multiple_of(d) {
            return Err(invalid(format!("{} frame values are not rows of {d}", frames.len())));
        }
        let n = frames.len() / d;
        if n == 0 {
            return Ok(vec![]);
        }
        match &self.nets {
            Nets::Fused(f) => Ok(f.rewards(frames, n, text)),
            Nets::Candle(c) => c.rewards(frames, n, text),
        }
    }

    /// The parts of a step that have data, checked against the shape.
    fn batches<'a, 'b>(
        &self,
        pairs: Option<&'a PairBatch<'b>>,
        transitions: Option<&'a TransitionBatch<'b>>,
    ) -> Result<(Option<&'a PairBatch<'b>>, Option<&'a TransitionBatch<'b>>)> {
        let (d, a) = (self.shape.image_dim, self.shape.act_dim);
        let pairs = pairs.filter(|p| !p.right_mass.is_empty());
        if let Some(p) = pairs {
            let want = p.right_mass.len() * 2 * p.seg_len * d;
            if p.seg_len == 0 || p.frames.len() != want {
                return Err(invalid(format!("{} pairs of {}-frame segments need {want} frame values, got {}", p.right_mass.len(), p.seg_len, p.frames.len())));
            }
        }
        let transitions = transitions.filter(|t| !t.actions.is_empty());
        if let Some(t) = transitions {
            let n = t.actions.len() / a;
            if t.actions.len() != n * a || t.now.len() != n * d || t.next.len() != n * d {
                return Err(invalid(format!(
                    "transitions: {} action, {} and {} frame values are not {n} rows of {a} and {d}",
                    t.actions.len(),
                    t.now.len(),
                    t.next.len()
                )));
            }
        }
        Ok((pairs, transitions))
    }

    /// One Adam step on the Bradley-Terry loss of `pairs` plus, with
    /// `transitions`, the weighted inverse-dynamics loss. Nothing without
    /// data; an error, changing nothing, where the sizes disagree with the
    /// shape.
    pub fn step(&mut self, text: &[f32], pairs: Option<&PairBatch>, transitions: Option<&TransitionBatch>) -> Result<AdaptStats> {
        self.check_text(text)?;
        let (pairs, transitions) = self.batches(pairs, transitions)?;
        if pairs.is_none() && transitions.is_none() {
            return Ok(AdaptStats { steps: self.steps, ..AdaptStats::default() });
        }
        let (pref_loss, invdyn_loss) = match &mut self.nets {
            Nets::Fused(f) => f.step(&self.cfg, text, pairs, transitions),
            Nets::Candle(c) => c.step(&self.cfg, text, pairs, transitions)?,
        };
        self.steps += 1;
        Ok(AdaptStats { pref_loss, invdyn_loss, steps: self.steps })
    }

    /// Every parameter, named `adapt.<net>.l<i>.weight/bias`.
    fn params(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        match &self.nets {
            Nets::Fused(f) => out.extend(f.params(PARAMS_PREFIX)?),
            Nets::Candle(c) => c.params(PARAMS_PREFIX, &mut out)?,
        }
        Ok(out)
    }

    /// Every parameter, named `adapt.<net>.l<i>.weight/bias`, and for the
    /// fused engine its optimizer state (`adam.adapt.<net>.m/v/t`): what a
    /// checkpoint keeps.
    pub fn tensors(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = self.params()?;
        if let Nets::Fused(f) = &self.nets {
            out.extend(f.optimizer(OPTIMIZER_PREFIX)?);
        }
        Ok(out)
    }

    /// Sets every parameter from `t` (names as [`Adapters::tensors`]), and
    /// the fused engine's optimizer state where `t` has it (else its
    /// moments start afresh, as candle's always do).
    pub fn set_tensors(&mut self, t: &HashMap<String, Tensor>) -> Result<()> {
        match &mut self.nets {
            Nets::Fused(f) => f.set(PARAMS_PREFIX, OPTIMIZER_PREFIX, t),
            Nets::Candle(c) => c.set(PARAMS_PREFIX, t),
        }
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
        let tensors = self.params().map_err(|e| io_error(&path, e))?;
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
        let tensors = candle_core::safetensors::load(&path, &candle_core::Device::Cpu).map_err(|e| io_error(&path, e))?;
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
    use candle_core::Device;
    use rand::{Rng, SeedableRng};

    const ENGINES: [AdapterEngine; 2] = [AdapterEngine::Fused, AdapterEngine::Candle];

    fn shape() -> AdapterShape {
        AdapterShape { backbone: "test".into(), text_dim: 6, image_dim: 5, act_dim: 2, hidden: 8, out: 4, invdyn_hidden: 3, residual: false }
    }

    fn residual_shape() -> AdapterShape {
        AdapterShape { text_dim: 5, out: 5, residual: true, ..shape() }
    }

    fn on(engine: AdapterEngine) -> AdapterParams {
        AdapterParams { engine, ..AdapterParams::default() }
    }

    fn random(rng: &mut impl Rng, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.gen_range(-1.0..1.0)).collect()
    }

    /// Parameters from a seeded generator (candle's own initialisation is
    /// not seeded), so that no comparison meets a ReLU kink by chance.
    fn seed_weights(a: &mut Adapters, rng: &mut impl Rng) {
        let sorted: std::collections::BTreeMap<String, Tensor> = a.params().unwrap().into_iter().collect();
        let seeded: HashMap<String, Tensor> =
            sorted.into_iter().map(|(k, t)| (k, Tensor::from_vec(random(rng, t.elem_count()), t.shape(), &Device::Cpu).unwrap())).collect();
        a.set_tensors(&seeded).unwrap();
    }

    /// `x -> relu(x W0^T + b0) W1^T + b1` of one row, from the named tensors.
    fn by_hand(t: &HashMap<String, Tensor>, net: &str, x: &[f32]) -> Vec<f32> {
        let get = |k: &str| -> (Vec<f32>, usize) {
            let v = &t[&format!("adapt.{net}.{k}")];
            (v.flatten_all().unwrap().to_vec1().unwrap(), v.dims()[0])
        };
        let layer = |x: &[f32], l: usize, relu: bool| -> Vec<f32> {
            let ((w, o), (b, _)) = (get(&format!("l{l}.weight")), get(&format!("l{l}.bias")));
            (0..o)
                .map(|r| {
                    let y = b[r] + w[r * x.len()..(r + 1) * x.len()].iter().zip(x).map(|(w, x)| w * x).sum::<f32>();
                    if relu {
                        y.max(0.0)
                    } else {
                        y
                    }
                })
                .collect()
        };
        layer(&layer(x, 0, true), 1, false)
    }

    #[test]
    fn rewards_are_cosines_of_the_adapted_embeddings() {
        for engine in ENGINES {
            let mut a = Adapters::new(&on(engine), shape()).unwrap();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
            seed_weights(&mut a, &mut rng);
            let (text, frames) = (random(&mut rng, 6), random(&mut rng, 15));
            let r = a.rewards(&frames, &text).unwrap();
            let t = a.params().unwrap();
            let u = by_hand(&t, "g_l", &text);
            assert_eq!(r.len(), 3);
            for (i, &ri) in r.iter().enumerate() {
                let g = by_hand(&t, "g_i", &frames[i * 5..(i + 1) * 5]);
                let cos = roved_pref::vle::rewards(&g, &u).unwrap()[0];
                assert!((ri - cos).abs() < 1e-5, "{engine:?}: {ri} vs {cos}");
            }
        }
    }

    /// A step's data: pairs (with a tie) and transitions.
    struct Data {
        text: Vec<f32>,
        frames: Vec<f32>,
        y: Vec<f32>,
        now: Vec<f32>,
        next: Vec<f32>,
        actions: Vec<f32>,
    }

    impl Data {
        fn new(s: &AdapterShape, rng: &mut impl Rng) -> Data {
            let (td, d, ad) = (s.text_dim, s.image_dim, s.act_dim);
            Data {
                text: random(rng, td),
                frames: random(rng, 3 * 2 * 4 * d),
                y: vec![1.0, 0.0, 0.5],
                now: random(rng, 7 * d),
                next: random(rng, 7 * d),
                actions: random(rng, 7 * ad),
            }
        }

        fn pairs(&self) -> PairBatch<'_> {
            PairBatch { frames: &self.frames, right_mass: &self.y, seg_len: 4 }
        }

        fn transitions(&self) -> TransitionBatch<'_> {
            TransitionBatch { now: &self.now, next: &self.next, actions: &self.actions }
        }
    }

    fn candle(a: &Adapters) -> &CandleNets {
        match &a.nets {
            Nets::Candle(c) => c,
            Nets::Fused(_) => panic!("not the candle engine"),
        }
    }

    /// The loss at a perturbed value of one parameter (candle engine).
    fn loss_with(a: &Adapters, name: &str, index: usize, delta: f32, d: &Data) -> f32 {
        let mut all = a.tensors().unwrap();
        let orig = all[name].clone();
        let mut v = orig.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        v[index] += delta;
        all.insert(name.to_string(), Tensor::from_vec(v, orig.shape(), &Device::Cpu).unwrap());
        let mut b = Adapters::new(&a.cfg, a.shape.clone()).unwrap();
        b.set_tensors(&all).unwrap();
        candle(&b).loss(&a.cfg, &d.text, Some(&d.pairs()), Some(&d.transitions())).unwrap().0.to_scalar::<f32>().unwrap()
    }

    /// candle's gradients of `d`'s losses (as `a`'s named parameters).
    fn candle_gradients(a: &Adapters, pairs: Option<&PairBatch>, trans: Option<&TransitionBatch>, text: &[f32]) -> HashMap<String, Vec<f32>> {
        let c = candle(a);
        let (loss, _, _) = c.loss(&a.cfg, text, pairs, trans).unwrap();
        let grads = loss.backward().unwrap();
        let vars = c.vars.data().lock().unwrap();
        vars.iter()
            .map(|(k, v)| {
                let g = grads.get(v.as_tensor()).map(|g| g.flatten_all().unwrap().to_vec1::<f32>().unwrap()).unwrap_or_else(|| vec![0.0; v.elem_count()]);
                (format!("adapt.{k}"), g)
            })
            .collect()
    }

    #[test]
    fn candles_gradients_of_both_losses_are_the_finite_differences() {
        for (s, seed) in [(shape(), 2), (residual_shape(), 3)] {
            let cfg = AdapterParams { invdyn_weight: 0.7, temperature: 0.5, engine: AdapterEngine::Candle, ..AdapterParams::default() };
            let mut a = Adapters::new(&cfg, s).unwrap();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            seed_weights(&mut a, &mut rng);
            let d = Data::new(&a.shape, &mut rng);
            let grads = candle_gradients(&a, Some(&d.pairs()), Some(&d.transitions()), &d.text);
            // Small enough that no ReLU kink lies within the step here (at
            // 1e-2 one did for the residual form: the differences of one
            // hidden unit's weights changed with the step), large enough
            // for f32.
            let h = 1e-3f32;
            let mut checked = 0;
            for name in ["g_l.l0.weight", "g_l.l1.bias", "g_i.l0.weight", "g_i.l1.weight", "f.l0.weight", "f.l1.bias"] {
                let name = format!("adapt.{name}");
                let g = &grads[&name];
                for index in [0, g.len() / 2, g.len() - 1] {
                    let fd = (loss_with(&a, &name, index, h, &d) - loss_with(&a, &name, index, -h, &d)) / (2.0 * h);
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
    }

    #[test]
    fn the_fused_gradients_and_losses_are_candles_autograd_ones() {
        for (s, seed) in [(shape(), 5), (residual_shape(), 6)] {
            let cfg = AdapterParams { invdyn_weight: 0.7, temperature: 0.5, ..AdapterParams::default() };
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let mut c = Adapters::new(&AdapterParams { engine: AdapterEngine::Candle, ..cfg }, s.clone()).unwrap();
            seed_weights(&mut c, &mut rng);
            let mut f = Adapters::new(&cfg, s.clone()).unwrap();
            f.set_tensors(&c.params().unwrap()).unwrap();
            let d = Data::new(&s, &mut rng);
            let (p, t) = (d.pairs(), d.transitions());
            // Both parts, pairs alone, transitions alone.
            for (pairs, trans) in [(Some(&p), Some(&t)), (Some(&p), None), (None, Some(&t))] {
                let want = candle_gradients(&c, pairs, trans, &d.text);
                let (_, want_pref, want_inv) = candle(&c).loss(&cfg, &d.text, pairs, trans).unwrap();
                let Nets::Fused(nets) = &mut f.nets else { panic!("not the fused engine") };
                let (pref, inv) = nets.gradients(&cfg, &d.text, pairs, trans);
                let case = format!("residual {}, pairs {}, transitions {}", s.residual, pairs.is_some(), trans.is_some());
                assert!((pref - want_pref).abs() < 1e-5 && (inv - want_inv).abs() < 1e-5, "{case}: losses {pref} {inv} vs {want_pref} {want_inv}");
                // The gradients in the fused layout: weight, then bias, per layer.
                let [gl, gi, gf] = nets.last_gradients();
                for (net, got) in [("g_l", gl), ("g_i", gi), ("f", gf)] {
                    let want: Vec<f32> =
                        (0..2).flat_map(|l| ["weight", "bias"].map(|k| format!("adapt.{net}.l{l}.{k}"))).flat_map(|k| want[&k].clone()).collect();
                    assert_eq!(got.len(), want.len(), "{case}: {net}");
                    let scale = want.iter().fold(1e-6f32, |m, x| m.max(x.abs()));
                    let err = got.iter().zip(&want).fold(0f32, |m, (a, b)| m.max((a - b).abs())) / scale;
                    assert!(err < 1e-4, "{case}: {net} gradient differs by {err} of its largest");
                }
            }
        }
    }

    #[test]
    fn both_engines_train_alike_from_the_same_weights() {
        let cfg = AdapterParams { lr: 1e-2, ..AdapterParams::default() };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut c = Adapters::new(&AdapterParams { engine: AdapterEngine::Candle, ..cfg }, shape()).unwrap();
        seed_weights(&mut c, &mut rng);
        let mut f = Adapters::new(&cfg, shape()).unwrap();
        f.set_tensors(&c.params().unwrap()).unwrap();
        let d = Data::new(&shape(), &mut rng);
        let frames = random(&mut rng, 20 * 5);
        for _ in 0..20 {
            let sc = c.step(&d.text, Some(&d.pairs()), Some(&d.transitions())).unwrap();
            let sf = f.step(&d.text, Some(&d.pairs()), Some(&d.transitions())).unwrap();
            assert!((sc.pref_loss - sf.pref_loss).abs() < 1e-3 && (sc.invdyn_loss - sf.invdyn_loss).abs() < 1e-3, "{sc:?} vs {sf:?}");
            assert_eq!(sc.steps, sf.steps);
        }
        let (rc, rf) = (c.rewards(&frames, &d.text).unwrap(), f.rewards(&frames, &d.text).unwrap());
        for (x, y) in rc.iter().zip(&rf) {
            assert!((x - y).abs() < 1e-3, "{rc:?} vs {rf:?}");
        }
    }

    #[test]
    fn training_on_labelled_pairs_ranks_them_and_inverse_dynamics_learns_the_action() {
        for engine in ENGINES {
            let s = AdapterShape { text_dim: 3, image_dim: 3, act_dim: 1, ..shape() };
            let cfg = AdapterParams { lr: 1e-2, engine, ..AdapterParams::default() };
            let mut a = Adapters::new(&cfg, s).unwrap();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
            let text = [1.0, 0.0, 0.0];
            // Frames whose first coordinate is the progress: the right
            // segment is preferred when its frames are further on.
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
            assert!(last.pref_loss < 0.5 * first.pref_loss, "{engine:?}: {first:?} -> {last:?}");
            assert!(last.invdyn_loss < 0.5 * first.invdyn_loss, "{engine:?}: {first:?} -> {last:?}");
            assert_eq!(last.steps, 301);
        }
    }

    #[test]
    fn residual_adapters_start_at_the_frozen_vle_and_move_from_it() {
        for engine in ENGINES {
            let mut a = Adapters::new(&AdapterParams { lr: 1e-2, engine, ..AdapterParams::default() }, residual_shape()).unwrap();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
            let (text, frames) = (random(&mut rng, 5), random(&mut rng, 2 * 2 * 3 * 5));
            let frozen = roved_pref::vle::rewards(&frames, &text).unwrap();
            let start = a.rewards(&frames, &text).unwrap();
            for (s, f) in start.iter().zip(&frozen) {
                assert!((s - f).abs() < 1e-6, "{engine:?}: {start:?} vs frozen {frozen:?}");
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
            assert!(last.pref_loss < first.pref_loss, "{engine:?}: {first:?} -> {last:?}");
            let moved = a.rewards(&frames, &text).unwrap();
            assert!(moved.iter().zip(&frozen).any(|(m, f)| (m - f).abs() > 1e-3), "{engine:?}: {moved:?} vs frozen {frozen:?}");
        }
    }

    #[test]
    fn batches_of_the_wrong_size_are_refused_and_change_nothing() {
        for engine in ENGINES {
            let mut a = Adapters::new(&on(engine), shape()).unwrap();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
            let d = Data::new(&shape(), &mut rng);
            let before = a.params().unwrap();
            let short = PairBatch { frames: &d.frames[1..], ..d.pairs() };
            let e = a.step(&d.text, Some(&short), None).unwrap_err().to_string();
            assert!(e.contains("3 pairs of 4-frame segments need 120 frame values, got 119"), "{engine:?}: {e}");
            let odd = TransitionBatch { now: &d.now[..30], ..d.transitions() };
            let e = a.step(&d.text, None, Some(&odd)).unwrap_err().to_string();
            assert!(e.contains("not 7 rows of 2 and 5"), "{engine:?}: {e}");
            let e = a.step(&d.text[..5], Some(&d.pairs()), None).unwrap_err().to_string();
            assert!(e.contains("sentence embedding has 5 values, the adapters take 6"), "{engine:?}: {e}");
            assert!(a.rewards(&d.frames[..7], &d.text).unwrap_err().to_string().contains("not rows of 5"));
            // Empty batches are no step.
            let none = a.step(&d.text, Some(&PairBatch { frames: &[], right_mass: &[], seg_len: 4 }), None).unwrap();
            assert_eq!(none.steps, 0);
            let after = a.params().unwrap();
            for (k, t) in &before {
                assert_eq!(t.flatten_all().unwrap().to_vec1::<f32>().unwrap(), after[k].flatten_all().unwrap().to_vec1::<f32>().unwrap(), "{k}");
            }
        }
        let e = Adapters::new(&AdapterParams::default(), AdapterShape { act_dim: 0, ..shape() }).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("adapter sizes must be positive"), "{e}");
    }

    #[test]
    fn a_checkpoint_restores_the_fused_optimizer_so_training_goes_on_as_if_unbroken() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let mut a = Adapters::new(&AdapterParams::default(), shape()).unwrap();
        let d = Data::new(&shape(), &mut rng);
        for _ in 0..5 {
            a.step(&d.text, Some(&d.pairs()), Some(&d.transitions())).unwrap();
        }
        let t = a.tensors().unwrap();
        assert!(t.contains_key("adam.adapt.g_i.m") && t.contains_key("adam.adapt.f.t"), "{:?}", t.keys().collect::<Vec<_>>());
        let mut b = Adapters::new(&AdapterParams::default(), shape()).unwrap();
        b.set_tensors(&t).unwrap();
        let mut fresh = Adapters::new(&AdapterParams::default(), shape()).unwrap();
        fresh.set_tensors(&a.params().unwrap()).unwrap();
        for x in [&mut a, &mut b, &mut fresh] {
            x.step(&d.text, Some(&d.pairs()), Some(&d.transitions())).unwrap();
        }
        let frames = random(&mut rng, 10 * 5);
        let (ra, rb, rf) = (a.rewards(&frames, &d.text).unwrap(), b.rewards(&frames, &d.text).unwrap(), fresh.rewards(&frames, &d.text).unwrap());
        assert_eq!(ra, rb);
        assert_ne!(ra, rf, "without its moments the step differs");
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
        let saved = candle_core::safetensors::load(dir.join(WEIGHTS_FILE), &Device::Cpu).unwrap();
        assert!(saved.keys().all(|k| k.starts_with("adapt.")), "only parameters are saved: {:?}", saved.keys().collect::<Vec<_>>());
        let (x, t) = ([0.1, 0.2, 0.3, 0.4, 0.5], [1.0, 0.0, 0.0, 0.5, 0.0, 0.0]);
        for engine in ENGINES {
            let mut b = Adapters::new(&on(engine), shape()).unwrap();
            b.load(&dir).unwrap();
            let (ra, rb) = (a.rewards(&x, &t).unwrap(), b.rewards(&x, &t).unwrap());
            assert!((ra[0] - rb[0]).abs() < 1e-6, "{engine:?}: {ra:?} vs {rb:?}");
        }
        let c = Adapters::from_dir(&dir).unwrap();
        assert_eq!(c.shape(), a.shape());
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
