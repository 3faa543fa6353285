//! Gemini's REST format, for the gateway's Gemini backend: the two
//! `generateContent` requests of a comparison (RL-VLM-F's two steps: the
//! two images and the task goal, asking for a comparison; then the
//! comparison, asking for "0", "1" or "-1"), reading a reply's text and
//! token counts, the label in that text, and what an error reply means
//! for the caller (wait and retry, stop for the day, retry with backoff,
//! or fail with the API's message).
//!
//! Endpoint: `POST {base}/v1beta/models/{model}:generateContent` with the
//! key in the `x-goog-api-key` header, never in the URL.

use base64::Engine as _;
use roved_proto::Preference;
use serde_json::{json, Value};
use std::sync::Arc;
use std::time::Duration;

/// The prompts of a comparison, as the config gives them: `{goal}` in
/// either stands for the task's sentence, `{comparison}` in the second for
/// the first step's answer. `version` names them; it is part of every
/// cached answer's key (with the prompts' text), so that a changed prompt
/// never reuses answers to the old one.
#[derive(Debug, Clone, PartialEq)]
pub struct Prompts {
    pub version: String,
    pub compare: String,
    pub label: String,
}

impl From<&roved_runtime::config::GeminiConfig> for Prompts {
    fn from(g: &roved_runtime::config::GeminiConfig) -> Self {
        Prompts { version: g.prompt_version.clone(), compare: g.compare_prompt.clone(), label: g.label_prompt.clone() }
    }
}

impl Prompts {
    pub fn compare(&self, goal: &str) -> String {
        self.compare.replace("{goal}", goal)
    }

    pub fn label(&self, goal: &str, comparison: &str) -> String {
        self.label.replace("{goal}", goal).replace("{comparison}", comparison)
    }

    /// The vision request: the first prompt and the two PNG images.
    pub fn vision_request(&self, goal: &str, image_1_png: &[u8], image_2_png: &[u8]) -> Value {
        let image = |png: &[u8]| json!({"inline_data": {"mime_type": "image/png", "data": base64::engine::general_purpose::STANDARD.encode(png)}});
        json!({
            "contents": [{"role": "user", "parts": [
                {"text": "Image 1:"}, image(image_1_png),
                {"text": "Image 2:"}, image(image_2_png),
                {"text": self.compare(goal)},
            ]}],
            "generationConfig": {"temperature": 0.0},
        })
    }

    /// The text request of the second step.
    pub fn label_request(&self, goal: &str, comparison: &str) -> Value {
        json!({
            "contents": [{"role": "user", "parts": [{"text": self.label(goal, comparison)}]}],
            "generationConfig": {"temperature": 0.0, "maxOutputTokens": 8},
        })
    }
}

/// A successful reply, read.
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    pub text: String,
    /// `usageMetadata.totalTokenCount` (0 when absent).
    pub tokens: u64,
}

/// Why a 200 reply holds no usable text.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReplyError {
    #[error("the prompt was blocked ({0})")]
    Blocked(String),
    #[error("no text in the reply (finish reason {0})")]
    NoText(String),
    #[error("not a generateContent reply: {0}")]
    Malformed(String),
}

/// Reads a `generateContent` reply body.
pub fn read_reply(body: &str) -> Result<Reply, ReplyError> {
    let v: Value = serde_json::from_str(body).map_err(|e| ReplyError::Malformed(e.to_string()))?;
    let tokens = v["usageMetadata"]["totalTokenCount"].as_u64().unwrap_or(0);
    if let Some(reason) = v["promptFeedback"]["blockReason"].as_str() {
        return Err(ReplyError::Blocked(reason.to_string()));
    }
    let Some(candidate) = v["candidates"].as_array().and_then(|c| c.first()) else {
        return Err(ReplyError::Malformed("no candidates".into()));
    };
    let text: String = candidate["content"]["parts"].as_array().into_iter().flatten().filter_map(|p| p["text"].as_str()).collect();
    if text.trim().is_empty() {
        return Err(ReplyError::NoText(candidate["finishReason"].as_str().unwrap_or("none").to_string()));
    }
    Ok(Reply { text, tokens })
}

