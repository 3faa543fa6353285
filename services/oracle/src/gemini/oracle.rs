//! Gemini as the gateway's oracle, RL-VLM-F's way: given the two segments'
//! frames as PNG ([`crate::frames`] says which, [`crate::render`] draws
//! them), the vision request asks for a comparison against the task's
//! goal, the text request turns it into "0", "1" or "-1". An unsure or unreadable answer is a skipped
//! label (paid, not trained on). Every answer is cached by what was asked
//! before it is used, so no question is paid twice. A per-day quota makes
//! the backend exhausted: it asks nothing more (cached answers still
//! come) and the gateway says so in its replies.

use super::{Attempt, CallError, Client, Pace, Prompts};
use crate::cache::{AnswerCache, CacheKey, Cached};
use crate::limiter::Limiter;
use prometheus::{Counter, HistogramVec, IntCounterVec};
use roved_proto::OracleOutcome;
use roved_runtime::metrics::Metrics;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// What is asked, besides the images.
#[derive(Debug, Clone)]
pub struct Question {
    pub model: String,
    pub prompts: Prompts,
    /// The task's sentence.
    pub goal: String,
}

/// Gemini's series on the gateway's `/metrics`.
#[derive(Clone)]
pub struct GeminiMetrics {
    requests: IntCounterVec,
    seconds: HistogramVec,
    tokens: Counter,
    retries: Counter,
    cache_hits: Counter,
}

impl GeminiMetrics {
    pub fn register(m: &Metrics) -> Self {
        GeminiMetrics {
            requests: m.counter_vec("gemini_requests_total", "Gemini HTTP calls by outcome and status code", &["outcome", "code"]),
            seconds: m.histogram_vec("gemini_request_seconds", "Time of one Gemini HTTP call", &["outcome"], vec![0.1, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0, 60.0]),
            tokens: m.counter("gemini_tokens_total", "Tokens Gemini's replies say they used (usageMetadata.totalTokenCount)"),
            retries: m.counter("gemini_retries_total", "Gemini calls that were retries of an earlier call"),
            cache_hits: m.counter("gemini_cache_hits_total", "Comparisons answered from the answer cache, not asked again"),
        }
    }
}

pub struct GeminiOracle {
    client: Client,
    question: Question,
    cache: Mutex<AnswerCache>,
    /// The comparisons being asked now, one turn per cache key: a second
    /// ask of the same images (another pair with byte-identical frames)
    /// waits for the first and takes its answer from the cache, so it is
    /// not paid twice. An entry lives only while someone holds or awaits
    /// its turn.
    asking: Mutex<HashMap<CacheKey, Asking>>,
    exhausted: AtomicBool,
    metrics: GeminiMetrics,
}

/// The asks of one cache key now: whose turn it is, and how many asks
/// hold a place (the one asking and those waiting).
#[derive(Default)]
struct Asking {
    turn: Arc<tokio::sync::Mutex<()>>,
    places: usize,
}

/// An ask's turn at one cache key, held while the ask is in flight. It
/// holds a place in [`GeminiOracle::asking`] from the moment it waits;
/// dropping it, also when the ask is cancelled while it waits, gives the
/// turn up and removes the entry once no other ask holds a place in it.
struct Turn<'a> {
    oracle: &'a GeminiOracle,
    key: CacheKey,
    held: Option<tokio::sync::OwnedMutexGuard<()>>,
}

impl Turn<'_> {
    /// Waits until no other ask of `key` is in flight.
    async fn take(oracle: &GeminiOracle, key: CacheKey) -> Turn<'_> {
        let lock = {
            let mut asking = oracle.asking();
            let entry = asking.entry(key).or_default();
            entry.places += 1;
            entry.turn.clone()
        };
        // Made before the wait, so that a cancelled wait gives the place up.
        let mut turn = Turn { oracle, key, held: None };
        turn.held = Some(lock.lock_owned().await);
        turn
    }
}

impl Drop for Turn<'_> {
    fn drop(&mut self) {
        self.held.take();
        let mut asking = self.oracle.asking();
        if let Some(entry) = asking.get_mut(&self.key) {
            entry.places -= 1;
            if entry.places == 0 {
                asking.remove(&self.key);
            }
        }
    }
}

