//! Authentication and access control over real Zenoh sessions: a router
//! with the run's access list (what `roved zenohd-config` writes for
//! zenohd), and peers with `zenoh.auth` on, each against sessions that
//! hold no or the wrong credentials.

use roved_proto::Keys;
use roved_runtime::access::{zenohd_config, UsersFile};
use roved_runtime::args::{session_config, zenoh_config};
use roved_runtime::config::ZenohSection;
use roved_runtime::RunConfig;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use zenoh::Wait;

const RUN: &str = "acl";

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn users_file(tag: &str) -> PathBuf {
    let path = std::env::temp_dir().join(format!("roved-access-{tag}-{}", std::process::id()));
    std::fs::write(&path, "actor:pw-actor\nlearner:pw-learner\nlabeller:pw-labeller\nmonitor:pw-monitor\n").unwrap();
    path
}

/// A run config for `zenoh` with authentication on.
fn run_config(zenoh: ZenohSection) -> RunConfig {
    let mut c = RunConfig::default();
    c.run.name = RUN.into();
    c.zenoh = ZenohSection { auth: true, ..zenoh };
    c
}

/// The session of `user` with `password` (from the environment, as a
/// deployed service gets it).
fn open_as(config: &RunConfig, user: &str, password: &str) -> zenoh::Result<zenoh::Session> {
    let (u, p) = (user.to_string(), password.to_string());
    let env = move |k: &str| match k {
        "ROVED_ZENOH_USER" => Some(u.clone()),
        "ROVED_ZENOH_PASSWORD" => Some(p.clone()),
        _ => None,
    };
    zenoh::open(session_config(config, user, &env).unwrap()).wait()
}

/// Payloads that reach a subscriber on `key` of `session`.
fn collect(session: &zenoh::Session, key: String) -> (zenoh::pubsub::Subscriber<()>, Arc<Mutex<Vec<String>>>) {
    let got = Arc::new(Mutex::new(Vec::new()));
    let g = got.clone();
    let sub = session
        .declare_subscriber(key)
        .callback(move |s| g.lock().unwrap().push(String::from_utf8_lossy(&s.payload().to_bytes()).into_owned()))
        .wait()
        .unwrap();
    (sub, got)
}

/// Replies that `session` gets to a query on `key`.
fn ask(session: &zenoh::Session, key: &str) -> Vec<String> {
    let replies = session.get(key).timeout(Duration::from_millis(800)).wait().unwrap();
    let mut out = Vec::new();
    while let Ok(r) = replies.recv() {
        if let Ok(s) = r.result() {
            out.push(String::from_utf8_lossy(&s.payload().to_bytes()).into_owned());
        }
    }
    out
}

fn settle() {
    std::thread::sleep(Duration::from_millis(700));
}

