//! Key expressions, defined once and namespaced by run id:
//! `roved/<run>/<topic>`.

/// Error for a run id that cannot be a key-expression chunk.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("run id {0:?} must be 1-64 characters of [A-Za-z0-9_-]")]
pub struct BadRunId(pub String);

/// All key expressions of one run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    prefix: String,
}

impl Keys {
    pub fn new(run: &str) -> Result<Self, BadRunId> {
        let ok = !run.is_empty() && run.len() <= 64 && run.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
        if ok {
            Ok(Keys { prefix: format!("roved/{run}") })
        } else {
            Err(BadRunId(run.to_string()))
        }
    }

    fn key(&self, rest: &str) -> String {
        format!("{}/{rest}", self.prefix)
    }

    /// Every key of the run.
    pub fn all(&self) -> String {
        self.key("**")
    }
    /// actor -> learner, oracle, router: [`crate::TransitionBatch`].
    pub fn transitions(&self) -> String {
        self.key("transitions")
    }
    /// actor -> router (frames to render): [`crate::StateBatch`].
    pub fn states(&self) -> String {
        self.key("states")
    }
    /// actor -> anyone: [`crate::EpisodeResult`].
    pub fn episodes(&self) -> String {
        self.key("episodes")
    }
    /// actor -> launcher: [`crate::EvalResult`].
    pub fn eval(&self) -> String {
        self.key("eval")
    }
    /// learner -> actor: policy [`crate::WeightSnapshot`].
    pub fn policy_weights(&self) -> String {
        self.key("weights/policy")
    }
    /// learner -> actor: [`crate::RunControl`].
    pub fn control(&self) -> String {
        self.key("control")
    }
    /// Queryable of one actor: [`crate::GtLogRequest`] -> [`crate::GtLogReply`]
    /// (`actor` is the actor id, or `*`).
    pub fn actor_gt_log(&self, actor: &str) -> String {
        self.key(&format!("actor/{actor}/gt"))
    }
    /// Queryable of the router: [`crate::LabelRequest`] -> [`crate::LabelBatch`].
    pub fn router_label(&self) -> String {
        self.key("router/label")
    }
    /// Queryable of the oracle gateway: [`crate::OracleRequest`] -> [`crate::OracleReply`].
    pub fn oracle_query(&self) -> String {
        self.key("oracle/query")
    }
    /// Queryable of the oracle gateway: [`crate::TruthRequest`] ->
    /// [`crate::TruthReply`] (diagnostics, never charged).
    pub fn oracle_truth(&self) -> String {
        self.key("oracle/truth")
    }
    /// Queryable of every labeller replica: [`crate::TextRequest`] ->
    /// [`crate::TextEmbeddings`].
    pub fn labeller_text(&self) -> String {
        self.key("labeller/text")
    }
    /// router -> learner: [`crate::FrameEmbeddings`].
    pub fn embeddings(&self) -> String {
        self.key("embeddings")
    }
    /// Queryable of one labeller replica: [`crate::FrameJob`] ->
    /// [`crate::FrameEmbeddings`].
    pub fn labeller_embed(&self, instance: &str) -> String {
        self.key(&format!("labeller/{instance}/embed"))
    }
    /// Liveliness token of a labeller replica ready for frame jobs (declared
    /// once its model is loaded and its queryable is up).
    pub fn labeller_ready(&self, instance: &str) -> String {
        self.key(&format!("ready/labeller/{instance}"))
    }
    /// Every ready labeller replica's token.
    pub fn labeller_ready_any(&self) -> String {
        self.key("ready/labeller/*")
    }
    /// The instance named by a liveliness key of [`Keys::alive_any`] or
    /// [`Keys::labeller_ready_any`].
    pub fn instance_of(&self, alive_key: &str) -> Option<String> {
        alive_key.rsplit('/').next().filter(|s| !s.is_empty()).map(str::to_string)
    }
    /// [`crate::Heartbeat`] of one service.
    pub fn status(&self, service: &str) -> String {
        self.key(&format!("status/{service}"))
    }
    /// All heartbeats.
    pub fn status_all(&self) -> String {
        self.key("status/*")
    }
    /// Liveliness token of one service instance.
    pub fn alive(&self, service: &str, instance: &str) -> String {
        self.key(&format!("alive/{service}/{instance}"))
    }
    /// Liveliness tokens of every instance of a service.
    pub fn alive_any(&self, service: &str) -> String {
        self.key(&format!("alive/{service}/*"))
    }
}
