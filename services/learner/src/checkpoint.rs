//! Learner checkpoints, so that a long run can be stopped and continued.
//!
//! A checkpoint directory holds `networks.safetensors` (actor, critics,
//! critic targets, temperature, each reward member and, for the fused
//! engine, every optimizer's moments and step count), the same weights per
//! network for inspection (`actor`, `critic`, `reward-{i}.safetensors`),
//! the replay buffer (with its frame embeddings) and the preference buffer
//! (safetensors of their columns) and `state.json` (step counters, the
//! feedback rounds' state with a round still outstanding, the oracle budget
//! seen, entropy statistics, ROVED's VLE pairs and filter statistics;
//! ROVED's adapters and, for the fused engine, their optimizer's moments are
//! in `networks.safetensors` too, and the final weights have
//! `adapters.safetensors` with its shape for transfer). candle's optimizer
//! does not expose its moments, so a run of engine `candle` restarts them
//! on resume, as after a critic reset.

use crate::entropy::RunningMeanStd;
use crate::feedback::FeedbackState;
use crate::learner::Learner;
use crate::replay::Columns;
use candle_core::{DType, Device, Tensor};
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("checkpoint {path}: {message}")]
    Bad { path: String, message: String },
    #[error("checkpoint: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("checkpoint {path}: {source}")]
    Io { path: String, source: std::io::Error },
}

/// A learner error met while writing the checkpoint in `path`.
fn from_learner(path: &Path) -> impl Fn(crate::LearnerError) -> CheckpointError + '_ {
    move |e| match e {
        crate::LearnerError::Compute(c) => CheckpointError::Candle(c),
        other => CheckpointError::Bad { path: path.display().to_string(), message: other.to_string() },
    }
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io { path: path.display().to_string(), source }
}

#[derive(Serialize, Deserialize)]
struct State {
    received: u64,
    processed: u64,
    reward_trained: bool,
    feedback: FeedbackState,
    sac_updates: u64,
    entropy: (f64, f64, f64),
    /// ROVED's records, filter statistics and counters.
    #[serde(default)]
    roved: crate::roved::RovedState,
    /// The learner epoch of each step (a checkpoint written before epochs
    /// has none: its steps are taken as this learner's own).
    #[serde(default)]
    epochs: crate::epochs::Epochs,
}

/// A new directory beside `dir` for the next checkpoint of that name.
fn fresh_dir(dir: &Path) -> PathBuf {
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "checkpoint".into());
    let nanos = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    dir.with_file_name(format!("{name}.{nanos}"))
}

/// Points the symbolic link `dir` at `fresh` (a sibling) by renaming a new
/// link over it, then removes what `dir` named before: a directory the
/// link pointed at, or a directory of the layout before links.
fn swap_in(fresh: &Path, dir: &Path) -> std::io::Result<()> {
    let before = std::fs::read_link(dir).ok().map(|target| dir.with_file_name(target));
    let legacy = dir.with_extension("legacy");
    if before.is_none() && dir.is_dir() {
        let _ = std::fs::remove_dir_all(&legacy);
        std::fs::rename(dir, &legacy)?;
    }
    let link = dir.with_extension("link");
    let _ = std::fs::remove_file(&link);
    std::os::unix::fs::symlink(fresh.file_name().unwrap_or_default(), &link)?;
    std::fs::rename(&link, dir)?;
    if let Some(old) = before.filter(|old| old.as_path() != fresh) {
        let _ = std::fs::remove_dir_all(old);
    }
    let _ = std::fs::remove_dir_all(&legacy);
    Ok(())
}

fn u64s(v: &[u64]) -> candle_core::Result<Tensor> {
    Tensor::from_vec(v.iter().map(|&x| x as i64).collect::<Vec<_>>(), v.len(), &Device::Cpu)
}

