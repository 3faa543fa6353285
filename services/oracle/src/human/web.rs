//! The labelling page and its small HTTP API, on `human.listen`. Every
//! request carries the token (`?token=`); a missing or wrong one gets 403.
//!
//! - `GET /` the page; `GET /api/next?who=W` the pair for labeller `W`
//!   (JSON), with the goal and the progress against the budget;
//! - `GET /api/frame?id=&side=&k=` one frame, PNG;
//! - `POST /api/answer?who=W&id=N&choice=left|right|equal|unsure`,
//!   `POST /api/undo?who=W`.
//!
//! Requests are read up to 8 KiB of head and no body, within 10 s; a
//! malformed one is refused with 400 and the server goes on.

use super::desk::{Choice, DeskError};
use super::{lock, SharedDesk};
use serde_json::json;
use std::sync::Arc;
use std::time::Instant;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

/// What the page shows besides the pairs.
pub struct PageInfo {
    pub token: String,
    pub goal: String,
    /// Oracle queries (used, budget), read when asked.
    pub progress: Box<dyn Fn() -> (u64, u64) + Send + Sync>,
}

/// Serves the page on `listener` until the task is dropped.
pub async fn serve(listener: TcpListener, desk: SharedDesk, info: Arc<PageInfo>) {
    loop {
        let Ok((stream, _)) = listener.accept().await else { continue };
        let (desk, info) = (desk.clone(), info.clone());
        // A connection gets 10 s in all: one that sends nothing cannot
        // hold a task for ever.
        tokio::spawn(async move {
            match tokio::time::timeout(std::time::Duration::from_secs(10), serve_one(stream, &desk, &info)).await {
                Ok(Err(e)) => tracing::debug!(error = %e, "labelling page connection"),
                Err(_) => tracing::debug!("labelling page connection timed out"),
                Ok(Ok(())) => {}
            }
        });
    }
}

struct Reply {
    status: &'static str,
    ctype: &'static str,
    body: Vec<u8>,
}

fn json_reply(status: &'static str, v: serde_json::Value) -> Reply {
    Reply { status, ctype: "application/json", body: v.to_string().into_bytes() }
}

async fn serve_one(mut stream: TcpStream, desk: &SharedDesk, info: &PageInfo) -> std::io::Result<()> {
    let mut head = Vec::new();
    let mut buf = [0u8; 1024];
    while !head.windows(4).any(|w| w == b"\r\n\r\n") {
        let n = stream.read(&mut buf).await?;
        if n == 0 || head.len() + n > 8192 {
            break;
        }
        head.extend_from_slice(&buf[..n]);
    }
    let text = String::from_utf8_lossy(&head);
    let line = text.lines().next().unwrap_or("");
    let reply = route(line, desk, info);
    let out = format!(
        "HTTP/1.1 {}\r\nContent-Type: {}\r\nContent-Length: {}\r\nCache-Control: no-store\r\nConnection: close\r\n\r\n",
        reply.status,
        reply.ctype,
        reply.body.len()
    );
    stream.write_all(out.as_bytes()).await?;
    stream.write_all(&reply.body).await?;
    stream.shutdown().await
}

/// The query string's value of `name`, percent-decoded.
fn param(query: &str, name: &str) -> Option<String> {
    query.split('&').filter_map(|kv| kv.split_once('=')).find(|(k, _)| *k == name).map(|(_, v)| decode(v))
}