/// The label in the second step's answer: "0" is image 1 (the left
/// segment), "1" image 2, "-1" cannot tell (`None`), as is anything else
/// (an answer naming both, neither, or something other than a label).
pub fn read_label(text: &str) -> Option<Preference> {
    let words: Vec<&str> = text.split(|c: char| !(c.is_ascii_digit() || c == '-')).filter(|w| !w.is_empty()).collect();
    match words.as_slice() {
        ["0"] => Some(Preference::Left),
        ["1"] => Some(Preference::Right),
        _ => None,
    }
}

/// What an error reply means for the caller.
#[derive(Debug, Clone, PartialEq)]
pub enum ApiError {
    /// 429 within a per-minute quota: wait this long (RetryInfo, or a
    /// default when the body gives none), then retry.
    RateLimited { retry_after: Duration },
    /// 429 of a per-day quota (QuotaFailure): stop asking until tomorrow.
    QuotaExhausted { quota: String },
    /// 500, 503, 504: retry with backoff and jitter.
    Transient { status: u16, message: String },
    /// 400, 403, 404 and anything else: fail at once with the message.
    Fatal { status: u16, message: String },
}

/// The wait after a 429 whose body names none.
pub const DEFAULT_RETRY: Duration = Duration::from_secs(30);

/// Classifies an HTTP error reply (`status`, its body).
pub fn read_error(status: u16, body: &str) -> ApiError {
    let v: Value = serde_json::from_str(body).unwrap_or(Value::Null);
    let message = v["error"]["message"].as_str().map(str::to_string).unwrap_or_else(|| body.chars().take(200).collect());
    let details = v["error"]["details"].as_array().cloned().unwrap_or_default();
    let of_type = |t: &str| details.iter().find(|d| d["@type"].as_str().is_some_and(|x| x.ends_with(t))).cloned();
    match status {
        429 => {
            let per_day = of_type("google.rpc.QuotaFailure").and_then(|q| {
                q["violations"].as_array().into_iter().flatten().filter_map(|v| v["quotaId"].as_str()).find(|id| id.contains("PerDay")).map(str::to_string)
            });
            match per_day {
                Some(quota) => ApiError::QuotaExhausted { quota },
                None => {
                    let retry_after = of_type("google.rpc.RetryInfo").and_then(|r| r["retryDelay"].as_str().and_then(parse_delay)).unwrap_or(DEFAULT_RETRY);
                    ApiError::RateLimited { retry_after }
                }
            }
        }
        500 | 503 | 504 => ApiError::Transient { status, message },
        _ => ApiError::Fatal { status, message },
    }
}

/// A protobuf `Duration` in JSON ("36s", "1.5s", "0.250s"); at most a day.
pub fn parse_delay(s: &str) -> Option<Duration> {
    let secs: f64 = s.trim().strip_suffix('s')?.parse().ok()?;
    (secs.is_finite() && (0.0..=86_400.0).contains(&secs)).then(|| Duration::from_secs_f64(secs))
}

/// The API key, read from the environment only; it never appears in a
/// `Debug` print, an error message, a log or a file.
#[derive(Clone)]
pub struct ApiKey(String);

impl std::fmt::Debug for ApiKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ApiKey(..)")
    }
}

/// The environment variable the key is read from.
pub use roved_runtime::config::GEMINI_KEY_VAR as KEY_VAR;

impl ApiKey {
    /// The key in [`KEY_VAR`] of `env`.
    pub fn from_env(env: &dyn Fn(&str) -> Option<String>) -> Result<ApiKey, String> {
        roved_runtime::config::gemini_key(env).map(ApiKey)
    }

    /// A key given directly (tests against the stand-in server).
    pub fn new(key: &str) -> ApiKey {
        ApiKey(key.to_string())
    }
}

/// How often and how long to retry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RetryPolicy {
    /// Calls in all for one request, the first included.
    pub attempts: u32,
    /// Backoff before the second call after a transient failure; doubled
    /// each time, up to `max_backoff`, times a jitter in [0.5, 1).
    pub backoff: Duration,
    pub max_backoff: Duration,
}

impl Default for RetryPolicy {
    fn default() -> Self {
        RetryPolicy { attempts: 5, backoff: Duration::from_secs(1), max_backoff: Duration::from_secs(32) }
    }
}

/// Why a request got no reply.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CallError {
    #[error("Gemini's per-day quota {quota} is spent")]
    QuotaExhausted { quota: String },
    #[error("Gemini refused the request (HTTP {status}): {message}")]
    Fatal { status: u16, message: String },
    #[error("no reply after {attempts} calls; last: {last}")]
    GaveUp { attempts: u32, last: String },
    #[error(transparent)]
    Reply(#[from] ReplyError),
}