impl Learner {
    /// Writes a checkpoint and makes `dir` name it atomically: `dir` is a
    /// symbolic link to a directory written whole beside it, switched by a
    /// rename, so that at every moment `dir` is a complete checkpoint (the
    /// old one or the new one); the old one is removed after the switch.
    pub fn save_checkpoint(&self, dir: &Path) -> Result<(), CheckpointError> {
        let tmp = fresh_dir(dir);
        std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
        self.save_weights(&tmp).map_err(from_learner(&tmp))?;
        let nets = self.network_tensors().map_err(from_learner(&tmp))?;
        candle_core::safetensors::save(&nets, tmp.join("networks.safetensors"))?;
        let c = self.replay.columns();
        let (o, r) = (self.replay.obs_dim(), self.replay.row_dim());
        let n = c.rewards.len();
        let mut t: HashMap<String, Tensor> = HashMap::new();
        t.insert("obs".into(), Tensor::from_vec(c.obs, (n, o), &Device::Cpu)?);
        t.insert("next_obs".into(), Tensor::from_vec(c.next_obs, (n, o), &Device::Cpu)?);
        t.insert("actions".into(), Tensor::from_vec(c.actions, (n, r - o), &Device::Cpu)?);
        t.insert("rewards".into(), Tensor::from_vec(c.rewards, n, &Device::Cpu)?);
        t.insert("not_done".into(), Tensor::from_vec(c.not_done, n, &Device::Cpu)?);
        t.insert("actor".into(), Tensor::from_vec(c.actor, n, &Device::Cpu)?);
        t.insert("episode".into(), u64s(&c.episode)?);
        t.insert("seq".into(), u64s(&c.seq)?);
        if c.emb_dim > 0 {
            // Frame embeddings F_I(o_t), and which transitions have one.
            t.insert("embeddings".into(), Tensor::from_vec(c.embeddings, (n, c.emb_dim), &Device::Cpu)?);
            t.insert("embedded".into(), Tensor::from_vec(c.embedded, n, &Device::Cpu)?);
        }
        let p = self.prefs.len();
        t.insert("pref_data".into(), Tensor::from_vec(self.prefs.data.clone(), self.prefs.data.len(), &Device::Cpu)?);
        t.insert("pref_right_mass".into(), Tensor::from_vec(self.prefs.right_mass.clone(), p, &Device::Cpu)?);
        t.insert("pref_active".into(), Tensor::from_vec(self.prefs.active.iter().map(|&a| u8::from(a)).collect::<Vec<u8>>(), p, &Device::Cpu)?);
        candle_core::safetensors::save(&t, tmp.join("buffers.safetensors"))?;
        let state = State {
            received: self.received,
            processed: self.processed,
            reward_trained: self.reward_trained,
            feedback: self.feedback.state(),
            sac_updates: self.sac.updates(),
            entropy: (self.entropy_stats.mean, self.entropy_stats.var, self.entropy_stats.count),
            roved: self.roved.state.clone(),
            epochs: self.epochs.clone(),
        };
        let state_file = tmp.join("state.json");
        std::fs::write(&state_file, serde_json::to_string_pretty(&state).expect("state serialises")).map_err(io(&state_file))?;
        swap_in(&tmp, dir).map_err(io(dir))
    }

