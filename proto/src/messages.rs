//! Message types. Each is plain data; see the crate docs for the encoding.

use crate::le::{self, LeNumber};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// A vector of `f32` carried as raw little-endian bytes (about 30x cheaper
/// to encode than a MessagePack array of floats).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Floats(pub Vec<f32>);

/// Serialises numbers as one MessagePack bin of little-endian bytes.
fn serialize_le<T: LeNumber, S: Serializer>(values: &[T], s: S) -> Result<S::Ok, S::Error> {
    serde_bytes::Bytes::new(&le::encode(values)).serialize(s)
}

/// Reads what [`serialize_le`] wrote; a length that is not a whole number
/// of values is malformed.
fn deserialize_le<'de, T: LeNumber, D: Deserializer<'de>>(d: D) -> Result<Vec<T>, D::Error> {
    let bytes = serde_bytes::ByteBuf::deserialize(d)?;
    if !le::is_whole::<T>(&bytes) {
        return Err(serde::de::Error::custom(format!("number buffer of {} bytes is not a multiple of {}", bytes.len(), T::SIZE)));
    }
    Ok(le::decode(&bytes))
}

impl Serialize for Floats {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        serialize_le(&self.0, s)
    }
}

impl<'de> Deserialize<'de> for Floats {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        deserialize_le(d).map(Floats)
    }
}

impl From<Vec<f32>> for Floats {
    fn from(v: Vec<f32>) -> Self {
        Floats(v)
    }
}

/// A vector of `f64` carried as raw little-endian bytes: simulator state,
/// which must round-trip exactly for a frame to re-render pixel-identically.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Doubles(pub Vec<f64>);

impl Serialize for Doubles {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        serialize_le(&self.0, s)
    }
}

impl<'de> Deserialize<'de> for Doubles {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        deserialize_le(d).map(Doubles)
    }
}

/// One environment step as the actor saw it.
///
/// `gt_reward` and `success` are the simulator's ground truth. They are for
/// the scripted oracle and for evaluation metrics only: the learner stores
/// them as its reward solely in the `sac-gt` baseline.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Transition {
    /// Global step index of this actor, starting at 0, contiguous.
    pub seq: u64,
    /// Episode index of this actor.
    pub episode: u64,
    /// Step index inside the episode.
    pub t: u32,
    pub obs: Floats,
    pub action: Floats,
    pub next_obs: Floats,
    /// True only for a real terminal state (never in Meta-World).
    pub terminated: bool,
    /// True at the time limit.
    pub truncated: bool,
    pub gt_reward: f32,
    pub success: bool,
}

/// Transitions are sent in small batches to keep the message rate low.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TransitionBatch {
    pub actor: u32,
    pub transitions: Vec<Transition>,
    /// The [`RunControl::learner_epoch`] of the learner the actor was
    /// stepping for: a learner keeps only what was made for it, so steps
    /// an actor sent before a new learner took over cannot pass for the
    /// new actor's steps of the same numbers.
    pub learner_epoch: u64,
}

/// One frame to render: the step it belongs to and the simulator state of
/// its observation (MuJoCo's full physics state and site positions).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameState {
    pub seq: u64,
    pub state: Doubles,
}

/// Actor -> whoever renders frames (the router's labeller dispatch): the
/// simulator states of one batch of transitions, sent on their own key
/// (`Keys::states`) when the run renders frames, so the learner and the
/// oracle gateway never receive them. A batch holds steps of one episode
/// and carries that episode's scene (what the task randomises in the model
/// once per episode), so every batch can be rendered on its own.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateBatch {
    pub actor: u32,
    pub episode: u64,
    pub scene: Doubles,
    pub frames: Vec<FrameState>,
    /// The learner epoch of the steps (as in [`TransitionBatch`]).
    pub learner_epoch: u64,
}

/// Router -> one labeller replica: render these frames of one episode and
/// embed them with the frozen image tower F_I.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameJob {
    /// Unique within the router's lifetime.
    pub job_id: u64,
    pub actor: u32,
    pub episode: u64,
    pub scene: Doubles,
    pub frames: Vec<FrameState>,
    /// The learner epoch of the steps, from their [`StateBatch`].
    pub learner_epoch: u64,
}

/// Labeller -> router (reply), and router -> learner (published): the
/// frozen image embeddings F_I(o_t) of a job's frames, `seqs.len() x dim`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameEmbeddings {
    pub job_id: u64,
    pub actor: u32,
    pub seqs: Vec<u64>,
    pub dim: u32,
    pub data: Floats,
    /// The replica that rendered and embedded them.
    pub replica: String,
    /// The backbone's name (`vle.backbone`).
    pub backbone: String,
    /// The learner epoch of the steps, from their [`FrameJob`].
    pub learner_epoch: u64,
}

impl FrameEmbeddings {
    /// Whether `data` holds exactly `seqs.len() x dim` values.
    pub fn is_consistent(&self) -> bool {
        self.dim > 0 && self.data.0.len() == self.seqs.len() * self.dim as usize
    }
}

