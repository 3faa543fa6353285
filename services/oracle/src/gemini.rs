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
use std::time::Duration;

/// The version of the prompts below; part of every cached answer's key,
/// so that changing a prompt never reuses answers to the old one.
pub const PROMPT_VERSION: &str = "roved-compare-1";

/// The first step: what the two images show, against the goal.
pub fn compare_prompt(goal: &str) -> String {
    format!(
        "You see two images of a robot arm at work. Image 1 comes first, image 2 second.\n\
         The robot's goal is: {goal}\n\
         Describe what each image shows about progress towards that goal, then say which image \
         shows more progress, or that you cannot tell."
    )
}

/// The second step: the comparison's conclusion as one token.
pub fn label_prompt(goal: &str, comparison: &str) -> String {
    format!(
        "The robot's goal is: {goal}\n\
         Here is a comparison of two images of the robot:\n{comparison}\n\
         Based on it, which image shows more progress towards the goal? \
         Reply with exactly one of: 0 (image 1), 1 (image 2), -1 (cannot tell)."
    )
}

/// The vision request: the prompt and the two PNG images.
pub fn vision_request(goal: &str, image_1_png: &[u8], image_2_png: &[u8]) -> Value {
    let image = |png: &[u8]| json!({"inline_data": {"mime_type": "image/png", "data": base64::engine::general_purpose::STANDARD.encode(png)}});
    json!({
        "contents": [{"role": "user", "parts": [
            {"text": "Image 1:"}, image(image_1_png),
            {"text": "Image 2:"}, image(image_2_png),
            {"text": compare_prompt(goal)},
        ]}],
        "generationConfig": {"temperature": 0.0},
    })
}

/// The text request of the second step.
pub fn label_request(goal: &str, comparison: &str) -> Value {
    json!({
        "contents": [{"role": "user", "parts": [{"text": label_prompt(goal, comparison)}]}],
        "generationConfig": {"temperature": 0.0, "maxOutputTokens": 8},
    })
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_vision_request_holds_both_images_in_order_and_the_goal() {
        let r = vision_request("close the drawer", b"\x89PNG one", b"\x89PNG two");
        let parts = r["contents"][0]["parts"].as_array().unwrap();
        assert_eq!(parts.len(), 5);
        assert_eq!(parts[1]["inline_data"]["mime_type"], "image/png");
        assert_eq!(parts[1]["inline_data"]["data"], base64::engine::general_purpose::STANDARD.encode(b"\x89PNG one"));
        assert_eq!(parts[3]["inline_data"]["data"], base64::engine::general_purpose::STANDARD.encode(b"\x89PNG two"));
        assert!(parts[4]["text"].as_str().unwrap().contains("close the drawer"));
        let l = label_request("close the drawer", "image 2 is closer");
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
