//! The B-Pref scripted teacher (Lee et al., 2021, "B-Pref"): preferences
//! from ground-truth segment returns, with the six irrationality presets.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use roved_proto::Preference;
use roved_runtime::config::TeacherConfig;

/// `beta <= 0` is rational (the larger return wins); `beta > 0` samples
/// Bradley-Terry with that temperature. `gamma` weights step t of H by
/// `gamma^(H-1-t)` (myopia). `eps_mistake` flips labels; pairs whose larger
/// return is `<= eps_skip * m` are skipped; returns closer than
/// `eps_equal * m` are ties; m is the margin given with each query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeacherParams {
    pub beta: f64,
    pub gamma: f64,
    pub eps_mistake: f64,
    pub eps_skip: f64,
    pub eps_equal: f64,
}

impl TeacherParams {
    /// B-Pref presets (beta, gamma, eps_mistake, eps_skip, eps_equal).
    pub fn preset(name: &str) -> Option<Self> {
        let (beta, gamma, eps_mistake, eps_skip, eps_equal) = match name {
            "oracle" => (-1.0, 1.0, 0.0, 0.0, 0.0),
            "mistake" => (-1.0, 1.0, 0.1, 0.0, 0.0),
            "noisy" => (1.0, 1.0, 0.0, 0.0, 0.0),
            "skip" => (-1.0, 1.0, 0.0, 0.1, 0.0),
            "myopic" => (-1.0, 0.9, 0.0, 0.0, 0.0),
            "equal" => (-1.0, 1.0, 0.0, 0.0, 0.1),
            _ => return None,
        };
        Some(TeacherParams { beta, gamma, eps_mistake, eps_skip, eps_equal })
    }

    /// The preset named in the config, with any field it sets on top.
    pub fn from_config(c: &TeacherConfig) -> Result<Self, UnknownPreset> {
        let mut p = Self::preset(&c.preset).ok_or_else(|| UnknownPreset(c.preset.clone()))?;
        p.beta = c.beta.unwrap_or(p.beta);
        p.gamma = c.gamma.unwrap_or(p.gamma);
        p.eps_mistake = c.eps_mistake.unwrap_or(p.eps_mistake);
        p.eps_skip = c.eps_skip.unwrap_or(p.eps_skip);
        p.eps_equal = c.eps_equal.unwrap_or(p.eps_equal);
        Ok(p)
    }
}

/// A `teacher.preset` that names none of B-Pref's presets.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("teacher.preset {0:?} is not one of oracle, mistake, noisy, skip, myopic, equal")]
pub struct UnknownPreset(pub String);

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TeacherLabel {
    Skip,
    Prefer(Preference),
}

#[derive(Debug, Clone)]
pub struct ScriptedTeacher {
    pub params: TeacherParams,
    seed: u64,
}

impl ScriptedTeacher {
    pub fn new(params: TeacherParams, seed: u64) -> Self {
        ScriptedTeacher { params, seed }
    }

    /// Labels the pair (`left` = sigma_0, `right` = sigma_1) from per-step
    /// ground-truth rewards. Deterministic in (seed, pair_id), whatever
    /// order queries come in.
    pub fn label(&self, pair_id: u64, left: &[f32], right: &[f32], margin: f64) -> TeacherLabel {
        let p = &self.params;
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ pair_id);
        let sum = |r: &[f32]| r.iter().map(|&x| x as f64).sum::<f64>();
        // Skip: neither segment is worth judging.
        let skip_thres = p.eps_skip * margin;
        if skip_thres > 0.0 && sum(left).max(sum(right)) <= skip_thres {
            return TeacherLabel::Skip;
        }
        // Myopia: step t of H weighted gamma^(H-1-t).
        let weighted = |r: &[f32]| {
            let h = r.len();
            r.iter().enumerate().map(|(t, &x)| x as f64 * p.gamma.powi((h - 1 - t) as i32)).sum::<f64>()
        };
        let (s0, s1) = (weighted(left), weighted(right));
        let mut right_wins = if p.beta <= 0.0 {
            s0 < s1
        } else {
            // Bradley-Terry with temperature beta: P(right) = sigmoid(beta (s1 - s0)).
            let p_right = 1.0 / (1.0 + (-p.beta * (s1 - s0)).exp());
            rng.gen::<f64>() < p_right
        };
        if p.eps_mistake > 0.0 && rng.gen::<f64>() < p.eps_mistake {
            right_wins = !right_wins;
        }
        let equal_thres = p.eps_equal * margin;
        if equal_thres > 0.0 && (s0 - s1).abs() < equal_thres {
            return TeacherLabel::Prefer(Preference::Equal);
        }
        TeacherLabel::Prefer(if right_wins { Preference::Right } else { Preference::Left })
    }
}
