//! ROVED's part of the learner (paper Sec. IV): the VLE's labels of
//! segment pairs (Eq. 3-5), the evidence the router's filter decides on
//! (Eq. 7-9), the re-filtering of every VLE label in the preference buffer
//! before each reward update, and the adapters' training (Sec. IV-B).
//!
//! Choices where the paper is silent (those of the adapters are the
//! `[adapt]` config fields):
//! - The filter (RIME) is evaluated on every VLE-labelled pair in the
//!   buffer before the reward update, with the thresholds of that round
//!   (the round's new pairs as the router decided), and again every
//!   `filter.refilter_every` steps of the update against the model as it
//!   is then (RIME re-filters before every pass over its buffer): a pair
//!   uncertain at one filtering is left out of training until the next.
//!   Only the round's new pairs are candidates for the oracle.
//!   Oracle-labelled pairs are never filtered.
//! - t of beta_t counts the reward model's gradient steps.
//! - After each adapter update the VLE labels in the buffer are recomputed
//!   with the new adapters (`adapt.relabel_buffer`), where the replay
//!   buffer still holds their frames.

use crate::replay::ReplayBuffer;
use crate::reward_model::{PreferenceBuffer, RewardEnsemble, RewardTrainStats};
use crate::LearnerError;
use rand::Rng;
use roved_pref::filter::{self, Bounds, FilterParams, LossStats, Verdict};
use roved_proto::{FilterEvidence, PairEvidence, SegmentPair, SegmentRef, Thresholds};
use roved_runtime::config::{AdaptConfig, Engine, FilterConfig, Method};
use roved_vle::adapters::{AdaptStats, AdapterEngine, AdapterParams, AdapterShape, Adapters, PairBatch, TransitionBatch};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

type Result<T> = std::result::Result<T, LearnerError>;

/// A VLE-labelled pair in the preference buffer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VlePair {
    /// Its index in the preference buffer.
    pub pref: usize,
    pub left: SegmentRef,
    pub right: SegmentRef,
    /// The VLE's label y(1) (Eq. 4), as last computed.
    pub label: f32,
}

/// An oracle-labelled pair, kept for the adapters' preference loss.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OraclePair {
    pub left: SegmentRef,
    pub right: SegmentRef,
    pub right_mass: f32,
}

/// Counters for the heartbeat and `metrics.csv`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct RovedCounts {
    /// New pairs by the router's decision, over the run.
    pub trusted: u64,
    pub flipped: u64,
    pub oracle: u64,
    pub uncertain: u64,
    /// Labels whose source contradicts the learner's own evidence.
    pub rejected_labels: u64,
    /// The last re-filtering of the whole buffer.
    pub buffer_trusted: u64,
    pub buffer_flipped: u64,
    pub buffer_uncertain: u64,
    pub last_adapt: AdaptStats,
}

/// What a checkpoint keeps.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RovedState {
    pub vle_pairs: Vec<VlePair>,
    pub oracle_pairs: Vec<OraclePair>,
    pub stats: LossStats,
    pub reward_steps: u64,
    pub counts: RovedCounts,
}

pub struct Roved {
    method: Method,
    params: FilterParams,
    adapt: AdaptConfig,
    /// F_L(l), once a labeller has embedded the task sentence.
    text: Option<Vec<f32>>,
    adapters: Option<Adapters>,
    /// Which code trains the adapters (`compute.engine`).
    engine: AdapterEngine,
    pub(crate) state: RovedState,
}

/// The largest embedding a backbone may have (CLIP RN50's is 1,024).
pub const MAX_EMBED_DIM: usize = 8192;

/// A pair's VLE returns (R_0, R_1) and its VLE label y(1).
pub type VleLabel = ([f32; 2], f32);

/// The adapters' engine for the learner's `compute.engine`.
pub fn adapter_engine(engine: Engine) -> AdapterEngine {
    match engine {
        Engine::Fused => AdapterEngine::Fused,
        Engine::Candle => AdapterEngine::Candle,
    }
}

fn thresholds(b: &Bounds) -> Thresholds {
    Thresholds { tau_lower: b.tau_lower, tau_upper: b.tau_upper, rho: b.rho, beta: b.beta, var: b.var }
}

