//! The run configuration.
//!
//! One TOML file configures a whole run; every service reads the sections it
//! needs. Every default is the paper's value (Sec. V-A) or, where the paper
//! is silent, PEBBLE/B-Pref's. `deploy/roved.toml` documents each field and a
//! test keeps it equal to these defaults.

use crate::StartError;
use roved_pref::filter::FilterParams;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Which algorithm the run trains with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// PEBBLE: reward learned from oracle preferences only.
    Pebble,
    /// SAC on the simulator's ground-truth reward (sanity baseline).
    SacGt,
    /// ROVED (paper Sec. IV): VLE labels filtered against the reward model,
    /// the uncertain ones sent to the oracle, adapters trained on the
    /// oracle's labels and on inverse dynamics.
    Roved,
    /// SAC on the frozen VLE's reward (Eq. 3), no oracle (the paper's
    /// LIV / DecisionNCE baseline).
    VleReward,
    /// Ablation: ROVED without the inverse-dynamics loss (Eq. 6).
    RovedNoInvdyn,
    /// Ablation: ROVED whose oracle pairs are drawn at random from the
    /// round's (uniformly sampled) pairs instead of the uncertain set.
    RovedRandomOracle,
    /// Ablation: ROVED without adapter training (the frozen VLE's Eq. 3).
    RovedFrozen,
}

impl Method {
    pub fn needs_oracle(self) -> bool {
        !matches!(self, Method::SacGt | Method::VleReward)
    }

    /// Whether the reward is learned from preferences (PEBBLE's schedule).
    pub fn learns_reward(self) -> bool {
        self.needs_oracle()
    }

    /// Whether the VLE labels pairs and the filter routes them (ROVED and
    /// its ablations).
    pub fn vle_labels(self) -> bool {
        matches!(self, Method::Roved | Method::RovedNoInvdyn | Method::RovedRandomOracle | Method::RovedFrozen)
    }

    /// Whether the method needs frame embeddings (labeller replicas).
    pub fn needs_frames(self) -> bool {
        self.vle_labels() || self == Method::VleReward
    }

    /// Whether the adapters G_L, G_I are trained (Sec. IV-B).
    pub fn trains_adapters(self) -> bool {
        matches!(self, Method::Roved | Method::RovedNoInvdyn | Method::RovedRandomOracle)
    }

    /// Whether adapter training includes the inverse-dynamics loss (Eq. 6).
    pub fn inverse_dynamics(self) -> bool {
        matches!(self, Method::Roved | Method::RovedRandomOracle)
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Method::Pebble => "pebble",
            Method::SacGt => "sac-gt",
            Method::Roved => "roved",
            Method::VleReward => "vle-reward",
            Method::RovedNoInvdyn => "roved-no-invdyn",
            Method::RovedRandomOracle => "roved-random-oracle",
            Method::RovedFrozen => "roved-frozen",
        }
    }
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    pub run: RunSection,
    pub env: EnvSection,
    pub actor: ActorSection,
    pub sac: SacConfig,
    pub unsup: UnsupConfig,
    pub reward: RewardConfig,
    pub feedback: FeedbackConfig,
    pub teacher: TeacherConfig,
    pub oracle: OracleConfig,
    pub gemini: GeminiConfig,
    pub human: HumanConfig,
    pub python: PythonSection,
    pub zenoh: ZenohSection,
    pub compute: ComputeSection,
    pub vle: VleSection,
    pub filter: FilterConfig,
    pub adapt: AdaptConfig,
}

/// ROVED's selection of labels (paper Sec. IV-C, Eq. 7-9, RIME's
/// hyper-parameters of Sec. V-A) and what the oracle sees per round.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FilterConfig {
    /// alpha of tau_base = -ln rho + alpha rho.
    pub alpha: f32,
    pub beta_min: f32,
    pub beta_max: f32,
    /// k of beta_t = max(beta_min, beta_max - k t); t counts the reward
    /// model's gradient steps.
    pub beta_decay: f32,
    /// tau_upper (3 ln 10): a loss above it flips the VLE label.
    pub tau_upper: f32,
    /// RIME: step of the running max and mean of the trusted losses.
    pub momentum: f32,
    /// RIME: cap on the uncertainty term beta_t * var.
    pub uncertainty_cap: f32,
    /// Oracle pairs per round, at most this fraction of N.
    pub oracle_fraction: f64,
    /// Which uncertain pairs the oracle sees: largest-loss | random.
    pub selection: Selection,
    /// Preferences of the run in all, VLE and oracle (paper: 30K).
    pub total_prefs: usize,
    /// Reward-model steps between re-filterings of the buffer's VLE pairs
    /// during a round's reward update (RIME re-filters before every pass
    /// over its buffer, so that labels the model will not fit drop out of
    /// training); 0: once a round, before the update.
    pub refilter_every: usize,
}

/// The rule by which the router picks the oracle's pairs of a round.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Selection {
    /// The uncertain pairs of largest loss first.
    LargestLoss,
    /// Uncertain pairs at random.
    Random,
}

impl Default for FilterConfig {
    /// RIME's values ([`FilterParams::default`]) and the paper's share.
    fn default() -> Self {
        let p = FilterParams::default();
        FilterConfig {
            alpha: p.alpha,
            beta_min: p.beta_min,
            beta_max: p.beta_max,
            beta_decay: p.beta_decay,
            tau_upper: p.tau_upper,
            momentum: p.momentum,
            uncertainty_cap: p.uncertainty_cap,
            oracle_fraction: 0.25,
            selection: Selection::LargestLoss,
            total_prefs: 30_000,
            refilter_every: 20,
        }
    }
}