/// The end of a training episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    pub actor: u32,
    pub episode: u64,
    /// Actor steps taken when the episode ended.
    pub env_steps: u64,
    pub length: u32,
    pub gt_return: f32,
    /// Max over the episode of `info['success']`.
    pub success: bool,
}

/// The outcome of one evaluation (B-Pref: 10 episodes, deterministic policy,
/// success = max over each episode of `info['success']`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalResult {
    pub actor: u32,
    pub env_steps: u64,
    pub policy_version: u64,
    pub episodes: u32,
    pub success_rate: f32,
    pub mean_return: f32,
}

/// One named tensor of a weight snapshot, row-major.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NamedTensor {
    pub name: String,
    pub shape: Vec<u32>,
    pub data: Floats,
}

/// Which model a snapshot holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ModelKind {
    Policy,
    RewardEnsemble,
}

/// Model weights with a monotonically increasing version.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WeightSnapshot {
    pub kind: ModelKind,
    pub version: u64,
    /// Learner's env-step count when the snapshot was taken.
    pub env_steps: u64,
    pub tensors: Vec<NamedTensor>,
}

/// A contiguous segment of one actor's steps `[start_seq, start_seq + len)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct SegmentRef {
    pub actor: u32,
    pub start_seq: u64,
    pub len: u32,
}

/// Two segments to compare. `pair_id` is unique within a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SegmentPair {
    pub pair_id: u64,
    pub left: SegmentRef,
    pub right: SegmentRef,
}

/// A preference between the two segments of a pair: the paper's
/// y = (1,0), (0,1) or (0.5,0.5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Preference {
    /// sigma_0 (left) is preferred: y = (1, 0).
    Left,
    /// sigma_1 (right) is preferred: y = (0, 1).
    Right,
    /// A tie: y = (0.5, 0.5).
    Equal,
}

impl Preference {
    /// Probability mass on the right segment, y(1).
    pub fn right_mass(self) -> f32 {
        match self {
            Preference::Left => 0.0,
            Preference::Right => 1.0,
            Preference::Equal => 0.5,
        }
    }
}

/// What answered for a label.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum LabelSource {
    /// An oracle backend (scripted teacher, Gemini, a person).
    Oracle(OracleBackend),
    /// The VLE's label, trusted.
    Vle,
    /// The VLE's label, flipped by the filter.
    VleFlipped,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum OracleBackend {
    Scripted,
    Gemini,
    Human,
}

impl OracleBackend {
    pub fn as_str(self) -> &'static str {
        match self {
            OracleBackend::Scripted => "scripted",
            OracleBackend::Gemini => "gemini",
            OracleBackend::Human => "human",
        }
    }
}

/// How the oracle dealt with one query.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum OracleOutcome {
    /// A preference (an `Equal` one counts as outcome "equal" in metrics).
    Answered(Preference),
    /// The teacher declined (B-Pref skip); the query still used budget.
    Skipped,
    /// Not asked: the budget is spent.
    RefusedOverBudget,
    /// Not asked: the gateway has no record of a segment's steps.
    Unavailable,
    /// Not sent to the oracle: the router labelled the pair from the VLE,
    /// or left it uncertain (ROVED).
    NotAsked,
}

/// Learner -> router: label these pairs. With ROVED, `filter` carries the
/// VLE's evidence on each pair, from which the router decides which pairs
/// the oracle sees; without it (PEBBLE, and ROVED's first round) every
/// pair goes to the oracle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelRequest {
    pub request_id: u64,
    pub pairs: Vec<SegmentPair>,
    pub filter: Option<FilterEvidence>,
}

/// One round's VLE evidence (paper Sec. IV-C): the thresholds of the
/// round and, per pair, the VLE's returns and label, the reward model's
/// P_theta and the cross-entropy between them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FilterEvidence {
    /// Feedback round (0 is the first, oracle-only round).
    pub round: u64,
    pub thresholds: Thresholds,
    pub pairs: Vec<PairEvidence>,
}

/// The filter's thresholds of one round (Eq. 7-9) and the statistics they
/// came from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Thresholds {
    pub tau_lower: f32,
    pub tau_upper: f32,
    /// Running max of the trusted pairs' losses.
    pub rho: f32,
    /// beta_t of the uncertainty term.
    pub beta: f32,
    /// Running variance of the trusted pairs' losses.
    pub var: f32,
}

/// The VLE's evidence on one pair.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PairEvidence {
    pub pair_id: u64,
    /// R_0, R_1: the segments' VLE returns (Eq. 5, or Eq. 3 unadapted).
    pub vle_returns: [f32; 2],
    /// The VLE label y(1) (Eq. 4).
    pub vle_label: f32,
    /// The reward ensemble's mean P_theta[sigma_1 > sigma_0] (Eq. 1).
    pub p_right: f32,
    /// Cross-entropy of the VLE label against P_theta (the KL of Eq. 7
    /// for a hard label).
    pub loss: f32,
}