fn bounds(t: &Thresholds) -> Bounds {
    Bounds { tau_lower: t.tau_lower, tau_upper: t.tau_upper, rho: t.rho, beta: t.beta, var: t.var }
}

impl Roved {
    pub fn new(method: Method, filter: &FilterConfig, adapt: &AdaptConfig, engine: AdapterEngine) -> Self {
        Roved { method, params: filter.params(), adapt: adapt.clone(), text: None, adapters: None, engine, state: RovedState::default() }
    }

    /// Takes F_L(l) (`dim` values, the backbone's embedding size): makes the
    /// adapters when the method trains them, started from
    /// `adapt.init_from`'s final checkpoint when set.
    pub fn set_instruction(&mut self, text: Vec<f32>, backbone: &str, act_dim: usize) -> Result<()> {
        if text.is_empty() || text.len() > MAX_EMBED_DIM || text.iter().any(|x| !x.is_finite()) {
            return Err(LearnerError::Instruction(format!(
                "the task sentence's embedding has {} values (1 to {MAX_EMBED_DIM} finite ones expected)",
                text.len()
            )));
        }
        if self.method.trains_adapters() {
            let shape = AdapterShape {
                backbone: backbone.to_string(),
                text_dim: text.len(),
                image_dim: text.len(),
                act_dim,
                hidden: self.adapt.hidden,
                out: if self.adapt.residual { text.len() } else { self.adapt.out },
                invdyn_hidden: self.adapt.invdyn_hidden,
                residual: self.adapt.residual,
            };
            let params = AdapterParams { lr: self.adapt.lr, invdyn_weight: self.adapt.invdyn_weight, temperature: self.adapt.temperature, engine: self.engine };
            let mut a = Adapters::new(&params, shape)?;
            if !self.adapt.init_from.is_empty() {
                let dir = Path::new(&self.adapt.init_from).join("checkpoints").join("final");
                a.load(&dir).map_err(|e| LearnerError::Instruction(format!("adapt.init_from = {:?}: {e}", self.adapt.init_from)))?;
                tracing::info!(from = %dir.display(), "adapters start from another run's");
            }
            self.adapters = Some(a);
        }
        self.text = Some(text);
        Ok(())
    }

    pub fn text(&self) -> Option<&[f32]> {
        self.text.as_deref()
    }

    pub fn adapters(&self) -> Option<&Adapters> {
        self.adapters.as_ref()
    }

    /// The `[adapt]` settings the adapters are trained with.
    pub fn adapt(&self) -> &AdaptConfig {
        &self.adapt
    }

    /// The adapters, taken out (for the learner benchmark's adapter step).
    pub(crate) fn take_adapters(&mut self) -> Option<Adapters> {
        self.adapters.take()
    }

    pub(crate) fn adapters_mut(&mut self) -> Option<&mut Adapters> {
        self.adapters.as_mut()
    }

    /// Fresh adapters made with `adapt` (from its `init_from` when set),
    /// which from then on is this run's `[adapt]` config; the oracle pairs,
    /// the VLE pairs and the filter's state stay. With `without_ties` the
    /// oracle's "equal" answers (y = 0.5) leave the adapters' training set.
    /// Returns the oracle pairs left for the preference loss.
    pub(crate) fn restart_adapters(&mut self, adapt: &AdaptConfig, act_dim: usize, without_ties: bool) -> Result<usize> {
        let (Some(text), Some(backbone)) = (self.text.clone(), self.adapters.as_ref().map(|a| a.shape().backbone.clone())) else {
            return Err(LearnerError::Instruction(format!("run.method = {:?} has no adapters to restart", self.method)));
        };
        self.adapt = adapt.clone();
        self.set_instruction(text, &backbone, act_dim)?;
        if without_ties {
            self.state.oracle_pairs.retain(|o| o.right_mass != 0.5);
        }
        Ok(self.state.oracle_pairs.len())
    }