impl FilterConfig {
    /// The filter's maths' parameters.
    pub fn params(&self) -> FilterParams {
        FilterParams {
            alpha: self.alpha,
            beta_min: self.beta_min,
            beta_max: self.beta_max,
            beta_decay: self.beta_decay,
            tau_upper: self.tau_upper,
            momentum: self.momentum,
            uncertainty_cap: self.uncertainty_cap,
        }
    }
}

/// The VLE's adapters G_L, G_I and the inverse-dynamics head f (paper
/// Sec. IV-B, sizes of Sec. V-A), trained in the learner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdaptConfig {
    /// Hidden width of G_L and G_I.
    pub hidden: usize,
    /// Output width of G_L and G_I (the adapted embedding).
    pub out: usize,
    /// Hidden width of f (input 2 x out, output the action).
    pub invdyn_hidden: usize,
    pub lr: f64,
    /// Gradient steps per feedback round.
    pub steps_per_round: usize,
    /// Oracle-labelled pairs per step (Bradley-Terry loss on VLE returns).
    pub pair_batch: usize,
    /// Replay transitions per step (inverse-dynamics loss).
    pub invdyn_batch: usize,
    /// Weight of the inverse-dynamics loss against the preference loss.
    pub invdyn_weight: f64,
    /// The Bradley-Terry logits are the VLE returns divided by this.
    pub temperature: f64,
    /// Whether the VLE labels already in the preference buffer are
    /// recomputed with the adapters after each update.
    pub relabel_buffer: bool,
    /// A run directory whose adapters start this run's (transfer); empty:
    /// random initialisation.
    pub init_from: String,
    /// G_L and G_I as `x + MLP(x)`, started at the identity (so at the
    /// frozen VLE, Eq. 3) with the backbone's output size (`out` is not
    /// used); false: the paper's randomly initialised MLPs.
    pub residual: bool,
}

