//! Ground-truth rewards the gateway saw on the transition stream, by actor
//! and step, and the recent episode returns (the teacher's margin).
//!
//! With a directory, rewards are also written to `gt-rewards-<actor>.f32`
//! (little-endian f32 at offset 4 * seq) and read back on start, so a
//! restarted gateway (or a resumed run) can still label old segments.

use roved_proto::{SegmentRef, TransitionBatch};
use std::collections::{HashMap, VecDeque};
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

#[derive(Default)]
struct ActorLog {
    /// Reward of step `seq`; NaN where the step never arrived.
    rewards: Vec<f32>,
    episode_return: f64,
    file: Option<File>,
}

#[derive(Default)]
pub struct GtStore {
    actors: HashMap<u32, ActorLog>,
    /// Returns of the last 10 finished episodes (B-Pref's window).
    recent_returns: VecDeque<f64>,
    dir: Option<PathBuf>,
}

impl GtStore {
    /// A store persisted in `dir` (created if needed), with what it holds.
    pub fn open(dir: &Path) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let mut store = GtStore { dir: Some(dir.to_path_buf()), ..Default::default() };
        for entry in std::fs::read_dir(dir)? {
            let path = entry?.path();
            let Some(actor) = path
                .file_name()
                .and_then(|n| n.to_str())
                .and_then(|n| n.strip_prefix("gt-rewards-"))
                .and_then(|n| n.strip_suffix(".f32"))
                .and_then(|n| n.parse::<u32>().ok())
            else {
                continue;
            };
            let bytes = std::fs::read(&path)?;
            let rewards = roved_proto::le::decode(&bytes);
            let file = std::fs::OpenOptions::new().write(true).open(&path)?;
            store.actors.insert(actor, ActorLog { rewards, episode_return: 0.0, file: Some(file) });
        }
        Ok(store)
    }

    fn log(&mut self, actor: u32) -> &mut ActorLog {
        let dir = self.dir.clone();
        self.actors.entry(actor).or_insert_with(|| ActorLog {
            file: dir.and_then(|d| std::fs::OpenOptions::new().create(true).write(true).truncate(false).open(d.join(format!("gt-rewards-{actor}.f32"))).ok()),
            ..Default::default()
        })
    }

    pub fn observe(&mut self, batch: &TransitionBatch) {
        let mut finished = Vec::new();
        let log = self.log(batch.actor);
        for t in &batch.transitions {
            let i = t.seq as usize;
            if log.rewards.len() <= i {
                log.rewards.resize(i + 1, f32::NAN);
            }
            log.rewards[i] = t.gt_reward;
            if let Some(f) = &log.file {
                if let Err(e) = f.write_at(&t.gt_reward.to_le_bytes(), 4 * t.seq) {
                    tracing::warn!(error = %e, "cannot persist a ground-truth reward");
                }
            }
            log.episode_return += t.gt_reward as f64;
            if t.truncated || t.terminated {
                finished.push(log.episode_return);
                log.episode_return = 0.0;
            }
        }
        for r in finished {
            self.recent_returns.push_back(r);
            if self.recent_returns.len() > 10 {
                self.recent_returns.pop_front();
            }
        }
    }

    /// The per-step rewards of a segment, if every step is known.
    pub fn segment(&self, s: &SegmentRef) -> Option<Vec<f32>> {
        let log = self.actors.get(&s.actor)?;
        let a = usize::try_from(s.start_seq).ok()?;
        let b = a.checked_add(s.len as usize)?;
        let r = log.rewards.get(a..b)?;
        (!r.iter().any(|x| x.is_nan())).then(|| r.to_vec())
    }

    /// Mean of the recent episode returns (0 before any episode ended).
    pub fn mean_episode_return(&self) -> f64 {
        if self.recent_returns.is_empty() {
            0.0
        } else {
            self.recent_returns.iter().sum::<f64>() / self.recent_returns.len() as f64
        }
    }
}