/// A `generateContent` client for one model: each HTTP call runs on a
/// blocking thread; [`Client::generate`] retries as Gemini's errors ask.
#[derive(Clone)]
pub struct Client {
    url: String,
    key: ApiKey,
    agent: ureq::Agent,
    retry: RetryPolicy,
}

impl Client {
    /// `base` is e.g. `https://generativelanguage.googleapis.com`; each call
    /// gives up after `timeout`.
    pub fn new(base: &str, model: &str, key: ApiKey, timeout: Duration, retry: RetryPolicy) -> Client {
        let tls = ureq::tls::TlsConfig::builder().provider(ureq::tls::TlsProvider::NativeTls).build();
        let agent = ureq::Agent::config_builder().timeout_global(Some(timeout)).http_status_as_error(false).tls_config(tls).build().into();
        Client { url: format!("{}/v1beta/models/{model}:generateContent", base.trim_end_matches('/')), key, agent, retry }
    }

    /// One call: the reply, or what went wrong (an API error, or a
    /// transport failure such as a timeout, which is transient), and the
    /// HTTP status (none on a transport failure).
    fn call_once(&self, body: &str) -> (Option<u16>, Result<Reply, Failure>) {
        let sent = self.agent.post(&self.url).header("x-goog-api-key", &self.key.0).header("content-type", "application/json").send(body);
        let mut response = match sent {
            Ok(r) => r,
            Err(e) => return (None, Err(Failure::Transport(e.to_string()))),
        };
        let status = response.status().as_u16();
        let text = match response.body_mut().read_to_string() {
            Ok(t) => t,
            Err(e) => return (Some(status), Err(Failure::Transport(e.to_string()))),
        };
        let r = if status == 200 { read_reply(&text).map_err(Failure::Reply) } else { Err(Failure::Api(read_error(status, &text))) };
        (Some(status), r)
    }

    /// Calls until a reply, a per-day quota, a fatal error, an unreadable
    /// reply or the last attempt: a 429 waits its `retryDelay`, a 5xx or a
    /// transport failure backs off with jitter. Every call, retries
    /// included, first waits for `pace`'s limits.
    pub async fn generate(&self, body: &Value, pace: &mut impl Pace) -> Result<Reply, CallError> {
        let body = Arc::new(body.to_string());
        let mut backoff = self.retry.backoff;
        let mut last = String::new();
        for attempt in 1..=self.retry.attempts.max(1) {
            pace.before_call().await;
            let (client, body) = (self.clone(), body.clone());
            let t0 = std::time::Instant::now();
            let (status, result) = tokio::task::spawn_blocking(move || client.call_once(&body))
                .await
                .unwrap_or_else(|e| (None, Err(Failure::Transport(format!("the call's thread failed: {e}")))));
            pace.called(&Attempt {
                status,
                outcome: outcome_of(&result),
                seconds: t0.elapsed().as_secs_f64(),
                tokens: result.as_ref().map_or(0, |r| r.tokens),
            });
            let wait = match result {
                Ok(reply) => return Ok(reply),
                Err(Failure::Reply(e)) => return Err(CallError::Reply(e)),
                Err(Failure::Api(ApiError::QuotaExhausted { quota })) => return Err(CallError::QuotaExhausted { quota }),
                Err(Failure::Api(ApiError::Fatal { status, message })) => return Err(CallError::Fatal { status, message }),
                Err(Failure::Api(ApiError::RateLimited { retry_after })) => {
                    last = format!("HTTP 429, retry after {retry_after:?}");
                    retry_after
                }
                Err(Failure::Api(ApiError::Transient { status, message })) => {
                    last = format!("HTTP {status}: {message}");
                    backoff_with_jitter(&mut backoff, self.retry.max_backoff, pace.jitter())
                }
                Err(Failure::Transport(e)) => {
                    last = e;
                    backoff_with_jitter(&mut backoff, self.retry.max_backoff, pace.jitter())
                }
            };
            if attempt < self.retry.attempts {
                pace.sleep(wait).await;
            }
        }
        Err(CallError::GaveUp { attempts: self.retry.attempts, last })
    }
}

/// What [`Client::generate`] needs from its caller: the limits to wait for
/// before each call, the waiting itself, a jitter in [0, 1), and a record
/// of each call (for metrics). Tests record instead of sleeping.
pub trait Pace {
    fn before_call(&mut self) -> impl std::future::Future<Output = ()> + Send;
    fn sleep(&mut self, d: Duration) -> impl std::future::Future<Output = ()> + Send;
    fn jitter(&mut self) -> f64;
    fn called(&mut self, attempt: &Attempt);
}