    /// Restores a checkpoint written by [`Learner::save_checkpoint`] into a
    /// learner made with the same config.
    pub fn load_checkpoint(&mut self, dir: &Path) -> Result<(), CheckpointError> {
        let bad = |message: String| CheckpointError::Bad { path: dir.display().to_string(), message };
        let text = std::fs::read_to_string(dir.join("state.json"))
            .map_err(|e| bad(format!("no state.json ({e}); resume needs a checkpoint written by a learner of this run")))?;
        let s: State = serde_json::from_str(&text).map_err(|e| bad(format!("state.json: {e}")))?;
        let nets = candle_core::safetensors::load(dir.join("networks.safetensors"), &Device::Cpu).map_err(|e| bad(format!("networks.safetensors: {e}")))?;
        let sized = |e: candle_core::Error| bad(format!("networks.safetensors: {e} (was it written with the same network sizes?)"));
        self.sac.set_tensors(&nets).map_err(sized)?;
        self.reward.set_tensors(&nets).map_err(sized)?;
        if let Some(a) = self.roved.adapters_mut() {
            a.set_tensors(&nets).map_err(sized)?;
        }
        let t = candle_core::safetensors::load(dir.join("buffers.safetensors"), &Device::Cpu).map_err(|e| bad(format!("buffers.safetensors: {e}")))?;
        let get = |k: &str| t.get(k).ok_or_else(|| bad(format!("buffers.safetensors lacks {k}")));
        let f32s = |k: &str| -> Result<Vec<f32>, CheckpointError> { Ok(get(k)?.flatten_all()?.to_vec1::<f32>()?) };
        let i64s =
            |k: &str| -> Result<Vec<u64>, CheckpointError> { Ok(get(k)?.to_dtype(DType::I64)?.to_vec1::<i64>()?.into_iter().map(|x| x as u64).collect()) };
        let columns = Columns {
            obs: f32s("obs")?,
            next_obs: f32s("next_obs")?,
            actions: f32s("actions")?,
            rewards: f32s("rewards")?,
            not_done: f32s("not_done")?,
            actor: get("actor")?.to_vec1::<u32>()?,
            episode: i64s("episode")?,
            seq: i64s("seq")?,
            ..Default::default()
        };
        let mut columns = columns;
        if let (Some(e), Some(m)) = (t.get("embeddings"), t.get("embedded")) {
            columns.emb_dim = e.dim(1)?;
            columns.embeddings = e.flatten_all()?.to_vec1::<f32>()?;
            columns.embedded = m.to_vec1::<u8>()?;
        }
        self.replay.extend(&columns);
        self.prefs.data = f32s("pref_data")?;
        self.prefs.right_mass = f32s("pref_right_mass")?;
        self.prefs.active = match t.get("pref_active") {
            Some(a) => a.to_vec1::<u8>()?.into_iter().map(|x| x == 1).collect(),
            None => vec![true; self.prefs.right_mass.len()],
        };
        if self.prefs.active.len() != self.prefs.right_mass.len() || s.roved.vle_pairs.iter().any(|v| v.pref >= self.prefs.right_mass.len()) {
            return Err(bad("buffers.safetensors: the preference buffer's columns disagree in length".into()));
        }
        self.roved.state = s.roved;
        self.epochs = s.epochs;
        self.received = s.received;
        self.processed = s.processed;
        self.reward_trained = s.reward_trained;
        self.feedback.restore(s.feedback, &self.replay);
        self.sac.set_updates(s.sac_updates);
        self.entropy_stats = RunningMeanStd { mean: s.entropy.0, var: s.entropy.1, count: s.entropy.2 };
        self.rng = rand_chacha::ChaCha8Rng::seed_from_u64(self.rng_seed() ^ s.processed);
        Ok(())
    }

    /// The episode id the actor should continue with.
    pub fn next_episode(&self) -> u64 {
        self.replay.next_episode()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_checkpoint(dir: &Path, step: &str) {
        let fresh = fresh_dir(dir);
        std::fs::create_dir_all(&fresh).unwrap();
        std::fs::write(fresh.join("state.json"), step).unwrap();
        swap_in(&fresh, dir).unwrap();
    }

    #[test]
    fn latest_always_names_a_whole_checkpoint_and_old_ones_are_removed() {
        let root = std::env::temp_dir().join(format!("roved-swap-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let latest = root.join("latest");
        // A checkpoint of the layout before links: a plain directory.
        std::fs::create_dir_all(&latest).unwrap();
        std::fs::write(latest.join("state.json"), "old layout").unwrap();
        write_checkpoint(&latest, "1000");
        assert_eq!(std::fs::read_to_string(latest.join("state.json")).unwrap(), "1000");
        write_checkpoint(&latest, "2000");
        assert_eq!(std::fs::read_to_string(latest.join("state.json")).unwrap(), "2000");
        // Only the link and the one directory it names are left.
        let mut names: Vec<String> = std::fs::read_dir(&root).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        names.sort();
        assert_eq!(names.len(), 2, "{names:?}");
        assert_eq!(names[0], "latest");
        assert_eq!(std::fs::read_link(&latest).unwrap().to_string_lossy(), names[1]);
        std::fs::remove_dir_all(&root).unwrap();
    }
}
