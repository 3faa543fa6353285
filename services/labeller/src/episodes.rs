//! Collected episodes on disk, one task per pair of files: `<task>.safetensors`
//! (the frames, `n x side x side x 3` u8) and `<task>.json` (per episode:
//! behaviour, frame step indices, ground-truth rewards, first success).
//! A task already collected is not collected again (resumable).

use crate::rollouts::{Behaviour, Episode};
use candle_core::{Device, Tensor};
use roved_vle::preprocess::Rgb8;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Serialize, Deserialize)]
struct Meta {
    behaviour: String,
    t: Vec<u32>,
    gt_rewards: Vec<f32>,
    success_at: Option<u32>,
}

fn behaviour(name: &str) -> anyhow::Result<Behaviour> {
    Ok(match name {
        "expert" => Behaviour::Expert,
        "random" => Behaviour::Random,
        n => Behaviour::Noisy(n.strip_prefix("noisy").and_then(|s| s.parse().ok()).ok_or_else(|| anyhow::anyhow!("unknown behaviour {n:?}"))?),
    })
}

pub fn paths(dir: &Path, task: &str) -> (PathBuf, PathBuf) {
    (dir.join(format!("{task}.safetensors")), dir.join(format!("{task}.json")))
}

pub fn save(dir: &Path, task: &str, episodes: &[Episode]) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir)?;
    let side = episodes.iter().flat_map(|e| e.frames.first()).map(|f| f.width).next().unwrap_or(0);
    let bytes: Vec<u8> = episodes.iter().flat_map(|e| e.frames.iter().flat_map(|f| f.data.iter().copied())).collect();
    let n = bytes.len() / (side * side * 3).max(1);
    let (frames, meta) = paths(dir, task);
    let t = Tensor::from_vec(bytes, (n, side, side, 3), &Device::Cpu)?;
    // Written under temporary names, renamed last: a killed collection
    // leaves no half task behind.
    let tmp = frames.with_extension("tmp");
    candle_core::safetensors::save(&[("frames", t)].into_iter().collect::<std::collections::HashMap<_, _>>(), &tmp)?;
    let m: Vec<Meta> =
        episodes.iter().map(|e| Meta { behaviour: e.behaviour.name(), t: e.t.clone(), gt_rewards: e.gt_rewards.clone(), success_at: e.success_at }).collect();
    std::fs::write(meta.with_extension("jtmp"), serde_json::to_string(&m)?)?;
    std::fs::rename(tmp, &frames)?;
    std::fs::rename(meta.with_extension("jtmp"), &meta)?;
    Ok(())
}

pub fn exists(dir: &Path, task: &str) -> bool {
    let (f, m) = paths(dir, task);
    f.is_file() && m.is_file()
}

pub fn load(dir: &Path, task: &str) -> anyhow::Result<Vec<Episode>> {
    let (frames, meta) = paths(dir, task);
    let m: Vec<Meta> = serde_json::from_str(&std::fs::read_to_string(&meta)?)?;
    let t = candle_core::safetensors::load(&frames, &Device::Cpu)?;
    let f = t.get("frames").ok_or_else(|| anyhow::anyhow!("{} lacks `frames`", frames.display()))?;
    let (n, side) = (f.dim(0)?, f.dim(1)?);
    let bytes = f.flatten_all()?.to_vec1::<u8>()?;
    let per = side * side * 3;
    let mut k = 0;
    let mut out = Vec::new();
    for e in m {
        let frames_of: Vec<Rgb8> = (0..e.t.len()).map(|i| Rgb8 { width: side, height: side, data: bytes[(k + i) * per..(k + i + 1) * per].to_vec() }).collect();
        k += e.t.len();
        out.push(Episode {
            task: task.to_string(),
            behaviour: behaviour(&e.behaviour)?,
            t: e.t,
            frames: frames_of,
            gt_rewards: e.gt_rewards,
            success_at: e.success_at,
        });
    }
    anyhow::ensure!(k == n, "{}: {n} frames, the episodes list {k}", frames.display());
    Ok(out)
}