/// One HTTP call, as metrics count it.
#[derive(Debug, Clone, PartialEq)]
pub struct Attempt {
    /// The HTTP status; none when no reply came (timeout, refused).
    pub status: Option<u16>,
    /// ok, rate_limited, quota_exhausted, transient, fatal, unreadable,
    /// transport.
    pub outcome: &'static str,
    pub seconds: f64,
    pub tokens: u64,
}

fn outcome_of(r: &Result<Reply, Failure>) -> &'static str {
    match r {
        Ok(_) => "ok",
        Err(Failure::Reply(_)) => "unreadable",
        Err(Failure::Api(ApiError::RateLimited { .. })) => "rate_limited",
        Err(Failure::Api(ApiError::QuotaExhausted { .. })) => "quota_exhausted",
        Err(Failure::Api(ApiError::Transient { .. })) => "transient",
        Err(Failure::Api(ApiError::Fatal { .. })) => "fatal",
        Err(Failure::Transport(_)) => "transport",
    }
}

enum Failure {
    Api(ApiError),
    Reply(ReplyError),
    Transport(String),
}

/// This wait (`backoff` times a jitter in [0.5, 1)), and doubles `backoff`
/// up to `max`.
fn backoff_with_jitter(backoff: &mut Duration, max: Duration, unit: f64) -> Duration {
    let wait = backoff.mul_f64(0.5 + 0.5 * unit.clamp(0.0, 1.0));
    *backoff = (*backoff * 2).min(max);
    wait
}

pub mod oracle;

#[cfg(test)]
mod tests {
    use super::*;
    use roved_gemini_standin::{Canned, StandIn};

    fn client(base: &str, attempts: u32, timeout: Duration) -> Client {
        Client::new(
            base,
            "gemini-test",
            ApiKey::new("k-123-secret"),
            timeout,
            RetryPolicy { attempts, backoff: Duration::from_secs(1), max_backoff: Duration::from_secs(4) },
        )
    }

    /// Calls `c` once with a label request, recording the waits.
    /// Records the waits instead of sleeping; jitter 0.
    #[derive(Default)]
    struct Recorded {
        waits: Vec<Duration>,
        calls: Vec<Attempt>,
    }

    impl Pace for Recorded {
        async fn before_call(&mut self) {}
        async fn sleep(&mut self, d: Duration) {
            self.waits.push(d);
        }
        fn jitter(&mut self) -> f64 {
            0.0
        }
        fn called(&mut self, attempt: &Attempt) {
            self.calls.push(attempt.clone());
        }
    }

    fn generate(c: &Client) -> (Result<Reply, CallError>, Vec<Duration>) {
        let (r, rec) = generate_recorded(c);
        (r, rec.waits)
    }

    fn generate_recorded(c: &Client) -> (Result<Reply, CallError>, Recorded) {
        let mut rec = Recorded::default();
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        let r = rt.block_on(c.generate(&Prompts::from(&roved_runtime::config::GeminiConfig::default()).label_request("close the drawer", "image 2"), &mut rec));
        (r, rec)
    }

    #[test]
    fn a_call_goes_to_the_models_endpoint_with_the_key_in_a_header_only() {
        let s = StandIn::start(vec![Canned::text("1")]);
        let (r, waits) = generate(&client(&s.base, 3, Duration::from_secs(5)));
        assert_eq!(r.unwrap().text, "1");
        assert!(waits.is_empty());
        let seen = s.seen.lock().unwrap();
        assert_eq!(seen[0].request_line, "POST /v1beta/models/gemini-test:generateContent HTTP/1.1");
        assert_eq!(seen[0].api_key.as_deref(), Some("k-123-secret"));
        assert!(seen[0].body.contains("close the drawer") && !seen[0].body.contains("k-123"));
    }