/// The limiter and metrics around one comparison's calls.
struct Paced<'a> {
    limiter: &'a Limiter,
    metrics: &'a GeminiMetrics,
    waited: Duration,
    calls: u32,
}

impl Pace for Paced<'_> {
    async fn before_call(&mut self) {
        self.waited += self.limiter.request().await;
    }

    async fn sleep(&mut self, d: Duration) {
        tokio::time::sleep(d).await;
    }

    fn jitter(&mut self) -> f64 {
        rand::random::<f64>()
    }

    fn called(&mut self, a: &Attempt) {
        let code = a.status.map_or_else(|| "none".to_string(), |s| s.to_string());
        self.metrics.requests.with_label_values(&[a.outcome, &code]).inc();
        self.metrics.seconds.with_label_values(&[a.outcome]).observe(a.seconds);
        self.metrics.tokens.inc_by(a.tokens as f64);
        if self.calls > 0 {
            self.metrics.retries.inc();
        }
        self.calls += 1;
        self.limiter.spent_tokens(a.tokens);
    }
}

impl GeminiOracle {
    pub fn new(client: Client, question: Question, cache: AnswerCache, metrics: GeminiMetrics) -> Self {
        GeminiOracle { client, question, cache: Mutex::new(cache), asking: Mutex::default(), exhausted: AtomicBool::new(false), metrics }
    }

    fn asking(&self) -> std::sync::MutexGuard<'_, HashMap<CacheKey, Asking>> {
        self.asking.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Whether a per-day quota stopped the backend.
    pub fn exhausted(&self) -> bool {
        self.exhausted.load(Ordering::SeqCst)
    }

    fn cache(&self) -> std::sync::MutexGuard<'_, AnswerCache> {
        self.cache.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The cache key of a comparison of these two images.
    pub fn key(&self, left_png: &[u8], right_png: &[u8]) -> CacheKey {
        let q = &self.question;
        CacheKey::of(&[
            q.model.as_bytes(),
            q.prompts.version.as_bytes(),
            q.prompts.compare.as_bytes(),
            q.prompts.label.as_bytes(),
            q.goal.as_bytes(),
            left_png,
            right_png,
        ])
    }

    /// Judges the comparison of two PNG frames (left = image 1); returns
    /// the outcome and the time spent waiting on the limits. The same two
    /// images asked twice at once are asked of Gemini once: the second
    /// waits for the first's answer.
    pub async fn judge(&self, images: [&[u8]; 2], limiter: &Limiter) -> (OracleOutcome, Duration) {
        let key = self.key(images[0], images[1]);
        let _turn = Turn::take(self, key).await;
        if let Some(answer) = self.cache().get(&key) {
            self.metrics.cache_hits.inc();
            return (outcome(answer), Duration::ZERO);
        }
        let slot = limiter.slot().await;
        // Checked with the slot held: once the quota is spent, only the
        // comparisons already in flight can meet it.
        if self.exhausted() {
            return (OracleOutcome::Unavailable, slot.waited);
        }
        let mut pace = Paced { limiter, metrics: &self.metrics, waited: slot.waited, calls: 0 };
        let asked = self.ask(key, images[0], images[1], &mut pace).await;
        let waited = pace.waited;
        let answer = match asked {
            Ok((answer, tokens)) => (answer, tokens),
            Err(CallError::Reply(e)) => {
                tracing::warn!(error = %e, "Gemini's reply holds no answer; the label is skipped");
                (Cached::Unsure, 0)
            }
            Err(CallError::QuotaExhausted { quota }) => {
                if !self.exhausted.swap(true, Ordering::SeqCst) {
                    tracing::error!(quota, "Gemini's per-day quota is spent: no more queries; the run goes on with the labels it has");
                }
                return (OracleOutcome::Unavailable, waited);
            }
            Err(e) => {
                tracing::error!(error = %e, "Gemini did not answer; the pair is unavailable (not charged)");
                return (OracleOutcome::Unavailable, waited);
            }
        };
        if let Err(e) = self.cache().put(key, answer.0, answer.1) {
            // Not stored, not used: it is not charged, and asked again later.
            tracing::error!(error = %e, "cannot store Gemini's answer; the pair is unavailable");
            return (OracleOutcome::Unavailable, waited);
        }
        (outcome(answer.0), waited)
    }