    /// The VLE reward of each frame embedding (`n x dim`): Eq. 5 with the
    /// adapters, Eq. 3 without; `None` before the sentence is embedded or
    /// when the sizes disagree.
    pub fn frame_rewards(&self, frames: &[f32]) -> Result<Option<Vec<f32>>> {
        let Some(text) = &self.text else { return Ok(None) };
        match &self.adapters {
            Some(a) if frames.len().is_multiple_of(a.shape().image_dim) => Ok(Some(a.rewards(frames, text)?)),
            Some(_) => Ok(None),
            None => Ok(roved_pref::vle::rewards(frames, text)),
        }
    }

    /// Each pair's VLE returns (R_0, R_1) and label y(1) (Eq. 4), if both
    /// segments' frames are embedded; one pass of the adapters over all
    /// their frames.
    pub fn labels(&self, replay: &ReplayBuffer, pairs: &[(SegmentRef, SegmentRef)]) -> Result<Vec<Option<VleLabel>>> {
        let mut frames = Vec::new();
        // Per pair: the frame counts of its two segments, if embedded.
        let mut spans = Vec::with_capacity(pairs.len());
        for (l, r) in pairs {
            match (replay.segment_embeddings(l), replay.segment_embeddings(r)) {
                (Some(a), Some(b)) => {
                    spans.push(Some((l.len as usize, r.len as usize)));
                    frames.extend_from_slice(&a);
                    frames.extend_from_slice(&b);
                }
                _ => spans.push(None),
            }
        }
        let Some(rewards) = self.frame_rewards(&frames)? else { return Ok(vec![None; pairs.len()]) };
        let mut at = 0;
        Ok(spans
            .into_iter()
            .map(|span| {
                let (nl, nr) = span?;
                let (rl, rr) = (&rewards[at..at + nl], &rewards[at + nl..at + nl + nr]);
                at += nl + nr;
                Some(([rl.iter().sum(), rr.iter().sum()], roved_pref::vle::label(rl, rr)))
            })
            .collect())
    }

    /// The thresholds now (Eq. 7-9 with t = reward gradient steps so far).
    pub fn bounds(&self) -> Bounds {
        self.state.stats.bounds(&self.params, self.state.reward_steps as f32)
    }

    /// The evidence on a round's new pairs: VLE returns and label, the
    /// ensemble-mean P_theta and the loss; pairs whose frames are not all
    /// embedded are left out (and so go unlabelled). Also returns the time
    /// the VLE's labels took (Eq. 4-5, without P_theta).
    pub fn evidence(
        &self,
        round: u64,
        pairs: &[(SegmentPair, &[f32], &[f32])],
        replay: &ReplayBuffer,
        reward: &RewardEnsemble,
    ) -> Result<(FilterEvidence, std::time::Duration)> {
        let refs: Vec<(SegmentRef, SegmentRef)> = pairs.iter().map(|(p, _, _)| (p.left, p.right)).collect();
        let t = std::time::Instant::now();
        let labels = self.labels(replay, &refs)?;
        let label_time = t.elapsed();
        let mut kept = Vec::new();
        for ((p, l, r), x) in pairs.iter().zip(labels) {
            if let Some(x) = x {
                kept.push((p.pair_id, x, (*l, *r)));
            }
        }
        let rows: Vec<(&[f32], &[f32])> = kept.iter().map(|k| k.2).collect();
        let p_right = mean_probs(reward, &rows)?;
        let pairs = kept
            .iter()
            .zip(p_right)
            .map(|((pair_id, (returns, label), _), p)| PairEvidence {
                pair_id: *pair_id,
                vle_returns: *returns,
                vle_label: *label,
                p_right: p,
                loss: filter::loss(*label, p),
            })
            .collect();
        Ok((FilterEvidence { round, thresholds: thresholds(&self.bounds()), pairs }, label_time))
    }

