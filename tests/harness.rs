//! Helpers for the end-to-end tests: where the binaries are, free ports,
//! scraping `/metrics`.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

pub fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The directory with the service binaries (`target/<profile>`): the test
/// executable lives in its `deps/`. `cargo build --workspace --all-targets`
/// must have run.
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe.parent().and_then(|d| d.parent()).expect("target/<profile>").to_path_buf();
    for b in ["roved", "roved-actor", "roved-learner", "roved-router", "roved-oracle", "roved-labeller"] {
        assert!(dir.join(b).exists(), "{} is missing: run `cargo build --workspace --all-targets` before the tests", dir.join(b).display());
    }
    dir
}

pub fn venv() -> PathBuf {
    std::env::var_os("ROVED_VENV").map(PathBuf::from).unwrap_or_else(|| workspace_root().join(".venv"))
}

/// A base port with `n` free consecutive ports after it, below Linux's
/// ephemeral range (32768+) so that outgoing connections cannot take them.
/// Each call in a process starts from a different place.
pub fn free_ports(n: u16) -> u16 {
    static CALLS: std::sync::atomic::AtomicU16 = std::sync::atomic::AtomicU16::new(0);
    let call = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let seed = (std::process::id() as u16).wrapping_add(call.wrapping_mul(1009));
    for attempt in 0..200u16 {
        let base = 20_000 + (seed.wrapping_mul(31).wrapping_add(attempt.wrapping_mul(97)) % 12_000);
        if (0..n).all(|i| TcpListener::bind(("127.0.0.1", base + i)).is_ok()) {
            return base;
        }
    }
    panic!("no {n} free consecutive ports");
}