    #[test]
    fn a_429_waits_its_retry_delay_and_5xx_back_off_until_a_reply() {
        let retry = r#"{"error":{"code":429,"status":"RESOURCE_EXHAUSTED","message":"slow down","details":[{"@type":"type.googleapis.com/google.rpc.RetryInfo","retryDelay":"7s"}]}}"#;
        let s = StandIn::start(vec![Canned::new(429, retry), Canned::new(503, "{}"), Canned::new(500, "{}"), Canned::text("0")]);
        let (r, rec) = generate_recorded(&client(&s.base, 5, Duration::from_secs(5)));
        let waits = rec.waits;
        assert_eq!(read_label(&r.unwrap().text), Some(Preference::Left));
        let outcomes: Vec<_> = rec.calls.iter().map(|a| (a.status, a.outcome)).collect();
        assert_eq!(outcomes, vec![(Some(429), "rate_limited"), (Some(503), "transient"), (Some(500), "transient"), (Some(200), "ok")]);
        assert_eq!(rec.calls[3].tokens, 12);
        // 7 s as asked, then 1 s and 2 s of backoff (jitter 0: half of them).
        assert_eq!(waits, vec![Duration::from_secs(7), Duration::from_millis(500), Duration::from_secs(1)]);
        assert_eq!(s.seen.lock().unwrap().len(), 4);
    }

    #[test]
    fn a_per_day_quota_or_a_fatal_error_stops_at_once_without_the_key_in_the_message() {
        let day = r#"{"error":{"code":429,"status":"RESOURCE_EXHAUSTED","message":"quota","details":[{"@type":"type.googleapis.com/google.rpc.QuotaFailure","violations":[{"quotaId":"GenerateRequestsPerDayPerProjectPerModel"}]}]}}"#;
        let s = StandIn::start(vec![Canned::new(429, day)]);
        let (r, waits) = generate(&client(&s.base, 5, Duration::from_secs(5)));
        assert_eq!(r, Err(CallError::QuotaExhausted { quota: "GenerateRequestsPerDayPerProjectPerModel".into() }));
        assert!(waits.is_empty() && s.seen.lock().unwrap().len() == 1);

        let s = StandIn::start(vec![Canned::new(
            400,
            r#"{"error":{"code":400,"message":"API key not valid. Please pass a valid API key.","status":"INVALID_ARGUMENT"}}"#,
        )]);
        let (r, _) = generate(&client(&s.base, 5, Duration::from_secs(5)));
        let e = r.unwrap_err();
        assert_eq!(e, CallError::Fatal { status: 400, message: "API key not valid. Please pass a valid API key.".into() });
        assert!(!e.to_string().contains("k-123") && !format!("{:?}", ApiKey::new("k-123")).contains("k-123"));
    }

    #[test]
    fn a_malformed_reply_is_not_retried_and_a_slow_one_times_out_until_the_attempts_are_spent() {
        let s = StandIn::start(vec![Canned::new(200, "{not json")]);
        let (r, _) = generate(&client(&s.base, 5, Duration::from_secs(5)));
        assert!(matches!(r, Err(CallError::Reply(ReplyError::Malformed(_)))));
        assert_eq!(s.seen.lock().unwrap().len(), 1);

        let slow = Canned::text("1").slow(Duration::from_millis(1500));
        let s = StandIn::start(vec![slow.clone(), slow]);
        let (r, waits) = generate(&client(&s.base, 2, Duration::from_millis(300)));
        assert!(matches!(r, Err(CallError::GaveUp { attempts: 2, .. })), "{r:?}");
        assert_eq!(waits, vec![Duration::from_millis(500)]);
    }

    #[test]
    fn the_key_comes_from_the_environment_only() {
        assert!(ApiKey::from_env(&|_| None).unwrap_err().contains(KEY_VAR));
        assert!(ApiKey::from_env(&|_| Some("  ".into())).is_err());
        let k = ApiKey::from_env(&|v| (v == KEY_VAR).then(|| "abc".to_string())).unwrap();
        assert_eq!(format!("{k:?}"), "ApiKey(..)");
    }

    #[test]
    fn the_vision_request_holds_both_images_in_order_and_the_goal() {
        let p = Prompts::from(&roved_runtime::config::GeminiConfig::default());
        let r = p.vision_request("close the drawer", b"\x89PNG one", b"\x89PNG two");
        let parts = r["contents"][0]["parts"].as_array().unwrap();
        assert_eq!(parts.len(), 5);
        assert_eq!(parts[1]["inline_data"]["mime_type"], "image/png");
        assert_eq!(parts[1]["inline_data"]["data"], base64::engine::general_purpose::STANDARD.encode(b"\x89PNG one"));
        assert_eq!(parts[3]["inline_data"]["data"], base64::engine::general_purpose::STANDARD.encode(b"\x89PNG two"));
        assert!(parts[4]["text"].as_str().unwrap().contains("close the drawer"));
        let l = p.label_request("close the drawer", "image 2 is closer");
        let text = l["contents"][0]["parts"][0]["text"].as_str().unwrap();
        assert!(text.contains("image 2 is closer") && text.contains("-1"), "{text}");
    }