    /// Re-filters every VLE pair of `prefs` with `t` (the round's
    /// thresholds) against the reward model as it is: trusted pairs train
    /// with the VLE label, flipped ones with 1 - y, uncertain ones not at
    /// all. Then updates the running statistics with the losses below
    /// tau_lower (RIME). The round's new pairs (`known`: preference-buffer
    /// index to loss) keep the loss of their evidence, so that they are
    /// trained exactly as the router decided.
    pub fn refilter(&mut self, prefs: &mut PreferenceBuffer, reward: &RewardEnsemble, t: &Thresholds, known: &HashMap<usize, f32>) -> Result<()> {
        let b = bounds(t);
        let old: Vec<&VlePair> = self.state.vle_pairs.iter().filter(|v| !known.contains_key(&v.pref)).collect();
        let rows: Vec<(&[f32], &[f32])> = old.iter().map(|v| prefs.pair_rows(v.pref)).collect();
        let mut probs = mean_probs(reward, &rows)?.into_iter();
        let (mut trusted_losses, mut counts) = (Vec::new(), [0u64; 3]);
        let mut updates = Vec::with_capacity(self.state.vle_pairs.len());
        for v in &self.state.vle_pairs {
            let l = match known.get(&v.pref) {
                Some(&l) => l,
                None => filter::loss(v.label, probs.next().unwrap_or(0.5)),
            };
            if l < b.tau_lower {
                trusted_losses.push(l);
            }
            let verdict = b.verdict(l);
            counts[verdict as usize] += 1;
            updates.push(match verdict {
                Verdict::Trusted => (v.pref, v.label, true),
                Verdict::Flipped => (v.pref, 1.0 - v.label, true),
                Verdict::Uncertain => (v.pref, v.label, false),
            });
        }
        for (i, y, active) in updates {
            prefs.set(i, y, active);
        }
        self.state.stats.update(&self.params, &trusted_losses);
        (self.state.counts.buffer_trusted, self.state.counts.buffer_flipped, self.state.counts.buffer_uncertain) = (counts[0], counts[1], counts[2]);
        Ok(())
    }

    /// A reward update (Eq. 2) of `steps` steps on `prefs`. Every `every`
    /// steps (0: never) every VLE pair is filtered again (Eq. 7-9) against
    /// the model as it is then, with the thresholds of the filter's
    /// statistics then, as RIME re-filters before each pass over its
    /// buffer: a label the model does not come to fit leaves training, one
    /// it contradicts with certainty is flipped. The first part trains with
    /// the buffer as the round's filtering left it.
    pub fn train_reward(
        &mut self,
        prefs: &mut PreferenceBuffer,
        reward: &mut RewardEnsemble,
        steps: usize,
        every: usize,
        rng: &mut impl Rng,
    ) -> Result<RewardTrainStats> {
        let every = if every == 0 { steps.max(1) } else { every };
        let (mut done, mut stats) = (0, None::<RewardTrainStats>);
        while done < steps {
            if done > 0 {
                let t = thresholds(&self.bounds());
                self.refilter(prefs, reward, &t, &HashMap::new())?;
            }
            let n = every.min(steps - done);
            let part = reward.train(prefs, n, rng)?;
            self.reward_trained(n);
            stats = Some(match stats {
                Some(first) => RewardTrainStats { first_loss: first.first_loss, ..part },
                None => part,
            });
            done += n;
        }
        Ok(stats.unwrap_or_default())
    }

    /// Records `steps` reward-model gradient steps (the t of beta_t).
    pub fn reward_trained(&mut self, steps: usize) {
        self.state.reward_steps += steps as u64;
    }

    pub fn add_vle_pair(&mut self, v: VlePair) {
        self.state.vle_pairs.push(v);
    }

    pub fn add_oracle_pair(&mut self, o: OraclePair) {
        self.state.oracle_pairs.push(o);
    }