impl Default for AdaptConfig {
    fn default() -> Self {
        AdaptConfig {
            hidden: 256,
            out: 64,
            invdyn_hidden: 64,
            lr: 3e-4,
            steps_per_round: 200,
            pair_batch: 32,
            invdyn_batch: 256,
            invdyn_weight: 1.0,
            temperature: 1.0,
            relabel_buffer: true,
            init_from: String::new(),
            residual: false,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSection {
    /// Run id: names `runs/<name>/` and namespaces every Zenoh key.
    pub name: String,
    pub method: Method,
    pub seed: u64,
    /// Environment steps of the whole run.
    pub total_env_steps: u64,
    /// Where run directories are made.
    pub runs_dir: String,
    /// Learner checkpoint every this many env steps (0: only at the end).
    pub checkpoint_every: u64,
    /// `roved train` starts a service that dies again up to this many
    /// times (waiting 1, 2, 4, ... s), then stops the run.
    pub max_restarts: u32,
}

impl Default for RunSection {
    fn default() -> Self {
        RunSection {
            name: "roved".into(),
            method: Method::Pebble,
            seed: 1,
            total_env_steps: 1_000_000,
            runs_dir: "runs".into(),
            checkpoint_every: 50_000,
            max_restarts: 3,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvSection {
    /// Any Meta-World v3 task name.
    pub task: String,
    /// Keep one goal for the whole run (default: a new random goal each
    /// episode, as B-Pref).
    pub fixed_goal: bool,
}

impl Default for EnvSection {
    fn default() -> Self {
        EnvSection { task: "drawer-close-v3".into(), fixed_goal: false }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorSection {
    /// Uniform random actions for this many first steps (paper: 1K).
    pub num_seed_steps: u64,
    /// Evaluate every this many env steps.
    pub eval_every: u64,
    /// Evaluation episodes (B-Pref: 10).
    pub eval_episodes: u32,
    /// Transitions per published batch.
    pub transition_batch: usize,
    /// How far the actor may run ahead of the learner's gradient updates.
    pub max_lead: u64,
    /// Actors in the run, ids `0..count`; receivers refuse messages naming
    /// any other id.
    pub count: u32,
}

impl ActorSection {
    /// Whether `actor` is one of the run's actor ids.
    pub fn known(&self, actor: u32) -> bool {
        actor < self.count
    }
}

impl Default for ActorSection {
    fn default() -> Self {
        ActorSection { num_seed_steps: 1000, eval_every: 10_000, eval_episodes: 10, transition_batch: 50, max_lead: 500, count: 1 }
    }
}

/// Soft Actor-Critic (paper Sec. V-A; the rest as B-Pref).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    pub hidden: usize,
    pub layers: usize,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub alpha_lr: f64,
    pub critic_tau: f64,
    pub batch_size: usize,
    pub gamma: f64,
    pub critic_target_update_every: u64,
    pub actor_update_every: u64,
    pub init_alpha: f64,
    pub log_std_min: f64,
    pub log_std_max: f64,
    /// Gradient updates per env step (PEBBLE: 1).
    pub updates_per_step: u64,
    /// Publish policy weights every this many updates.
    pub publish_every: u64,
    pub replay_capacity: usize,
    /// Gradient updates right after the critic reset that ends the
    /// unsupervised phase (B-Pref `reset_update`).
    pub reset_updates: u64,
    /// SAC trains on the reward times this, whatever its source (the
    /// learned, ground-truth, VLE or entropy reward). 1 in B-Pref and the
    /// paper.
    pub reward_scale: f64,
}

impl Default for SacConfig {
    fn default() -> Self {
        SacConfig {
            hidden: 256,
            layers: 3,
            actor_lr: 1e-4,
            critic_lr: 1e-4,
            alpha_lr: 1e-4,
            critic_tau: 5e-3,
            batch_size: 512,
            gamma: 0.99,
            critic_target_update_every: 2,
            actor_update_every: 1,
            init_alpha: 0.1,
            log_std_min: -5.0,
            log_std_max: 2.0,
            updates_per_step: 1,
            publish_every: 250,
            replay_capacity: 1_000_000,
            reset_updates: 100,
            reward_scale: 1.0,
        }
    }
}

/// Unsupervised pre-training with a k-NN state-entropy reward (PEBBLE).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UnsupConfig {
    /// Paper: 5K steps after the 1K random ones.
    pub steps: u64,
    pub k: usize,
}

impl Default for UnsupConfig {
    fn default() -> Self {
        UnsupConfig { steps: 5000, k: 5 }
    }
}

/// The reward-model ensemble (paper Sec. V-A).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    pub ensemble: usize,
    pub hidden: usize,
    pub layers: usize,
    pub lr: f64,
    pub batch_size: usize,
    /// Gradient steps per reward update.
    pub steps_per_update: usize,
    pub segment_len: u32,
}

impl Default for RewardConfig {
    fn default() -> Self {
        RewardConfig { ensemble: 3, hidden: 256, layers: 3, lr: 3e-4, batch_size: 128, steps_per_update: 200, segment_len: 50 }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PairSampling {
    Uniform,
    /// Top-N ensemble disagreement from a larger uniform candidate pool.
    Disagreement,
}

/// The feedback schedule (paper Sec. V-A).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FeedbackConfig {
    /// Oracle labels asked right after the warm-up steps.
    pub initial_pairs: usize,
    /// A feedback round every this many env steps.
    pub every: u64,
    /// Pairs per round (N).
    pub pairs_per_round: usize,
    pub sampling: PairSampling,
    /// Candidate pool = this times N for disagreement sampling.
    pub candidate_factor: usize,
    /// Seconds the learner waits for one answer to a round's label request
    /// (the router waits as long for the oracle's).
    pub label_timeout_s: f64,
    /// Times a round's request is sent before the round is given up (a
    /// lost or failed reply is asked again; the gateway's ledger makes a
    /// repeated query free).
    pub label_attempts: u32,
    /// Whether SAC keeps updating while a round's labels are outstanding.
    /// B-Pref's loop waits for them (false); heartbeats, weight publishing
    /// and checkpoints go on either way.
    pub train_while_waiting: bool,
    /// Query segments are drawn from the newest this many episodes (the one
    /// in progress counts), for uniform and disagreement sampling alike, as
    /// B-Pref's reward model keeps its last 100 episodes; 0: the whole
    /// replay buffer.
    pub query_window_episodes: u64,
}

impl Default for FeedbackConfig {
    fn default() -> Self {
        FeedbackConfig {
            initial_pairs: 250,
            every: 3000,
            pairs_per_round: 128,
            sampling: PairSampling::Disagreement,
            candidate_factor: 10,
            label_timeout_s: 600.0,
            label_attempts: 3,
            train_while_waiting: false,
            query_window_episodes: 100,
        }
    }
}

/// B-Pref scripted teacher. `preset` picks the values; any field set here
/// as well overrides the preset's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TeacherConfig {
    /// oracle | mistake | noisy | skip | myopic | equal
    pub preset: String,
    pub beta: Option<f64>,
    pub gamma: Option<f64>,
    pub eps_mistake: Option<f64>,
    pub eps_skip: Option<f64>,
    pub eps_equal: Option<f64>,
}

impl Default for TeacherConfig {
    fn default() -> Self {
        TeacherConfig { preset: "oracle".into(), beta: None, gamma: None, eps_mistake: None, eps_skip: None, eps_equal: None }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OracleKind {
    /// B-Pref's scripted teacher on the ground-truth rewards.
    Scripted,
    /// Gemini on the segments' rendered frames (RL-VLM-F's prompting);
    /// the API key comes from `GEMINI_API_KEY` only.
    Gemini,
    /// A person, on the gateway's labelling page (`[human]`).
    Human,
}

impl OracleKind {
    /// Whether the oracle judges rendered frames (the actor then sends the
    /// simulator states, and the gateway keeps them).
    pub fn needs_frames(self) -> bool {
        matches!(self, OracleKind::Gemini | OracleKind::Human)
    }
}

/// A person as the oracle (`oracle.backend = "human"`): the labelling page
/// the gateway serves.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HumanConfig {
    /// Address of the page (`http://<listen>/?token=...`, printed at start).
    pub listen: String,
    /// Frames per segment in its looping clip (evenly spaced, the last
    /// step among them).
    pub frames: usize,
    /// Side of the frames, in pixels.
    pub image_size: usize,
    /// Seconds an answer can be undone before it goes to the learner.
    pub undo_s: f64,
    /// Seconds a pair shown to one person is kept from the others.
    pub claim_s: f64,
}

impl Default for HumanConfig {
    fn default() -> Self {
        HumanConfig { listen: "127.0.0.1:7780".into(), frames: 8, image_size: 128, undo_s: 10.0, claim_s: 120.0 }
    }
}

/// The environment variable that holds the Gemini API key: the only place
/// the key is read from (never a config file).
pub const GEMINI_KEY_VAR: &str = "GEMINI_API_KEY";

/// The Gemini API key in `env`, or the error that says where it goes.
pub fn gemini_key(env: &dyn Fn(&str) -> Option<String>) -> Result<String, String> {
    match env(GEMINI_KEY_VAR).map(|k| k.trim().to_string()).filter(|k| !k.is_empty()) {
        Some(k) => Ok(k),
        None => Err(format!("oracle.backend = \"gemini\" needs the API key in {GEMINI_KEY_VAR} (environment only, never in a config file)")),
    }
}

/// What the run does when the oracle says it can answer no more (a
/// per-day quota spent).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OnExhausted {
    /// No more oracle rounds; training goes on with the labels it has.
    Continue,
    /// The learner ends the run (checkpointed: resume it once the quota
    /// is back).
    Stop,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OracleConfig {
    pub backend: OracleKind,
    /// Most oracle queries of the whole run; never exceeded.
    pub budget: u64,
    /// Append-only ledger of every query answered (relative paths are
    /// inside the run directory). It survives a restart of the gateway.
    pub ledger: String,
    /// Most queries started in any minute (0: no limit); the scripted
    /// teacher too, to run at a real oracle's pace.
    pub requests_per_minute: u32,
    /// Most queries in flight at once.
    pub concurrency: usize,
    /// Most tokens (as replies report them) spent in any minute (0: no
    /// limit); Gemini only.
    pub tokens_per_minute: u64,
    pub on_exhausted: OnExhausted,
    /// An image oracle's answers, keyed by what was asked (relative paths
    /// are inside the run directory): never paid twice.
    pub cache: String,
    /// Steps per actor whose simulator states an image oracle's gateway
    /// keeps (the newest); a pair on older steps is unavailable, unpaid.
    pub frame_window: u64,
}

impl Default for OracleConfig {
    fn default() -> Self {
        OracleConfig {
            backend: OracleKind::Scripted,
            budget: 2000,
            ledger: "oracle-ledger.jsonl".into(),
            requests_per_minute: 0,
            concurrency: 4,
            tokens_per_minute: 0,
            on_exhausted: OnExhausted::Continue,
            cache: "oracle-cache.jsonl".into(),
            frame_window: 100_000,
        }
    }
}

/// Gemini as the oracle (`oracle.backend = "gemini"`): RL-VLM-F's two
/// steps, a vision request with the two segments' frames and the goal,
/// then a text request for "0", "1" or "-1".
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GeminiConfig {
    pub model: String,
    /// The API's base URL (the key goes in a header, never in the URL).
    pub endpoint: String,
    /// Side of the rendered frames sent, in pixels.
    pub image_size: usize,
    /// Seconds one HTTP call may take.
    pub timeout_s: f64,
    /// Calls per request in all, retries of 429 / 5xx / timeouts included.
    pub attempts: u32,
    /// Names the prompts below; part of each cached answer's key. Change
    /// it with them.
    pub prompt_version: String,
    /// The first step; `{goal}` is the task's sentence.
    pub compare_prompt: String,
    /// The second step; `{comparison}` is the first step's answer.
    pub label_prompt: String,
}

impl Default for GeminiConfig {
    fn default() -> Self {
        GeminiConfig {
            model: "gemini-2.0-flash".into(),
            endpoint: "https://generativelanguage.googleapis.com".into(),
            image_size: 224,
            timeout_s: 60.0,
            attempts: 5,
            prompt_version: "roved-compare-1".into(),
            compare_prompt: "You see two images of a robot arm at work. Image 1 comes first, image 2 second.\n\
                The robot's goal is: {goal}\n\
                Describe what each image shows about progress towards that goal, then say which image shows more progress, or that you cannot tell."
                .into(),
            label_prompt: "The robot's goal is: {goal}\n\
                Here is a comparison of two images of the robot:\n{comparison}\n\
                Based on it, which image shows more progress towards the goal? Reply with exactly one of: 0 (image 1), 1 (image 2), -1 (cannot tell)."
                .into(),
        }
    }
}

/// How the learner computes its network updates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Engine {
    /// Hand-fused CPU forward/backward passes and in-place Adam
    /// (`roved_nn::fused`), the default: several times faster on CPU.
    Fused,
    /// candle's autograd and optimizer, on `compute.device` (the only
    /// engine that runs on a GPU).
    Candle,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ComputeSection {
    pub engine: Engine,
    /// `cpu`, or `cuda` / `cuda:N` (engine `candle`, a learner built with
    /// `--features cuda`).
    pub device: String,
    /// Threads for the learner's numeric work; 0: one per core.
    pub threads: usize,
}

impl Default for ComputeSection {
    fn default() -> Self {
        ComputeSection { engine: Engine::Fused, device: "cpu".into(), threads: 0 }
    }
}

impl ComputeSection {
    /// The CUDA ordinal of `device`, `None` for the CPU.
    pub fn cuda_ordinal(&self) -> Result<Option<usize>, ConfigError> {
        match self.device.as_str() {
            "cpu" => Ok(None),
            "cuda" => Ok(Some(0)),
            d => d
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(Some)
                .ok_or_else(|| ConfigError::invalid("compute.device", format!("{d:?} must be \"cpu\", \"cuda\" or \"cuda:N\""))),
        }
    }
}

/// Which vision-language embedding model the labellers run (paper Sec. III).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BackboneKind {
    /// The project's own VLE (`roved vle pretrain`): a small CNN image
    /// tower and all-MiniLM-L6-v2 with a learned projection; weights ship
    /// in the repository.
    Roved,
    /// CLIP ViT-B/32, a Hugging Face model directory (config.json +
    /// model.safetensors).
    ClipVitB32,
    /// CLIP RN50 as LIV and DecisionNCE use it, one safetensors file made
    /// by `services/vle/convert_checkpoint.py`.
    ClipRn50,
}

impl BackboneKind {
    pub fn as_str(self) -> &'static str {
        match self {
            BackboneKind::Roved => "roved",
            BackboneKind::ClipVitB32 => "clip-vit-b32",
            BackboneKind::ClipRn50 => "clip-rn50",
        }
    }
}

/// The VLE and its labeller replicas: what frames are rendered, how they
/// are embedded, how the router spreads the work.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VleSection {
    /// Labeller replicas `roved train` starts; 0: no frames are rendered
    /// (PEBBLE and sac-gt need none). With more than 0 the actor sends each
    /// transition's simulator state.
    pub replicas: usize,
    pub backbone: BackboneKind,
    /// The weights: a file (roved, clip-rn50) or a directory (clip-vit-b32).
    pub weights: String,
    /// MuJoCo camera of the frames (the corner cameras are turned upright).
    pub camera: String,
    /// Side of the rendered square frames in pixels; 0: the backbone's
    /// input size (roved 64, CLIP 224).
    pub image_size: usize,
    /// Frames per labeller job.
    pub frames_per_job: usize,
    /// Jobs in flight per replica (the rest wait at the router).
    pub max_inflight: usize,
    /// A job not answered in this time is given to another replica.
    pub job_timeout_s: f64,
    /// Compute threads per labeller replica.
    pub threads: usize,
    /// How long a ROVED round waits for the frame embeddings of the steps
    /// stored so far (then it draws its pairs among the embedded steps),
    /// and how long the learner waits at the end of a run for the last
    /// embeddings before its final checkpoint.
    pub drain_timeout_s: f64,
    /// The task sentence l; empty: the task's own sentence.
    pub instruction: String,
    /// Share of the faces kept in each mesh of more than 500 faces in the
    /// frames a labeller renders (quadric simplification, for drawing
    /// only); 1.0 draws the model as it is. Software rendering's cost is
    /// per triangle, and at 64 px most of the arm's are below a pixel:
    /// 0.2 halves a frame's render time and leaves the own VLE's label
    /// accuracy where it was.
    pub mesh_detail: f64,
    /// Niceness (0 to 19) of each replica's rendering and embedding (its
    /// worker thread and the threads that thread starts); 0 leaves them as
    /// started. On one machine the scheduler then serves the learner and the
    /// actor first (at 10 a replica that competes gets about a tenth of a
    /// core, and any time they leave).
    pub nice: i32,
}

impl Default for VleSection {
    fn default() -> Self {
        VleSection {
            replicas: 0,
            backbone: BackboneKind::Roved,
            weights: "services/vle/weights/roved-vle.safetensors".into(),
            camera: "corner".into(),
            image_size: 0,
            frames_per_job: 25,
            max_inflight: 2,
            job_timeout_s: 60.0,
            threads: 1,
            drain_timeout_s: 60.0,
            instruction: String::new(),
            mesh_detail: 0.2,
            nice: 10,
        }
    }
}

impl VleSection {
    /// The side of the rendered frames.
    pub fn frame_size(&self) -> usize {
        match (self.image_size, self.backbone) {
            (0, BackboneKind::Roved) => 64,
            (0, _) => 224,
            (n, _) => n,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PythonSection {
    /// The virtual environment that has `metaworld`.
    pub venv: String,
    /// MUJOCO_GL for headless rendering (egl or osmesa).
    pub mujoco_gl: String,
}

impl Default for PythonSection {
    fn default() -> Self {
        PythonSection { venv: ".venv".into(), mujoco_gl: "egl".into() }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ZenohSection {
    /// peer (default) or client (to a zenohd router).
    pub mode: String,
    /// Endpoints to connect to. The launcher adds the loopback mesh.
    pub connect: Vec<String>,
    /// Endpoints to listen on.
    pub listen: Vec<String>,
    /// Optional zenoh JSON5 config file used as the base.
    pub config_file: Option<String>,
    /// The launcher's loopback ports start here (one per service).
    pub base_port: u16,
    /// The launcher's metrics ports start here (one per service).
    pub metrics_base_port: u16,
    /// Every link authenticates with a user name and password (Zenoh's
    /// usrpwd); see `access`.
    pub auth: bool,
    /// The `user:password` dictionary a session checks the links it
    /// accepts against (and its own password, when ROVED_ZENOH_PASSWORD is
    /// unset). Empty: none (a client needs none).
    pub users_file: String,
    /// Peers tell each other where they listen and open links to the peers
    /// they learn of, so that one seed endpoint gives a full mesh. The
    /// launcher's loopback mesh names every link and turns it off: when two
    /// authenticating peers open links to each other at once, Zenoh can
    /// refuse both (the second link's principal differs from the first's)
    /// and the pair stays unconnected.
    pub gossip: bool,
}

impl Default for ZenohSection {
    fn default() -> Self {
        ZenohSection {
            mode: "peer".into(),
            connect: vec![],
            listen: vec![],
            config_file: None,
            base_port: 7600,
            metrics_base_port: 9600,
            auth: false,
            users_file: String::new(),
            gossip: true,
        }
    }
}

impl RunConfig {
    /// Loads the config: defaults, then the file (if any), then each
    /// `section.field=value` override (the value is TOML; a bare word is a
    /// string). Unknown fields are errors that name the file.
    pub fn load(path: Option<&Path>, overrides: &[String]) -> Result<Self, StartError> {
        let label = path.map(|p| p.display().to_string()).unwrap_or_else(|| "<defaults>".into());
        let err = |message: String| StartError::Config { path: label.clone(), message };
        let mut value: toml::Value = match path {
            Some(p) => {
                let text = std::fs::read_to_string(p).map_err(|e| err(format!("cannot read it ({e}); pass an existing file with --config")))?;
                toml::from_str(&text).map_err(|e| err(format!("not valid TOML: {e}")))?
            }
            None => toml::Value::Table(Default::default()),
        };
        for o in overrides {
            apply_override(&mut value, o).map_err(|m| err(format!("override {o:?}: {m}")))?;
        }
        let config: RunConfig = value.try_into().map_err(|e: toml::de::Error| err(e.to_string()))?;
        config.validate().map_err(|e| err(e.to_string()))?;
        Ok(config)
    }

    /// Whether the run renders and embeds frames (labeller replicas run).
    pub fn renders_frames(&self) -> bool {
        self.vle.replicas > 0
    }

    /// Whether the actor sends its steps' simulator states: for the
    /// labellers, or for an oracle that judges frames.
    pub fn sends_states(&self) -> bool {
        self.renders_frames() || self.oracle.backend.needs_frames()
    }

    fn validate_gemini(&self) -> Result<(), ConfigError> {
        let g = &self.gemini;
        if !(16..=1024).contains(&g.image_size) {
            return Err(ConfigError::invalid("gemini.image_size", "must be 16 to 1024 pixels"));
        }
        if !(g.timeout_s.is_finite() && g.timeout_s > 0.0) {
            return Err(ConfigError::invalid("gemini.timeout_s", "must be a positive number"));
        }
        if g.attempts == 0 {
            return Err(ConfigError::invalid("gemini.attempts", "must be at least 1"));
        }
        for (name, v) in [("gemini.model", &g.model), ("gemini.endpoint", &g.endpoint), ("gemini.prompt_version", &g.prompt_version)] {
            if v.trim().is_empty() {
                return Err(ConfigError::invalid(name, "must not be empty"));
            }
        }
        if !g.compare_prompt.contains("{goal}") {
            return Err(ConfigError::invalid("gemini.compare_prompt", "must hold {goal} (the task's sentence)"));
        }
        if !g.label_prompt.contains("{comparison}") {
            return Err(ConfigError::invalid("gemini.label_prompt", "must hold {comparison} (the first step's answer)"));
        }
        Ok(())
    }

    /// `runs_dir/name`: where the run's files go.
    pub fn run_dir(&self) -> std::path::PathBuf {
        Path::new(&self.run.runs_dir).join(&self.run.name)
    }

    /// The config as TOML (what the launcher writes into the run directory).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }

    /// Range checks that serde cannot express.
    pub fn validate(&self) -> Result<(), ConfigError> {
        roved_proto::Keys::new(&self.run.name).map_err(|e| ConfigError::invalid("run.name", e.to_string()))?;
        let positive = [
            ("sac.batch_size", self.sac.batch_size as u64),
            ("sac.hidden", self.sac.hidden as u64),
            ("sac.layers", self.sac.layers as u64),
            ("sac.critic_target_update_every", self.sac.critic_target_update_every),
            ("sac.actor_update_every", self.sac.actor_update_every),
            ("sac.publish_every", self.sac.publish_every),
            ("reward.ensemble", self.reward.ensemble as u64),
            ("reward.batch_size", self.reward.batch_size as u64),
            ("reward.segment_len", self.reward.segment_len as u64),
            ("reward.layers", self.reward.layers as u64),
            ("feedback.every", self.feedback.every),
            ("feedback.candidate_factor", self.feedback.candidate_factor as u64),
            ("feedback.label_attempts", self.feedback.label_attempts as u64),
            ("actor.transition_batch", self.actor.transition_batch as u64),
            ("actor.eval_every", self.actor.eval_every),
            ("actor.max_lead", self.actor.max_lead),
            ("actor.count", self.actor.count as u64),
            ("unsup.k", self.unsup.k as u64),
            ("vle.frames_per_job", self.vle.frames_per_job as u64),
            ("vle.max_inflight", self.vle.max_inflight as u64),
            ("vle.threads", self.vle.threads as u64),
        ];
        for (name, v) in positive {
            if v == 0 {
                return Err(ConfigError::invalid(name, "must be positive"));
            }
        }
        if !(0.0..1.0).contains(&self.sac.gamma) {
            return Err(ConfigError::invalid("sac.gamma", "must be in [0, 1)"));
        }
        if self.sac.log_std_min >= self.sac.log_std_max {
            return Err(ConfigError::invalid("sac.log_std_min", "must be below sac.log_std_max"));
        }
        if self.sac.replay_capacity < self.sac.batch_size {
            return Err(ConfigError::invalid("sac.replay_capacity", "must hold at least one batch"));
        }
        if self.compute.cuda_ordinal()?.is_some() && self.compute.engine == Engine::Fused {
            return Err(ConfigError::invalid(
                "compute.device",
                "cannot be a GPU with the fused engine (it runs on the CPU only); set compute.engine = \"candle\" for a GPU",
            ));
        }
        if !(self.vle.mesh_detail > 0.0 && self.vle.mesh_detail <= 1.0) {
            return Err(ConfigError::invalid("vle.mesh_detail", "must be above 0 and at most 1 (1: meshes as they are)"));
        }
        if !(0..=crate::priority::MAX_NICE).contains(&self.vle.nice) {
            return Err(ConfigError::invalid("vle.nice", format!("must be 0 to {} (0: the priority it was started with)", crate::priority::MAX_NICE)));
        }
        if self.vle.job_timeout_s.is_nan() || self.vle.job_timeout_s <= 0.0 {
            return Err(ConfigError::invalid("vle.job_timeout_s", "must be positive"));
        }
        if self.run.method.needs_frames() && self.vle.replicas == 0 {
            return Err(ConfigError::invalid(
                "vle.replicas",
                format!("must be at least 1 for run.method = {:?}: it labels with frame embeddings", self.run.method.as_str()),
            ));
        }
        for (name, v) in [("adapt.hidden", self.adapt.hidden), ("adapt.out", self.adapt.out), ("adapt.invdyn_hidden", self.adapt.invdyn_hidden)] {
            if v == 0 {
                return Err(ConfigError::invalid(name, "must be positive"));
            }
        }
        let (a, f) = (&self.adapt, &self.filter);
        for (name, v) in [("adapt.temperature", a.temperature), ("adapt.lr", a.lr), ("sac.reward_scale", self.sac.reward_scale)] {
            if v.is_nan() || v <= 0.0 || v.is_infinite() {
                return Err(ConfigError::invalid(name, "must be a positive number"));
            }
        }
        if a.invdyn_weight.is_nan() || a.invdyn_weight < 0.0 {
            return Err(ConfigError::invalid("adapt.invdyn_weight", "must be 0 or more"));
        }
        let floats = [
            ("filter.alpha", f.alpha),
            ("filter.beta_min", f.beta_min),
            ("filter.beta_max", f.beta_max),
            ("filter.beta_decay", f.beta_decay),
            ("filter.uncertainty_cap", f.uncertainty_cap),
        ];
        for (name, v) in floats {
            if !v.is_finite() || v < 0.0 {
                return Err(ConfigError::invalid(name, "must be a finite number, 0 or more"));
            }
        }
        if f.beta_min > f.beta_max {
            return Err(ConfigError::invalid("filter.beta_min", "must be at most filter.beta_max"));
        }
        if !f.tau_upper.is_finite() || f.tau_upper <= 0.0 {
            return Err(ConfigError::invalid("filter.tau_upper", "must be a positive number"));
        }
        if !(f.momentum > 0.0 && f.momentum <= 1.0) {
            return Err(ConfigError::invalid("filter.momentum", "must be in (0, 1]"));
        }
        if !(0.0..=1.0).contains(&f.oracle_fraction) {
            return Err(ConfigError::invalid("filter.oracle_fraction", "must be in [0, 1]"));
        }
        if self.oracle.concurrency == 0 {
            return Err(ConfigError::invalid("oracle.concurrency", "must be at least 1".to_string()));
        }
        if self.oracle.backend == OracleKind::Gemini {
            self.validate_gemini()?;
        }
        if self.oracle.backend == OracleKind::Human {
            let h = &self.human;
            if h.listen.parse::<std::net::SocketAddr>().is_err() {
                return Err(ConfigError::invalid("human.listen", format!("{:?} is not an address such as 127.0.0.1:7780", h.listen)));
            }
            if !(1..=50).contains(&h.frames) || !(16..=512).contains(&h.image_size) {
                return Err(ConfigError::invalid("human.frames", "1 to 50 frames of 16 to 512 pixels (human.image_size)"));
            }
            for (name, v) in [("human.undo_s", h.undo_s), ("human.claim_s", h.claim_s)] {
                if !(v.is_finite() && v >= 0.0) {
                    return Err(ConfigError::invalid(name, "must be 0 or more seconds"));
                }
            }
        }
        if self.oracle.backend.needs_frames() && self.oracle.frame_window == 0 {
            return Err(ConfigError::invalid("oracle.frame_window", "must be positive"));
        }
        if !matches!(self.zenoh.mode.as_str(), "peer" | "client") {
            return Err(ConfigError::invalid("zenoh.mode", format!("{:?} must be \"peer\" or \"client\"", self.zenoh.mode)));
        }
        Ok(())
    }
}

/// A setting that is out of range or inconsistent with another.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field} {reason}")]
pub struct ConfigError {
    pub field: String,
    pub reason: String,
}

impl ConfigError {
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        ConfigError { field: field.into(), reason: reason.into() }
    }
}

/// Why a `--set section.field=value` override cannot be applied.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum OverrideError {
    #[error("expected section.field=value")]
    NoEquals,
    #[error("empty key")]
    EmptyKey,
    #[error("{0} is not a table")]
    NotATable(String),
}

/// Sets `a.b.c = value` in a TOML table, creating tables on the way.
fn apply_override(root: &mut toml::Value, spec: &str) -> Result<(), OverrideError> {
    let (path, raw) = spec.split_once('=').ok_or(OverrideError::NoEquals)?;
    let parts: Vec<&str> = path.trim().split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(OverrideError::EmptyKey);
    }
    let raw = raw.trim();
    let value =
        toml::from_str::<toml::Table>(&format!("v = {raw}")).ok().and_then(|mut t| t.remove("v")).unwrap_or_else(|| toml::Value::String(raw.to_string()));
    let mut node = root;
    for p in &parts[..parts.len() - 1] {
        let table = node.as_table_mut().ok_or_else(|| OverrideError::NotATable(p.to_string()))?;
        node = table.entry(p.to_string()).or_insert_with(|| toml::Value::Table(Default::default()));
    }
    let table = node.as_table_mut().ok_or_else(|| OverrideError::NotATable(parts[..parts.len() - 1].join(".")))?;
    table.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers() {
        let c = RunConfig::default();
        assert_eq!((c.sac.hidden, c.sac.layers, c.sac.actor_lr, c.sac.critic_tau), (256, 3, 1e-4, 5e-3));
        assert_eq!((c.reward.ensemble, c.reward.lr, c.reward.batch_size, c.reward.steps_per_update), (3, 3e-4, 128, 200));
        assert_eq!((c.actor.num_seed_steps, c.unsup.steps, c.unsup.k), (1000, 5000, 5));
        assert_eq!((c.feedback.initial_pairs, c.feedback.every, c.feedback.pairs_per_round, c.reward.segment_len), (250, 3000, 128, 50));
    }

    #[test]
    fn documented_file_matches_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/roved.toml");
        let from_file = RunConfig::load(Some(&path), &[]).unwrap();
        assert_eq!(from_file, RunConfig::default(), "deploy/roved.toml drifted from the code defaults");
        // Every section and field of the defaults appears in the file.
        let text = std::fs::read_to_string(&path).unwrap();
        let file: toml::Table = toml::from_str(&text).unwrap();
        let defaults: toml::Table = toml::from_str(&RunConfig::default().to_toml()).unwrap();
        for (section, fields) in defaults {
            for key in fields.as_table().unwrap().keys() {
                assert!(file.get(&section).and_then(|s| s.get(key)).is_some(), "deploy/roved.toml does not document {section}.{key}");
            }
        }
    }

    #[test]
    fn quickstart_changes_only_the_fields_it_documents() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/quickstart.toml");
        let q = RunConfig::load(Some(&path), &[]).unwrap();
        assert_eq!((q.run.method, q.env.task.as_str(), q.vle.replicas), (Method::Roved, "drawer-close-v3", 1));
        assert!(q.oracle.budget > q.feedback.initial_pairs as u64, "the quick start's budget must leave labels for the VLE rounds");
        // Put back the fields its header names: the rest is the paper's.
        let d = RunConfig::default();
        let mut back = q.clone();
        back.run.name = d.run.name.clone();
        back.run.method = d.run.method;
        back.run.total_env_steps = d.run.total_env_steps;
        back.run.checkpoint_every = d.run.checkpoint_every;
        back.env.task = d.env.task.clone();
        back.actor.eval_every = d.actor.eval_every;
        back.sac.batch_size = d.sac.batch_size;
        back.oracle.budget = d.oracle.budget;
        back.vle.replicas = d.vle.replicas;
        assert_eq!(back, d, "deploy/quickstart.toml changes a field its header does not name");
    }

    #[test]
    fn overrides_apply_and_unknown_fields_fail() {
        let c = RunConfig::load(None, &["sac.batch_size=256".into(), "env.task=door-open-v3".into(), "run.method=\"sac-gt\"".into()]).unwrap();
        assert_eq!(c.sac.batch_size, 256);
        assert_eq!(c.env.task, "door-open-v3");
        assert_eq!(c.run.method, Method::SacGt);
        let e = RunConfig::load(None, &["sac.batch_sise=256".into()]).unwrap_err().to_string();
        assert!(e.contains("batch_sise"), "{e}");
        let e = RunConfig::load(None, &["sac.batch_size=0".into()]).unwrap_err().to_string();
        assert!(e.contains("sac.batch_size must be positive"), "{e}");
        let e = RunConfig::load(Some(Path::new("/nonexistent/x.toml")), &[]).unwrap_err().to_string();
        assert!(e.contains("/nonexistent/x.toml"), "{e}");
    }

    /// Each of `bad` as `key`'s value stops the load with `message`.
    fn refused(key: &str, bad: &[&str], message: &str) {
        for b in bad {
            let e = RunConfig::load(None, &[format!("{key}={b}")]).unwrap_err().to_string();
            assert!(e.contains(message), "{key}={b}: {e}");
        }
    }

    #[test]
    fn a_labeller_niceness_outside_0_to_19_is_refused() {
        refused("vle.nice", &["-1", "20"], "vle.nice must be 0 to 19");
        assert_eq!(RunConfig::load(None, &["vle.nice=19".into()]).unwrap().vle.nice, 19);
    }

    #[test]
    fn a_mesh_detail_outside_zero_to_one_is_refused() {
        refused("vle.mesh_detail", &["0.0", "-0.5", "1.5", "nan"], "vle.mesh_detail must be above 0 and at most 1");
        assert_eq!(RunConfig::load(None, &["vle.mesh_detail=0.2".into()]).unwrap().vle.mesh_detail, 0.2);
    }

    #[test]
    fn a_reward_scale_that_is_not_a_positive_number_is_refused() {
        refused("sac.reward_scale", &["0.0", "-1.0", "nan", "inf"], "sac.reward_scale must be a positive number");
        assert_eq!(RunConfig::load(None, &["sac.reward_scale=10.0".into()]).unwrap().sac.reward_scale, 10.0);
    }
}