    #[test]
    fn a_reply_gives_its_text_and_tokens_or_says_why_not() {
        let ok = r#"{"candidates":[{"content":{"parts":[{"text":"Image 2 "},{"text":"is closer."}],"role":"model"},"finishReason":"STOP"}],
                    "usageMetadata":{"promptTokenCount":600,"candidatesTokenCount":12,"totalTokenCount":612}}"#;
        assert_eq!(read_reply(ok), Ok(Reply { text: "Image 2 is closer.".into(), tokens: 612 }));
        let blocked = r#"{"promptFeedback":{"blockReason":"SAFETY"},"usageMetadata":{"totalTokenCount":5}}"#;
        assert_eq!(read_reply(blocked), Err(ReplyError::Blocked("SAFETY".into())));
        let empty = r#"{"candidates":[{"content":{"parts":[]},"finishReason":"MAX_TOKENS"}]}"#;
        assert_eq!(read_reply(empty), Err(ReplyError::NoText("MAX_TOKENS".into())));
        assert!(matches!(read_reply(r#"{"candidates":[]}"#), Err(ReplyError::Malformed(_))));
        assert!(matches!(read_reply("<html>502</html>"), Err(ReplyError::Malformed(_))));
        assert!(matches!(read_reply(r#"{"candidates":"x"}"#), Err(ReplyError::Malformed(_))));
    }

    #[test]
    fn only_a_single_clear_label_counts() {
        for (text, want) in [
            ("0", Some(Preference::Left)),
            ("1", Some(Preference::Right)),
            (" 1\n", Some(Preference::Right)),
            ("**1**", Some(Preference::Right)),
            ("Answer: 0.", Some(Preference::Left)),
            ("-1", None),
            ("0 or 1", None),
            ("", None),
            ("image two", None),
            ("10", None),
            ("2", None),
            ("--1", None),
        ] {
            assert_eq!(read_label(text), want, "{text:?}");
        }
    }

    #[test]
    fn errors_say_whether_to_wait_stop_retry_or_fail() {
        let minute = r#"{"error":{"code":429,"message":"Resource has been exhausted","status":"RESOURCE_EXHAUSTED","details":[
            {"@type":"type.googleapis.com/google.rpc.QuotaFailure","violations":[{"quotaMetric":"generativelanguage.googleapis.com/generate_content_free_tier_requests","quotaId":"GenerateRequestsPerMinutePerProjectPerModel-FreeTier"}]},
            {"@type":"type.googleapis.com/google.rpc.RetryInfo","retryDelay":"36s"}]}}"#;
        assert_eq!(read_error(429, minute), ApiError::RateLimited { retry_after: Duration::from_secs(36) });
        let day = minute.replace("PerMinute", "PerDay");
        assert_eq!(read_error(429, &day), ApiError::QuotaExhausted { quota: "GenerateRequestsPerDayPerProjectPerModel-FreeTier".into() });
        assert_eq!(read_error(429, "not json"), ApiError::RateLimited { retry_after: DEFAULT_RETRY });
        assert!(
            matches!(read_error(503, r#"{"error":{"code":503,"message":"overloaded"}}"#), ApiError::Transient { status: 503, message } if message == "overloaded")
        );
        assert!(
            matches!(read_error(400, r#"{"error":{"code":400,"message":"API key not valid"}}"#), ApiError::Fatal { status: 400, message } if message == "API key not valid")
        );
        assert!(matches!(read_error(404, "gone"), ApiError::Fatal { status: 404, message } if message == "gone"));
    }

    #[test]
    fn retry_delays_are_protobuf_durations_within_a_day() {
        assert_eq!(parse_delay("36s"), Some(Duration::from_secs(36)));
        assert_eq!(parse_delay("1.5s"), Some(Duration::from_millis(1500)));
        assert_eq!(parse_delay("0.250s"), Some(Duration::from_millis(250)));
        for bad in ["36", "s", "-1s", "1e9s", "NaNs", "infs", "1m"] {
            assert_eq!(parse_delay(bad), None, "{bad}");
        }
    }
}
