//! End to end with a person as the oracle, played by a real headless
//! Chromium (Debian's `chromium` and `chromium-driver`, driven over the
//! WebDriver protocol): a tiny PEBBLE run whose gateway serves the
//! labelling page; the browser opens it, answers with the arrow keys
//! (undoing one answer), and every label the learner got is the key that
//! was pressed.

use roved_tests::*;
use serde_json::{json, Value};
use std::collections::HashMap;
use std::io::{Read, Write};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const TOKEN: &str = "tok-e2e-81f0";

/// A WebDriver session on a chromedriver of this test's own.
struct Browser {
    base: String,
    session: String,
    driver: std::process::Child,
}

fn call(method: &str, url: &str, body: Option<Value>) -> Value {
    let agent: ureq::Agent = ureq::Agent::config_builder().http_status_as_error(false).timeout_global(Some(Duration::from_secs(60))).build().into();
    let reply = match (method, body) {
        ("POST", b) => agent.post(url).header("content-type", "application/json").send(b.unwrap_or(json!({})).to_string()),
        ("DELETE", _) => agent.delete(url).call(),
        _ => agent.get(url).call(),
    };
    let text = reply.unwrap_or_else(|e| panic!("{method} {url}: {e}")).body_mut().read_to_string().unwrap();
    serde_json::from_str(&text).unwrap_or_else(|_| panic!("{method} {url}: {text}"))
}

impl Browser {
    fn start() -> Browser {
        let port = free_ports(1);
        let driver = Command::new("chromedriver")
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("chromedriver (Debian's chromium-driver; .ci/run installs it)");
        let base = format!("http://127.0.0.1:{port}");
        assert!(wait_until(Duration::from_secs(20), || std::net::TcpStream::connect(("127.0.0.1", port)).is_ok()), "chromedriver listens");
        let caps = json!({"capabilities": {"alwaysMatch": {"browserName": "chrome", "goog:chromeOptions": {
            "binary": "/usr/bin/chromium", "args": ["--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=800,660"]}}}});
        let v = call("POST", &format!("{base}/session"), Some(caps));
        let session = v["value"]["sessionId"].as_str().unwrap_or_else(|| panic!("no session: {v}")).to_string();
        Browser { base, session, driver }
    }

    fn url(&self, path: &str) -> String {
        format!("{}/session/{}/{path}", self.base, self.session)
    }

    fn open(&self, page: &str) {
        call("POST", &self.url("url"), Some(json!({ "url": page })));
    }

    fn script(&self, js: &str) -> Value {
        call("POST", &self.url("execute/sync"), Some(json!({"script": js, "args": []})))["value"].clone()
    }

    /// The pair the page shows (its `data-pair`), if any.
    fn pair(&self) -> Option<u64> {
        self.script("return document.body.dataset.pair").as_str().and_then(|s| s.parse().ok())
    }

    fn press(&self, key: &str) {
        let actions = json!({"actions": [{"type": "key", "id": "keyboard", "actions": [{"type": "keyDown", "value": key}, {"type": "keyUp", "value": key}]}]});
        call("POST", &self.url("actions"), Some(actions));
    }

    fn screenshot(&self) -> Vec<u8> {
        use base64::Engine as _;
        let v = call("GET", &self.url("screenshot"), None);
        base64::engine::general_purpose::STANDARD.decode(v["value"].as_str().unwrap()).unwrap()
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = std::panic::catch_unwind(|| call("DELETE", &format!("{}/session/{}", self.base, self.session), None));
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

const LEFT: &str = "\u{E012}";
const RIGHT: &str = "\u{E014}";

/// The status line of a plain GET of `path` on `addr`.
fn status_of(addr: &str, path: &str) -> String {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    let mut out = String::new();
    let _ = s.read_to_string(&mut out);
    out.lines().next().unwrap_or("").to_string()
}

#[test]
fn a_person_in_a_real_browser_labels_with_the_keys_and_the_learner_gets_exactly_those_labels() {
    let run = Run::new("human", 5);
    let page_port = free_ports(1);
    let listen = format!("human.listen={:?}", format!("127.0.0.1:{page_port}"));
    let sets = [
        "oracle.backend=\"human\"",
        &listen,
        "human.frames=4",
        "human.image_size=128",
        "human.undo_s=0.5",
        "oracle.concurrency=24",
        "feedback.label_timeout_s=600.0",
    ];
    let extra: Vec<&str> = sets.iter().flat_map(|s| ["--set", *s]).collect();
    let mut child = train_with_env(&run, "human", &extra, &[("ROVED_HUMAN_TOKEN", TOKEN)]);
    let addr = format!("127.0.0.1:{page_port}");
    assert!(wait_until(Duration::from_secs(120), || std::net::TcpStream::connect(&addr).is_ok()), "the labelling page is served");
    assert!(status_of(&addr, "/").contains("403"), "no token");
    assert!(status_of(&addr, "/?token=nope").contains("403"), "a wrong token");
    assert!(status_of(&addr, &format!("/api/next?who=x&token={TOKEN}")).contains("200"));

    let browser = Browser::start();
    browser.open(&format!("http://{addr}/?token={TOKEN}&who=tester"));
    // Left for even pair ids, right for odd; the first is answered wrong,
    // undone, then answered right.
    let mut pressed: HashMap<u64, f64> = HashMap::new();
    let mut undone = false;
    let end = Instant::now() + Duration::from_secs(600);
    while child.try_wait().unwrap().is_none() && Instant::now() < end {
        let Some(pair) = browser.pair() else {
            std::thread::sleep(Duration::from_millis(100));
            continue;
        };
        let (key, label) = if pair % 2 == 0 { (LEFT, 0.0) } else { (RIGHT, 1.0) };
        if !undone {
            std::thread::sleep(Duration::from_millis(800));
            std::fs::write(workspace_root().join("target/human-page.png"), browser.screenshot()).unwrap();
            browser.press(if key == LEFT { RIGHT } else { LEFT });
            assert!(wait_until(Duration::from_secs(10), || browser.pair() != Some(pair)), "the answer moves the page on");
            browser.press("u");
            assert!(wait_until(Duration::from_secs(10), || browser.pair() == Some(pair)), "undo brings the pair back");
            undone = true;
        }
        browser.press(key);
        pressed.insert(pair, label);
        assert!(wait_until(Duration::from_secs(10), || browser.pair() != Some(pair)), "the answer moves the page on");
    }
    drop(browser);
    finish(&run, child);
    let s = summary(&run, "human");
    assert_eq!(fig(&s, "learner", "received"), 3000.0, "{s}");
    assert_eq!(fig(&s, "oracle", "oracle_used") as usize, pressed.len(), "one charged answer per pair answered: {s}");
    assert!(pressed.len() >= 20, "{} pairs answered", pressed.len());

    // Every oracle label the learner got is the key pressed for its pair
    // (the undone answer never reached it).
    let mut checked = 0;
    for line in std::fs::read_to_string(run.dir.0.join("runs/human/decisions.jsonl")).unwrap().lines() {
        let d: Value = serde_json::from_str(line).unwrap();
        let Some(label) = d["oracle_label"].as_f64() else { continue };
        assert_eq!(Some(&label), pressed.get(&d["pair_id"].as_u64().unwrap()), "{d}");
        checked += 1;
    }
    assert_eq!(checked, pressed.len());
    assert!(fig(&s, "learner", "prefs") >= pressed.len() as f64, "{s}");
}