#[test]
fn a_router_with_the_runs_access_list_admits_only_members_and_gives_each_only_its_own_keys() {
    let keys = Keys::new(RUN).unwrap();
    let path = users_file("router");
    let users = UsersFile::read(&path).unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let router_conf = zenohd_config(&keys, &users, &path.display().to_string(), std::slice::from_ref(&endpoint));
    let _router = zenoh::open(zenoh::Config::from_json5(&router_conf.to_string()).unwrap()).wait().unwrap();

    let client = run_config(ZenohSection { mode: "client".into(), connect: vec![endpoint.clone()], ..Default::default() });
    // No credentials, or a wrong password: the router refuses the link.
    let bare = ZenohSection { mode: "client".into(), connect: vec![endpoint.clone()], ..Default::default() };
    assert!(zenoh::open(zenoh_config(&bare).unwrap()).wait().is_err(), "a client without credentials got in");
    assert!(open_as(&client, "learner", "not-the-password").is_err(), "a wrong password got in");
    assert!(open_as(&client, "intruder", "pw-learner").is_err(), "an unknown user got in");

    let actor = open_as(&client, "actor", "pw-actor").unwrap();
    let learner = open_as(&client, "learner", "pw-learner").unwrap();
    let labeller = open_as(&client, "labeller", "pw-labeller").unwrap();
    let monitor = open_as(&client, "monitor", "pw-monitor").unwrap();

    // Only the learner steers the actor.
    let (_sub, control) = collect(&actor, keys.control());
    // The monitor reads every heartbeat.
    let (_hb, heartbeats) = collect(&monitor, keys.status_all());
    settle();
    learner.put(keys.control(), "from-learner").wait().unwrap();
    labeller.put(keys.control(), "from-labeller").wait().unwrap();
    monitor.put(keys.control(), "from-monitor").wait().unwrap();
    actor.put(keys.status("actor"), "actor-heartbeat").wait().unwrap();
    actor.put(keys.status("learner"), "forged-heartbeat").wait().unwrap();
    settle();
    assert_eq!(*control.lock().unwrap(), vec!["from-learner".to_string()]);
    assert_eq!(*heartbeats.lock().unwrap(), vec!["actor-heartbeat".to_string()]);

    // The labeller serves its text queryable to the learner, not to the
    // actor; the actor cannot serve the router's key.
    let _text = labeller.declare_queryable(keys.labeller_text()).callback(|q| q.reply(q.key_expr().clone(), "text").wait().unwrap()).wait().unwrap();
    let _fake = actor.declare_queryable(keys.router_label()).callback(|q| q.reply(q.key_expr().clone(), "forged").wait().unwrap()).wait().unwrap();
    settle();
    assert_eq!(ask(&learner, &keys.labeller_text()), vec!["text".to_string()]);
    assert!(ask(&actor, &keys.labeller_text()).is_empty(), "the actor asked the labeller");
    assert!(ask(&learner, &keys.router_label()).is_empty(), "the actor served the router's key");
    std::fs::remove_file(path).unwrap();
}

#[test]
fn authenticated_peers_talk_and_a_peer_without_credentials_is_refused() {
    let keys = Keys::new(RUN).unwrap();
    let path = users_file("peers");
    let (pa, pl) = (free_port(), free_port());
    let peer = |listen: u16, connect: &[u16]| {
        run_config(ZenohSection {
            listen: vec![format!("tcp/127.0.0.1:{listen}")],
            connect: connect.iter().map(|p| format!("tcp/127.0.0.1:{p}")).collect(),
            users_file: path.display().to_string(),
            ..Default::default()
        })
    };
    let actor = open_as(&peer(pa, &[]), "actor", "pw-actor").unwrap();
    let learner = open_as(&peer(pl, &[pa]), "learner", "pw-learner").unwrap();
    let (_sub, control) = collect(&actor, keys.control());
    let _q = actor.declare_queryable(keys.eval()).callback(|q| q.reply(q.key_expr().clone(), "served").wait().unwrap()).wait().unwrap();

    let outsider_conf = ZenohSection { connect: vec![format!("tcp/127.0.0.1:{pa}"), format!("tcp/127.0.0.1:{pl}")], ..Default::default() };
    // Peers keep trying to connect in the background, so the session may
    // open; nothing it sends may arrive.
    let outsider = zenoh::open(zenoh_config(&outsider_conf).unwrap()).wait();
    settle();
    learner.put(keys.control(), "from-learner").wait().unwrap();
    let mut outsider_replies = Vec::new();
    if let Ok(o) = &outsider {
        o.put(keys.control(), "from-outsider").wait().unwrap();
        outsider_replies = ask(o, &keys.eval());
    }
    settle();
    assert_eq!(*control.lock().unwrap(), vec!["from-learner".to_string()]);
    assert_eq!(ask(&learner, &keys.eval()), vec!["served".to_string()]);
    assert!(outsider_replies.is_empty(), "the outsider's query was answered");
    std::fs::remove_file(path).unwrap();
}