/// One labelled pair.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Label {
    pub pair_id: u64,
    /// `None` when no label could be had (skipped, over budget, unavailable).
    pub preference: Option<Preference>,
    pub source: LabelSource,
    pub outcome: OracleOutcome,
}

/// Router -> learner: the labels for a request, with the oracle budget state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelBatch {
    pub request_id: u64,
    pub labels: Vec<Label>,
    pub oracle_used: u64,
    pub oracle_budget: u64,
    /// The oracle can answer nothing more for now (a per-day quota spent):
    /// no more oracle rounds; the run goes on with what it has, or stops
    /// (`oracle.on_exhausted`).
    pub oracle_exhausted: bool,
}

/// Router -> oracle gateway.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OracleRequest {
    pub request_id: u64,
    pub pairs: Vec<SegmentPair>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OracleAnswer {
    pub pair_id: u64,
    pub outcome: OracleOutcome,
}

/// Oracle gateway -> router.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OracleReply {
    pub request_id: u64,
    pub backend: OracleBackend,
    pub answers: Vec<OracleAnswer>,
    pub used: u64,
    pub budget: u64,
    /// The backend can answer no new query (a per-day quota spent);
    /// answers it recorded before still come.
    pub exhausted: bool,
}

/// Router -> oracle gateway, free of charge and never shown to the
/// learner: the ground truth's label of each pair (the larger true segment
/// return), to score the VLE's labels. Only a scripted gateway answers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthRequest {
    pub pairs: Vec<SegmentPair>,
}

/// Gateway -> router: per pair of a [`TruthRequest`], the true segment
/// returns, `None` where a segment's steps are unknown.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthReply {
    pub returns: Vec<Option<[f32; 2]>>,
}

/// Oracle gateway -> actor: the ground-truth rewards of steps
/// `from_seq..from_seq + len` of that actor, which the gateway missed (it
/// was down when they were sent).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GtLogRequest {
    pub from_seq: u64,
    pub len: u32,
}

/// The most steps one [`GtLogRequest`] may ask for.
pub const MAX_GT_LOG_STEPS: u32 = 10_000;

/// Actor -> oracle gateway: the rewards of a [`GtLogRequest`]'s steps, in
/// order; `None` for a step the actor does not hold.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GtLogReply {
    pub actor: u32,
    pub from_seq: u64,
    pub rewards: Vec<Option<f32>>,
}

/// Learner -> labeller (any replica): embed these sentences with the
/// frozen text tower F_L.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TextRequest {
    pub sentences: Vec<String>,
}

/// Labeller -> learner: F_L of each sentence, `sentences.len() x dim`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TextEmbeddings {
    pub dim: u32,
    pub data: Floats,
    pub backbone: String,
}

/// An error reply to a query (the request could not be served at all).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorReply {
    pub message: String,
}

/// Learner -> actor: flow control, so that the update-to-step ratio stays
/// at PEBBLE's one gradient step per environment step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunControl {
    /// The actor may take steps while its step count is below this.
    pub allowed_env_steps: u64,
    /// The step the learner expects next when the actor starts (non-zero
    /// when a run resumes from a checkpoint).
    pub start_seq: u64,
    /// The episode id the actor starts with.
    pub start_episode: u64,
    /// The run is over: finish and exit.
    pub stop: bool,
    /// Names the learner process that sent it: the Unix time in
    /// nanoseconds of its start, so a later learner has a larger epoch. An
    /// actor that sees it change has a new learner, perhaps resumed from
    /// an earlier checkpoint, which expects the steps from its own
    /// `start_seq`: the actor stops, and one started anew goes on there.
    pub learner_epoch: u64,
}

/// How far past the receiver's clock a learner epoch may be (clocks of
/// machines disagree a little); a later one is from the future, as no
/// learner can have started then.
pub const EPOCH_CLOCK_SLACK_NS: u64 = 3_600_000_000_000;

/// Whether `epoch` (a learner's start in Unix nanoseconds) lies past this
/// machine's clock by more than [`EPOCH_CLOCK_SLACK_NS`]: a receiver that
/// ordered epochs by such a one would refuse every real batch after it.
pub fn epoch_from_the_future(epoch: u64) -> bool {
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
    epoch > now.saturating_add(EPOCH_CLOCK_SLACK_NS)
}

/// Periodic status of a service, for the launcher's progress line and logs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Heartbeat {
    pub service: String,
    pub instance: String,
    pub uptime_s: f64,
    /// Named figures (e.g. `env_steps`, `updates`, `oracle_used`).
    pub figures: Vec<(String, f64)>,
    /// The service has finished its work for the run.
    pub finished: bool,
}

impl Heartbeat {
    pub fn figure(&self, name: &str) -> Option<f64> {
        self.figures.iter().find(|(n, _)| n == name).map(|(_, v)| *v)
    }
}

/// Observation size of every Meta-World v3 task.
pub const META_WORLD_OBS_DIM: usize = 39;
/// Action size of every Meta-World v3 task.
pub const META_WORLD_ACTION_DIM: usize = 4;