/// GET a path from a local HTTP endpoint; `None` if it does not answer.
pub fn http_get(addr: &str, path: &str) -> Option<String> {
    let mut s = TcpStream::connect_timeout(&addr.parse().ok()?, Duration::from_millis(500)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    write!(s, "GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").ok()?;
    let mut out = String::new();
    s.read_to_string(&mut out).ok()?;
    out.starts_with("HTTP/1.1 200").then_some(out)
}

/// The value of the first sample of `name` whose labels contain `labels`.
pub fn metric(text: &str, name: &str, labels: &str) -> Option<f64> {
    text.lines().filter(|l| !l.starts_with('#') && l.starts_with(name) && l.contains(labels)).find_map(|l| l.rsplit(' ').next()?.parse().ok())
}

/// Polls `f` until it returns true or `timeout` passes.
pub fn wait_until(timeout: Duration, mut f: impl FnMut() -> bool) -> bool {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    false
}

pub struct Run {
    pub dir: tempdir::Dir,
    pub base: u16,
    pub metrics_base: u16,
}

pub mod tempdir {
    pub struct Dir(pub std::path::PathBuf);
    impl Dir {
        pub fn new(name: &str) -> Self {
            let d = std::env::temp_dir().join(format!("roved-e2e-{name}-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&d);
            std::fs::create_dir_all(&d).unwrap();
            Dir(d)
        }
    }
    impl Drop for Dir {
        fn drop(&mut self) {
            if !std::thread::panicking() {
                let _ = std::fs::remove_dir_all(&self.0);
            }
        }
    }
}

impl Run {
    /// A fresh directory and ports for `procs` processes (the launcher's
    /// monitor included): Zenoh on `base..base+procs`, metrics after them.
    pub fn new(name: &str, procs: u16) -> Run {
        let base = free_ports(2 * procs);
        Run { dir: tempdir::Dir::new(name), base, metrics_base: base + procs }
    }
}

/// The tiny PEBBLE run: oracle, router, learner, actor and the launcher.
pub fn start(name: &str) -> (Run, std::process::Child) {
    let run = Run::new(name, 5);
    let child = train(&run, name, &[]);
    (run, child)
}

/// `roved train` of the tiny config in the run's directory, on its ports.
pub fn train(run: &Run, name: &str, extra: &[&str]) -> std::process::Child {
    train_with_env(run, name, extra, &[])
}

/// The same, with these environment variables set for the launcher (and
/// so for every service it starts).
pub fn train_with_env(run: &Run, name: &str, extra: &[&str], env: &[(&str, &str)]) -> std::process::Child {
    let (dir, base, metrics_base) = (&run.dir, run.base, run.metrics_base);
    let n = std::fs::read_dir(&dir.0).map(|d| d.count()).unwrap_or(0);
    Command::new(bin_dir().join("roved"))
        .current_dir(&dir.0)
        .args(["train", "--config"])
        .arg(workspace_root().join("tests/tiny.toml"))
        .args(["--name", name, "--bin-dir"])
        .arg(bin_dir())
        .args(extra)
        .arg("--set")
        .arg(format!("python.venv={:?}", venv().display().to_string()))
        .arg("--set")
        .arg(format!("zenoh.base_port={base}"))
        .arg("--set")
        .arg(format!("zenoh.metrics_base_port={metrics_base}"))
        .envs(env.iter().copied())
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(dir.0.join(format!("launcher{n}.out"))).unwrap())
        .stderr(std::fs::File::create(dir.0.join(format!("launcher{n}.err"))).unwrap())
        .spawn()
        .expect("start roved train")
}

/// Waits up to `timeout` for `child` to exit.
pub fn wait_exit(child: &mut std::process::Child, timeout: Duration) -> Option<std::process::ExitStatus> {
    let mut status = None;
    wait_until(timeout, || {
        status = child.try_wait().unwrap();
        status.is_some()
    });
    status
}

/// Waits up to 300 s for `roved train` to end; returns its stdout.
pub fn finish(run: &Run, child: std::process::Child) -> String {
    finish_within(run, child, Duration::from_secs(300))
}

/// Waits up to `timeout` for `roved train` to end; returns its stdout.
pub fn finish_within(run: &Run, mut child: std::process::Child, timeout: Duration) -> String {
    let Some(status) = wait_exit(&mut child, timeout) else {
        let _ = child.kill();
        panic!("run did not finish in {timeout:?}; see {}", run.dir.0.display())
    };
    let mut outs: Vec<_> = std::fs::read_dir(&run.dir.0).unwrap().map(|e| e.unwrap().path()).filter(|p| p.extension().is_some_and(|e| e == "out")).collect();
    outs.sort();
    let out_path = outs.pop().unwrap();
    let out = std::fs::read_to_string(&out_path).unwrap();
    let err = std::fs::read_to_string(out_path.with_extension("err")).unwrap();
    assert!(status.success(), "roved train failed: {out}\n{err}");
    out
}

pub fn summary(run: &Run, name: &str) -> serde_json::Value {
    let rd = run.dir.0.join("runs").join(name);
    serde_json::from_str(&std::fs::read_to_string(rd.join("summary.json")).unwrap()).unwrap()
}

pub fn fig(summary: &serde_json::Value, svc: &str, f: &str) -> f64 {
    summary["services"][svc]["figures"][f].as_f64().unwrap_or_else(|| panic!("{svc}.{f} in {summary}"))
}

/// The pid of the running process started in `cwd` whose command line has
/// every one of `parts` (e.g. a binary, `--instance`, its name).
pub fn pid_of(cwd: &std::path::Path, parts: &[&str]) -> Option<i32> {
    let cwd = std::fs::canonicalize(cwd).ok()?;
    std::fs::read_dir("/proc").ok()?.filter_map(|e| e.ok()).find_map(|e| {
        let pid: i32 = e.file_name().to_str()?.parse().ok()?;
        if std::fs::read_link(e.path().join("cwd")).ok()? != cwd {
            return None;
        }
        let cmd = std::fs::read(e.path().join("cmdline")).ok()?;
        let args: Vec<String> = cmd.split(|&b| b == 0).map(|a| String::from_utf8_lossy(a).into_owned()).collect();
        parts.iter().all(|p| args.iter().any(|a| a.contains(p))).then_some(pid)
    })
}

/// The name and niceness of each thread of process `pid`.
pub fn thread_niceness(pid: i32) -> Vec<(String, i32)> {
    let tasks = std::fs::read_dir(format!("/proc/{pid}/task")).map(|d| d.filter_map(|e| e.ok()).collect::<Vec<_>>()).unwrap_or_default();
    tasks
        .iter()
        .filter_map(|t| {
            let stat = std::fs::read_to_string(t.path().join("stat")).ok()?;
            // "tid (comm) state ...": the niceness is the 19th field, the
            // 17th after the name (which may hold spaces and brackets).
            let (head, rest) = stat.rsplit_once(')')?;
            let name = head.split_once('(')?.1.to_string();
            Some((name, rest.split_whitespace().nth(16)?.parse().ok()?))
        })
        .collect()
}

/// Every file under `dir`.
pub fn files_under(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()) {
        if e.is_dir() && !e.is_symlink() {
            out.extend(files_under(&e));
        } else if e.is_file() {
            out.push(e);
        }
    }
    out
}
