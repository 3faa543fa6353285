//! A stand-in for Gemini's REST endpoint, for tests only: a local HTTP
//! server that answers `generateContent` calls in Gemini's reply and error
//! formats, and records what it was sent. Either it plays a script
//! ([`StandIn::start`]: status, body and delay of each reply in turn), or
//! a test's own function answers each call ([`StandIn::serve`]), e.g. from
//! the run's ground truth, with 429 storms and quotas of its choosing.
//! Each connection is served on its own thread, so slow replies overlap
//! as Google's do.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpListener;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// One request as the stand-in saw it.
#[derive(Debug, Clone)]
pub struct Seen {
    pub request_line: String,
    pub api_key: Option<String>,
    pub body: String,
    /// When it arrived.
    pub at: Instant,
    /// The status it was answered with.
    pub status: u16,
}

impl Seen {
    /// The request's JSON body (`Null` if it is not JSON).
    pub fn json(&self) -> serde_json::Value {
        serde_json::from_str(&self.body).unwrap_or(serde_json::Value::Null)
    }

    /// The base64 data of its inline images, in order.
    pub fn images(&self) -> Vec<String> {
        let v = self.json();
        v["contents"][0]["parts"].as_array().into_iter().flatten().filter_map(|p| p["inline_data"]["data"].as_str().map(str::to_string)).collect()
    }

    /// Its text parts, joined.
    pub fn text(&self) -> String {
        let v = self.json();
        v["contents"][0]["parts"].as_array().into_iter().flatten().filter_map(|p| p["text"].as_str()).collect::<Vec<_>>().join("\n")
    }
}

/// One reply.
#[derive(Debug, Clone)]
pub struct Canned {
    pub status: u16,
    pub body: String,
    pub delay: Duration,
}

impl Canned {
    pub fn new(status: u16, body: &str) -> Canned {
        Canned { status, body: body.to_string(), delay: Duration::ZERO }
    }

    /// A 200 whose text is `text`, with Gemini's usage metadata.
    pub fn text(text: &str) -> Canned {
        let body = serde_json::json!({
            "candidates": [{"content": {"parts": [{"text": text}], "role": "model"}, "finishReason": "STOP"}],
            "usageMetadata": {"promptTokenCount": 10, "candidatesTokenCount": 2, "totalTokenCount": 12},
        });
        Canned::new(200, &body.to_string())
    }

    /// A 429 of a per-minute quota that asks to wait `delay` (RetryInfo).
    pub fn rate_limited(delay: &str) -> Canned {
        let body = serde_json::json!({"error": {"code": 429, "status": "RESOURCE_EXHAUSTED", "message": "Resource has been exhausted (e.g. check quota).",
            "details": [
                {"@type": "type.googleapis.com/google.rpc.QuotaFailure", "violations": [{"quotaMetric": "generativelanguage.googleapis.com/generate_content_free_tier_requests", "quotaId": "GenerateRequestsPerMinutePerProjectPerModel-FreeTier"}]},
                {"@type": "type.googleapis.com/google.rpc.RetryInfo", "retryDelay": delay}]}});
        Canned::new(429, &body.to_string())
    }

    /// A 429 of the per-day quota (QuotaFailure, no retry helps today).
    pub fn quota_per_day() -> Canned {
        let body = serde_json::json!({"error": {"code": 429, "status": "RESOURCE_EXHAUSTED", "message": "You exceeded your current quota.",
            "details": [{"@type": "type.googleapis.com/google.rpc.QuotaFailure", "violations": [{"quotaMetric": "generativelanguage.googleapis.com/generate_content_free_tier_requests", "quotaId": "GenerateRequestsPerDayPerProjectPerModel-FreeTier"}]}]}});
        Canned::new(429, &body.to_string())
    }

    pub fn slow(mut self, delay: Duration) -> Canned {
        self.delay = delay;
        self
    }
}

type Responder = Box<dyn FnMut(&Seen) -> Canned + Send>;

pub struct StandIn {
    pub base: String,
    pub seen: Arc<Mutex<Vec<Seen>>>,
    /// Connections accepted and not yet answered and logged.
    pub in_progress: Arc<AtomicUsize>,
}

impl StandIn {
    /// Whether every connection accepted so far has been answered (and is
    /// in `seen`, if it sent a request).
    pub fn idle(&self) -> bool {
        self.in_progress.load(Ordering::SeqCst) == 0
    }
}

/// Counts a connection out of `in_progress` when its thread ends.
struct Served(Arc<AtomicUsize>);

impl Drop for Served {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

impl StandIn {
    /// Serves `script` in order (a 500 once it is over) on a free port.
    pub fn start(script: Vec<Canned>) -> StandIn {
        let mut script = script.into_iter();
        Self::serve(move |_| script.next().unwrap_or_else(|| Canned::new(500, r#"{"error":{"code":500,"message":"script over"}}"#)))
    }

    /// Answers every call with `respond` on a free port.
    pub fn serve(respond: impl FnMut(&Seen) -> Canned + Send + 'static) -> StandIn {
        let listener = TcpListener::bind("127.0.0.1:0").expect("a local port");
        let base = format!("http://{}", listener.local_addr().expect("an address"));
        let seen = Arc::new(Mutex::new(Vec::new()));
        let respond: Arc<Mutex<Responder>> = Arc::new(Mutex::new(Box::new(respond)));
        let (log, in_progress) = (seen.clone(), Arc::new(AtomicUsize::new(0)));
        let counter = in_progress.clone();
        std::thread::spawn(move || {
            for stream in listener.incoming() {
                let Ok(stream) = stream else { continue };
                counter.fetch_add(1, Ordering::SeqCst);
                let (log, respond, served) = (log.clone(), respond.clone(), Served(counter.clone()));
                std::thread::spawn(move || {
                    let _served = served;
                    serve_one(stream, &log, &respond)
                });
            }
        });
        StandIn { base, seen, in_progress }
    }
}

fn serve_one(mut stream: std::net::TcpStream, log: &Mutex<Vec<Seen>>, respond: &Mutex<Responder>) {
    let Ok(clone) = stream.try_clone() else { return };
    let mut reader = BufReader::new(clone);
    let mut request_line = String::new();
    if reader.read_line(&mut request_line).is_err() {
        return;
    }
    let at = Instant::now();
    let (mut len, mut api_key) = (0usize, None);
    loop {
        let mut line = String::new();
        if reader.read_line(&mut line).is_err() || line.trim().is_empty() {
            break;
        }
        if let Some((name, value)) = line.split_once(':') {
            match name.trim().to_ascii_lowercase().as_str() {
                "content-length" => len = value.trim().parse().unwrap_or(0),
                "x-goog-api-key" => api_key = Some(value.trim().to_string()),
                _ => {}
            }
        }
    }
    let mut body = vec![0u8; len];
    let _ = reader.read_exact(&mut body);
    let mut seen = Seen { request_line: request_line.trim().to_string(), api_key, body: String::from_utf8_lossy(&body).into_owned(), at, status: 0 };
    let reply = (respond.lock().unwrap())(&seen);
    seen.status = reply.status;
    log.lock().unwrap().push(seen);
    std::thread::sleep(reply.delay);
    let _ = write!(
        stream,
        "HTTP/1.1 {} Stand-in\r\ncontent-type: application/json\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{}",
        reply.status,
        reply.body.len(),
        reply.body
    );
}