fn decode(v: &str) -> String {
    let b = v.as_bytes();
    let (mut out, mut i) = (Vec::with_capacity(b.len()), 0);
    while i < b.len() {
        let hex = b
            .get(i + 1..i + 3)
            .filter(|h| b[i] == b'%' && h.iter().all(u8::is_ascii_hexdigit))
            .and_then(|h| u8::from_str_radix(std::str::from_utf8(h).ok()?, 16).ok());
        match (b[i], hex) {
            (_, Some(x)) => {
                out.push(x);
                i += 3;
            }
            (b'+', None) => {
                out.push(b' ');
                i += 1;
            }
            (c, None) => {
                out.push(c);
                i += 1;
            }
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// A labeller's name: 1 to 32 letters, digits, `-` or `_`.
fn labeller(query: &str) -> Option<String> {
    param(query, "who").filter(|w| (1..=32).contains(&w.len()) && w.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_'))
}

fn route(line: &str, desk: &SharedDesk, info: &PageInfo) -> Reply {
    let mut parts = line.split_whitespace();
    let (method, target) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    let (path, query) = target.split_once('?').unwrap_or((target, ""));
    if param(query, "token").as_deref() != Some(info.token.as_str()) {
        return json_reply("403 Forbidden", json!({"error": "a missing or wrong token: open the address the gateway printed at start"}));
    }
    let bad = |why: &str| json_reply("400 Bad Request", json!({ "error": why }));
    let now = Instant::now();
    match (method, path) {
        ("GET", "/") => Reply { status: "200 OK", ctype: "text/html; charset=utf-8", body: PAGE.as_bytes().to_vec() },
        ("GET", "/api/next") => {
            let Some(who) = labeller(query) else { return bad("who: 1 to 32 letters, digits, - or _") };
            let mut d = lock(desk);
            let shown = d.next(&who, now);
            let (waiting, held) = d.counts();
            drop(d);
            let (used, budget) = (info.progress)();
            let pair = shown.map(|s| json!({"id": s.id, "pair_id": s.pair_id, "frames": s.frames}));
            json_reply("200 OK", json!({"pair": pair, "goal": info.goal, "used": used, "budget": budget, "waiting": waiting, "undoable": held}))
        }
        ("GET", "/api/frame") => {
            let num = |n: &str| param(query, n).and_then(|v| v.parse::<usize>().ok());
            let (Some(id), Some(side), Some(k)) = (num("id"), num("side"), num("k")) else { return bad("id, side and k are numbers") };
            match lock(desk).frame(id as u64, side, k) {
                Some(png) => Reply { status: "200 OK", ctype: "image/png", body: png.to_vec() },
                None => json_reply("404 Not Found", json!({"error": "no such frame"})),
            }
        }
        ("POST", "/api/answer") => {
            let (Some(who), Some(id), Some(choice)) =
                (labeller(query), param(query, "id").and_then(|v| v.parse().ok()), param(query, "choice").as_deref().and_then(Choice::parse))
            else {
                return bad("who, id and choice (left, right, equal, unsure)");
            };
            match lock(desk).answer(&who, id, choice, now) {
                Ok(()) => json_reply("200 OK", json!({"ok": true})),
                Err(e) => refused(e),
            }
        }
        ("POST", "/api/undo") => {
            let Some(who) = labeller(query) else { return bad("who: 1 to 32 letters, digits, - or _") };
            match lock(desk).undo(&who, now) {
                Ok(id) => json_reply("200 OK", json!({"id": id})),
                Err(e) => refused(e),
            }
        }
        _ => json_reply("404 Not Found", json!({"error": "no such page"})),
    }
}

fn refused(e: DeskError) -> Reply {
    json_reply("409 Conflict", json!({"error": e.to_string()}))
}

/// The page: the goal, the two clips, buttons and keys, progress, undo.
const PAGE: &str = include_str!("page.html");

#[cfg(test)]
mod tests {
    use super::*;
    use crate::human::desk::Desk;
    use std::sync::Mutex;
    use std::time::Duration;

    fn setup() -> (SharedDesk, PageInfo) {
        let desk = Arc::new(Mutex::new(Desk::new(Duration::from_secs(60), Duration::from_secs(5))));
        (desk, PageInfo { token: "t0k".into(), goal: "close the drawer".into(), progress: Box::new(|| (3, 50)) })
    }

    fn body(r: &Reply) -> serde_json::Value {
        serde_json::from_slice(&r.body).unwrap()
    }

    #[test]
    fn without_the_token_everything_is_forbidden() {
        let (desk, info) = setup();
        for line in
            ["GET / HTTP/1.1", "GET /?token=wrong HTTP/1.1", "GET /api/next?who=a HTTP/1.1", "POST /api/answer?id=0&choice=left&who=a&token=t0 HTTP/1.1", ""]
        {
            assert_eq!(route(line, &desk, &info).status, "403 Forbidden", "{line}");
        }
        assert_eq!(route("GET /?token=t0k HTTP/1.1", &desk, &info).status, "200 OK");
    }

    #[test]
    fn a_labeller_gets_a_pair_its_frames_and_answers_it_once() {
        let (desk, info) = setup();
        let _rx = lock(&desk).offer(42, [vec![b"L".to_vec()], vec![b"R0".to_vec(), b"R1".to_vec()]]);
        let next = route("GET /api/next?who=ann&token=t0k HTTP/1.1", &desk, &info);
        let v = body(&next);
        assert_eq!(
            (v["pair"]["pair_id"].as_u64(), v["used"].as_u64(), v["budget"].as_u64(), v["goal"].as_str()),
            (Some(42), Some(3), Some(50), Some("close the drawer"))
        );
        let frame = route("GET /api/frame?id=0&side=1&k=1&token=t0k HTTP/1.1", &desk, &info);
        assert_eq!((frame.ctype, frame.body.as_slice()), ("image/png", &b"R1"[..]));
        assert_eq!(route("GET /api/frame?id=0&side=1&k=2&token=t0k HTTP/1.1", &desk, &info).status, "404 Not Found");
        assert_eq!(route("POST /api/answer?who=ann&id=0&choice=left&token=t0k HTTP/1.1", &desk, &info).status, "200 OK");
        assert_eq!(route("POST /api/answer?who=bob&id=0&choice=right&token=t0k HTTP/1.1", &desk, &info).status, "409 Conflict");
        assert_eq!(body(&route("POST /api/undo?who=ann&token=t0k HTTP/1.1", &desk, &info))["id"], 0);
        assert_eq!(route("POST /api/answer?who=ann&id=0&choice=sideways&token=t0k HTTP/1.1", &desk, &info).status, "400 Bad Request");
        assert_eq!(route("GET /api/next?who=a%20b&token=t0k HTTP/1.1", &desk, &info).status, "400 Bad Request", "a name with a space");
    }

    #[test]
    fn percent_escapes_decode_and_broken_ones_stay() {
        assert_eq!(decode("a%2Db+c"), "a-b c");
        assert_eq!(decode("100%"), "100%");
        assert_eq!(decode("%zz"), "%zz");
        assert_eq!(decode("%4"), "%4");
    }
}
