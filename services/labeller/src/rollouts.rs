//! Rollouts with frames, for VLE pretraining and the VLE report:
//! Meta-World's scripted expert (`metaworld.policies`), the expert with
//! Gaussian action noise, and uniform random actions.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use roved_sim::{Env, EnvError, MetaWorld};
use roved_vle::preprocess::Rgb8;

/// Who acts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Behaviour {
    Expert,
    /// The expert's action plus N(0, sigma^2) per dimension, clipped.
    Noisy(f32),
    Random,
}

impl Behaviour {
    pub fn name(self) -> String {
        match self {
            Behaviour::Expert => "expert".into(),
            Behaviour::Noisy(s) => format!("noisy{s}"),
            Behaviour::Random => "random".into(),
        }
    }
}

/// One episode: a frame every `every` steps (step indices in `t`), the
/// ground-truth reward of every step, and the first step with success.
#[derive(Debug, Clone)]
pub struct Episode {
    pub task: String,
    pub behaviour: Behaviour,
    pub t: Vec<u32>,
    pub frames: Vec<Rgb8>,
    /// `gt_rewards[s]`: Meta-World's dense reward of step `s` (all steps).
    pub gt_rewards: Vec<f32>,
    pub success_at: Option<u32>,
}

/// Runs `episodes` episodes of `behaviour` on `env` (made with a camera),
/// `steps` steps each, keeping the frame of every `every`-th observation.
pub fn rollouts(env: &mut MetaWorld, task: &str, behaviour: Behaviour, episodes: usize, steps: u32, every: u32, seed: u64) -> Result<Vec<Episode>, EnvError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(episodes);
    for _ in 0..episodes {
        let mut obs = env.reset()?;
        let (mut t, mut frames, mut gt_rewards, mut success_at) = (vec![], vec![], vec![], None);
        for s in 0..steps {
            if s % every == 0 {
                let data = env.frame()?;
                let side = ((data.len() / 3) as f64).sqrt() as usize;
                frames.push(Rgb8 { width: side, height: side, data });
                t.push(s);
            }
            let action: Vec<f32> = match behaviour {
                Behaviour::Expert => env.expert_action(&obs)?,
                Behaviour::Noisy(sigma) => {
                    let n = Normal::new(0.0, sigma).expect("sigma is finite and positive");
                    env.expert_action(&obs)?.into_iter().map(|a| (a + n.sample(&mut rng)).clamp(-1.0, 1.0)).collect()
                }
                Behaviour::Random => (0..env.action_dim()).map(|_| rng.gen_range(-1.0f32..=1.0)).collect(),
            };
            let step = env.step(&action)?;
            gt_rewards.push(step.reward);
            if step.success && success_at.is_none() {
                success_at = Some(s);
            }
            obs = step.obs;
            if step.truncated || step.terminated {
                break;
            }
        }
        out.push(Episode { task: task.to_string(), behaviour, t, frames, gt_rewards, success_at });
    }
    Ok(out)
}