    /// The two steps of one comparison: the answer and the tokens used.
    /// The first step's text is cached before the second is asked, and
    /// taken from the cache when a crash came between them.
    async fn ask(&self, key: CacheKey, left: &[u8], right: &[u8], pace: &mut Paced<'_>) -> Result<(Cached, u64), CallError> {
        let q = &self.question;
        let cached = self.cache().comparison(&key).map(str::to_string);
        let (comparison, mut tokens) = match cached {
            Some(text) => (text, 0),
            None => {
                let c = self.client.generate(&q.prompts.vision_request(&q.goal, left, right), pace).await?;
                if let Err(e) = self.cache().put_comparison(key, &c.text, c.tokens) {
                    tracing::warn!(error = %e, "cannot store the first step of a comparison");
                }
                (c.text, c.tokens)
            }
        };
        let label = self.client.generate(&q.prompts.label_request(&q.goal, &comparison), pace).await?;
        tokens += label.tokens;
        let answer = super::read_label(&label.text).map_or(Cached::Unsure, Cached::Prefer);
        Ok((answer, tokens))
    }
}

fn outcome(answer: Cached) -> OracleOutcome {
    match answer {
        Cached::Prefer(p) => OracleOutcome::Answered(p),
        Cached::Unsure => OracleOutcome::Skipped,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gemini::{ApiKey, RetryPolicy};
    use roved_gemini_standin::{Canned, StandIn};
    use roved_proto::Preference;
    use roved_runtime::config::GeminiConfig;

    fn cache_path(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("roved-gemini-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d.join("cache.jsonl")
    }

    fn oracle(s: &StandIn, cache: &std::path::Path) -> GeminiOracle {
        let retry = RetryPolicy { attempts: 3, backoff: Duration::from_millis(10), max_backoff: Duration::from_millis(20) };
        let client = Client::new(&s.base, "gemini-test", ApiKey::new("k"), Duration::from_secs(5), retry);
        let question = Question { model: "gemini-test".into(), prompts: (&GeminiConfig::default()).into(), goal: "close the drawer".into() };
        GeminiOracle::new(client, question, AnswerCache::open(cache).unwrap(), GeminiMetrics::register(&Metrics::new("oracle")))
    }

    fn judge(o: &GeminiOracle, images: [&[u8]; 2]) -> OracleOutcome {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
        rt.block_on(o.judge(images, &Limiter::new(0, 0, 2))).0
    }

    #[test]
    fn a_comparison_takes_two_calls_and_its_answer_is_never_paid_again_also_after_a_restart() {
        let s = StandIn::start(vec![Canned::text("Image 2 shows the drawer closed."), Canned::text("1")]);
        let path = cache_path("twice");
        let o = oracle(&s, &path);
        assert_eq!(judge(&o, [b"png-a", b"png-b"]), OracleOutcome::Answered(Preference::Right));
        assert_eq!(judge(&o, [b"png-a", b"png-b"]), OracleOutcome::Answered(Preference::Right), "from the cache");
        let restarted = oracle(&s, &path);
        assert_eq!(judge(&restarted, [b"png-a", b"png-b"]), OracleOutcome::Answered(Preference::Right), "from the cache on disk");
        let seen = s.seen.lock().unwrap();
        assert_eq!(seen.len(), 2, "one vision and one text call in all");
        assert_eq!(seen[0].images().len(), 2);
        assert!(seen[1].text().contains("Image 2 shows the drawer closed.") && seen[1].images().is_empty(), "the second step quotes the first");
    }

    #[test]
    fn a_comparison_cut_between_its_two_steps_asks_only_the_second_again() {
        let s = StandIn::start(vec![Canned::text("Image 1 is closer."), Canned::new(400, "{}"), Canned::text("0")]);
        let path = cache_path("between");
        assert_eq!(judge(&oracle(&s, &path), [b"a", b"b"]), OracleOutcome::Unavailable, "the second step failed");
        assert_eq!(judge(&oracle(&s, &path), [b"a", b"b"]), OracleOutcome::Answered(Preference::Left), "after a restart");
        let seen = s.seen.lock().unwrap();
        assert_eq!(seen.iter().filter(|r| !r.images().is_empty()).count(), 1, "one vision request in all");
        assert!(seen[2].text().contains("Image 1 is closer."));
    }

    #[test]
    fn the_same_images_asked_twice_at_once_are_paid_once_and_an_ask_cancelled_while_it_waits_leaves_nothing_behind() {
        let slow = Duration::from_millis(300);
        let s = StandIn::start(vec![
            Canned::text("Image 2 shows the drawer closed.").slow(slow),
            Canned::text("1"),
            Canned::text("Image 1.").slow(slow),
            Canned::text("0"),
        ]);
        let o = oracle(&s, &cache_path("at-once"));
        let limiter = Limiter::new(0, 0, 4);
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
        let (a, b) = rt.block_on(async { tokio::join!(o.judge([b"png-a", b"png-b"], &limiter), o.judge([b"png-a", b"png-b"], &limiter)) });
        assert_eq!((a.0, b.0), (OracleOutcome::Answered(Preference::Right), OracleOutcome::Answered(Preference::Right)));
        assert_eq!(s.seen.lock().unwrap().len(), 2, "one vision and one text call for both asks");
        assert!(o.asking().is_empty(), "no ask is in flight");

        rt.block_on(async {
            let mut first = std::pin::pin!(o.judge([b"png-c", b"png-d"], &limiter));
            assert!(tokio::time::timeout(Duration::from_millis(50), &mut first).await.is_err(), "the vision call is slow");
            let waiting = tokio::time::timeout(Duration::from_millis(20), o.judge([b"png-c", b"png-d"], &limiter)).await;
            assert!(waiting.is_err(), "the second ask waits for the first");
            assert_eq!(o.asking().get(&o.key(b"png-c", b"png-d")).map(|e| e.places), Some(1), "the cancelled ask gave its place up");
            assert_eq!(first.await.0, OracleOutcome::Answered(Preference::Left));
        });
        assert!(o.asking().is_empty());
        assert_eq!(s.seen.lock().unwrap().len(), 4);
    }

    #[test]
    fn an_unsure_or_unreadable_answer_is_a_skipped_label_paid_once() {
        let blocked = r#"{"promptFeedback":{"blockReason":"SAFETY"}}"#;
        let s = StandIn::start(vec![Canned::text("Hard to say."), Canned::text("-1"), Canned::new(200, blocked), Canned::text("ok"), Canned::text("both")]);
        let o = oracle(&s, &cache_path("unsure"));
        assert_eq!(judge(&o, [b"a", b"b"]), OracleOutcome::Skipped, "-1: cannot tell");
        assert_eq!(judge(&o, [b"c", b"d"]), OracleOutcome::Skipped, "a blocked prompt");
        assert_eq!(judge(&o, [b"e", b"f"]), OracleOutcome::Skipped, "an answer that is no label");
        assert_eq!(judge(&o, [b"a", b"b"]), OracleOutcome::Skipped);
        assert_eq!(s.seen.lock().unwrap().len(), 5, "the repeat was not asked");
    }

    #[test]
    fn a_spent_daily_quota_exhausts_the_backend_which_asks_nothing_more_but_still_answers_from_its_cache() {
        let s = StandIn::start(vec![Canned::text("Image 1."), Canned::text("0"), Canned::quota_per_day()]);
        let o = oracle(&s, &cache_path("quota"));
        assert_eq!(judge(&o, [b"a", b"b"]), OracleOutcome::Answered(Preference::Left));
        assert!(!o.exhausted());
        assert_eq!(judge(&o, [b"c", b"d"]), OracleOutcome::Unavailable, "not charged");
        assert!(o.exhausted());
        assert_eq!(judge(&o, [b"e", b"f"]), OracleOutcome::Unavailable);
        assert_eq!(judge(&o, [b"a", b"b"]), OracleOutcome::Answered(Preference::Left), "a cached answer still comes");
        assert_eq!(s.seen.lock().unwrap().len(), 3, "nothing asked after the quota");
    }

    #[test]
    fn a_refused_or_failed_call_is_unavailable_and_asked_again_next_time() {
        let bad = r#"{"error":{"code":400,"message":"Request contains an invalid argument.","status":"INVALID_ARGUMENT"}}"#;
        let s = StandIn::start(vec![
            Canned::new(400, bad),
            Canned::new(500, "{}"),
            Canned::new(503, "{}"),
            Canned::new(504, "{}"),
            Canned::text("Image 2."),
            Canned::text("1"),
        ]);
        let o = oracle(&s, &cache_path("refused"));
        assert_eq!(judge(&o, [b"a", b"b"]), OracleOutcome::Unavailable, "400 fails at once");
        assert_eq!(judge(&o, [b"a", b"b"]), OracleOutcome::Unavailable, "three 5xx spend the attempts");
        assert_eq!(judge(&o, [b"a", b"b"]), OracleOutcome::Answered(Preference::Right), "nothing of the failures was cached");
        assert!(!o.exhausted());
    }

    #[test]
    fn the_cache_key_covers_the_model_the_prompts_the_goal_and_both_images_in_order() {
        let s = StandIn::start(vec![]);
        let o = oracle(&s, &cache_path("key"));
        let k = o.key(b"a", b"b");
        assert_ne!(k, o.key(b"b", b"a"), "the order of the images matters");
        let mut other = oracle(&s, &cache_path("key2"));
        other.question.prompts.version = "roved-compare-2".into();
        assert_ne!(k, other.key(b"a", b"b"));
        other.question = o.question.clone();
        other.question.prompts.label.push('.');
        assert_ne!(k, other.key(b"a", b"b"), "a prompt changed without a new version");
        other.question = o.question.clone();
        other.question.goal = "open the drawer".into();
        assert_ne!(k, other.key(b"a", b"b"));
        other.question = o.question.clone();
        assert_eq!(k, other.key(b"a", b"b"));
    }

    /// The gateway's own cost per Gemini query (BENCHMARKS.md): a cache
    /// miss (both calls to a stand-in that answers at once, the first step
    /// and the answer synced to the cache) and a cache hit (hashing the two
    /// frames, the lookup), on two 224 x 224 PNG frames.
    /// `cargo test --workspace --release --lib bench_gateway_overhead -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn bench_gateway_overhead_per_query() {
        let n = 200;
        // Noise in the low bits over a smooth image: about as large as a
        // rendered Meta-World frame's PNG.
        let frame = |k: u32| {
            let data = (0..224 * 224 * 3).map(|i: u32| ((i / 672 + k) as u8 & 0xf0) | (rand::random::<u8>() & 0x0f)).collect();
            crate::render::png(&crate::render::Rgb { width: 224, height: 224, data }).unwrap()
        };
        let frames: Vec<Vec<u8>> = (0..2 * n as u32).map(frame).collect();
        let script = (0..n).flat_map(|_| [Canned::text("Image 2 is closer."), Canned::text("1")]).collect();
        let s = StandIn::start(script);
        let o = oracle(&s, &cache_path("bench"));
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
        let limiter = Limiter::new(0, 0, 4);
        let time = |i: usize| {
            let t = std::time::Instant::now();
            let (outcome, _) = rt.block_on(o.judge([&frames[2 * i], &frames[2 * i + 1]], &limiter));
            assert_eq!(outcome, OracleOutcome::Answered(Preference::Right));
            t.elapsed().as_secs_f64() * 1e3
        };
        let median = |mut v: Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let miss = median((0..n).map(time).collect());
        let hit = median((0..n).map(time).collect());
        println!(
            "PNG frame {} bytes; per query: cache miss {miss:.2} ms (two calls to the stand-in, two synced cache lines), cache hit {hit:.3} ms",
            frames[0].len()
        );
    }
}