    /// `adapt.steps_per_round` adapter steps: the Bradley-Terry loss on
    /// oracle pairs whose frames are still stored, plus (with inverse
    /// dynamics) Eq. 6 on replay steps. Then, with `adapt.relabel_buffer`,
    /// the VLE labels in the buffer are recomputed. Nothing without
    /// adapters.
    pub fn train_adapters(&mut self, replay: &ReplayBuffer, rng: &mut impl Rng) -> Result<Option<AdaptStats>> {
        let (Some(text), Some(a)) = (self.text.clone(), self.adapters.as_mut()) else { return Ok(None) };
        let seg_len = self.state.oracle_pairs.first().map_or(0, |p| p.left.len as usize);
        let (mut frames, mut masses) = (Vec::new(), Vec::new());
        for o in &self.state.oracle_pairs {
            if o.left.len as usize != seg_len || o.right.len as usize != seg_len {
                continue;
            }
            if let (Some(l), Some(r)) = (replay.segment_embeddings(&o.left), replay.segment_embeddings(&o.right)) {
                frames.push([l, r].concat());
                masses.push(o.right_mass);
            }
        }
        let mut stats = AdaptStats { steps: a.steps(), ..AdaptStats::default() };
        for _ in 0..self.adapt.steps_per_round {
            let (mut f, mut y) = (Vec::new(), Vec::new());
            if !masses.is_empty() {
                for _ in 0..self.adapt.pair_batch.min(masses.len()) {
                    let i = rng.gen_range(0..masses.len());
                    f.extend_from_slice(&frames[i]);
                    y.push(masses[i]);
                }
            }
            let pairs = PairBatch { frames: &f, right_mass: &y, seg_len };
            let inv = self.method.inverse_dynamics().then(|| replay.sample_frame_steps(rng, self.adapt.invdyn_batch));
            let trans = inv.as_ref().map(|(now, next, actions)| TransitionBatch { now, next, actions });
            stats = a.step(&text, Some(&pairs), trans.as_ref())?;
        }
        self.state.counts.last_adapt = stats;
        if self.adapt.relabel_buffer {
            self.relabel_vle_pairs(replay)?;
        }
        Ok(Some(stats))
    }

    /// Recomputes the VLE label of every buffered VLE pair whose frames
    /// are still stored.
    fn relabel_vle_pairs(&mut self, replay: &ReplayBuffer) -> Result<()> {
        let mut labels = Vec::with_capacity(self.state.vle_pairs.len());
        for chunk in self.state.vle_pairs.chunks(256) {
            let refs: Vec<(SegmentRef, SegmentRef)> = chunk.iter().map(|v| (v.left, v.right)).collect();
            labels.extend(self.labels(replay, &refs)?);
        }
        for (v, l) in self.state.vle_pairs.iter_mut().zip(labels) {
            if let Some((_, l)) = l {
                v.label = l;
            }
        }
        Ok(())
    }

    pub fn counts(&self) -> &RovedCounts {
        &self.state.counts
    }

    pub(crate) fn counts_mut(&mut self) -> &mut RovedCounts {
        &mut self.state.counts
    }

    pub fn figures(&self) -> Vec<(String, f64)> {
        let c = &self.state.counts;
        let b = self.bounds();
        vec![
            ("vle_trusted".into(), c.trusted as f64),
            ("vle_flipped".into(), c.flipped as f64),
            ("vle_uncertain".into(), c.uncertain as f64),
            ("vle_oracle".into(), c.oracle as f64),
            ("vle_labels_rejected".into(), c.rejected_labels as f64),
            ("buffer_trusted".into(), c.buffer_trusted as f64),
            ("buffer_flipped".into(), c.buffer_flipped as f64),
            ("buffer_uncertain".into(), c.buffer_uncertain as f64),
            ("tau_lower".into(), b.tau_lower as f64),
            ("filter_rho".into(), b.rho as f64),
            ("adapt_pref_loss".into(), c.last_adapt.pref_loss as f64),
            ("adapt_invdyn_loss".into(), c.last_adapt.invdyn_loss as f64),
            ("adapt_steps".into(), c.last_adapt.steps as f64),
        ]
    }
}

/// The ensemble-mean P_theta[sigma_1 > sigma_0] of each pair, in chunks.
fn mean_probs(reward: &RewardEnsemble, rows: &[(&[f32], &[f32])]) -> Result<Vec<f32>> {
    let mut out = Vec::with_capacity(rows.len());
    for chunk in rows.chunks(256) {
        let per = reward.pair_probs(chunk)?;
        let m = per.len() as f32;
        out.extend((0..chunk.len()).map(|i| per.iter().map(|p| p[i]).sum::<f32>() / m));
    }
    Ok(out)
}
