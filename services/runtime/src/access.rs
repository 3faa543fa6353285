//! Who may join a run, and what each service may say on it.
//!
//! With `zenoh.auth = true` every Zenoh link is opened with a user name and
//! password (Zenoh's `usrpwd` authentication: the side that opens a link
//! answers the other side's random nonce with an HMAC of its password, so
//! the password itself never crosses the link). A session that accepts
//! links checks them against a dictionary of `user:password` lines
//! ([`UsersFile`], from `zenoh.users_file` or `ROVED_ZENOH_USERS_FILE`); a
//! link whose opener does not authenticate, names an unknown user or
//! proves a wrong password is refused before any message crosses it.
//!
//! User names are service names ([`Role`]). Zenoh knows a link's user only
//! on the side that accepted it, so per-service rights bind where every
//! link is accepted: a `zenohd` router with the services in client mode.
//! [`zenohd_config`] writes that router's config, with the access-control
//! list of [`access_control`]: each service may publish, ask, serve and
//! announce only on the keys it owns ([`Grants`]), and Zenoh drops
//! anything else it sends (a labeller's `RunControl`, an actor's policy
//! weights). Every member may subscribe to the run's keys. Peers (the
//! embedded default) authenticate each other but trust every member.
//!
//! Secrets come from the environment and the users file only, never from
//! the run config: a service's own password is `ROVED_ZENOH_PASSWORD`, or
//! else its user's line in the users file.

use crate::StartError;
use roved_proto::Keys;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// The services of a run, as Zenoh user names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Actor,
    Learner,
    Router,
    Oracle,
    Labeller,
    /// `roved train`'s own session, and any dashboard process: reads only.
    Monitor,
}

impl Role {
    pub const ALL: [Role; 6] = [Role::Actor, Role::Learner, Role::Router, Role::Oracle, Role::Labeller, Role::Monitor];

    pub fn name(self) -> &'static str {
        match self {
            Role::Actor => "actor",
            Role::Learner => "learner",
            Role::Router => "router",
            Role::Oracle => "oracle",
            Role::Labeller => "labeller",
            Role::Monitor => "monitor",
        }
    }

    pub fn named(name: &str) -> Option<Role> {
        Role::ALL.into_iter().find(|r| r.name() == name)
    }
}

/// The keys one service owns: what it may publish, ask, serve (declare a
/// queryable and reply on it) and announce (liveliness tokens).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Grants {
    pub put: Vec<String>,
    pub query: Vec<String>,
    pub serve: Vec<String>,
    pub tokens: Vec<String>,
}

/// The keys `role` owns in the run of `keys`.
pub fn grants(role: Role, keys: &Keys) -> Grants {
    let name = role.name();
    let mut g = Grants { tokens: vec![keys.alive(name, "*")], ..Grants::default() };
    if role != Role::Monitor {
        g.put.push(keys.status(name));
    }
    match role {
        Role::Actor => {
            g.put.extend([keys.transitions(), keys.states(), keys.episodes(), keys.eval()]);
            g.serve.push(keys.actor_gt_log("*"));
        }
        Role::Learner => {
            g.put.extend([keys.policy_weights(), keys.control()]);
            g.query.extend([keys.router_label(), keys.labeller_text()]);
        }
        Role::Router => {
            g.put.push(keys.embeddings());
            g.query.extend([keys.oracle_query(), keys.oracle_truth(), keys.labeller_embed("*")]);
            g.serve.push(keys.router_label());
        }
        Role::Oracle => {
            g.serve.extend([keys.oracle_query(), keys.oracle_truth()]);
            g.query.push(keys.actor_gt_log("*"));
        }
        Role::Labeller => {
            g.serve.extend([keys.labeller_text(), keys.labeller_embed("*")]);
            g.tokens.push(keys.labeller_ready("*"));
        }
        Role::Monitor => {}
    }
    g
}

/// Zenoh's `access_control` section for the run of `keys`: deny by default;
/// every member may subscribe to the run's keys and receive what is routed
/// to it; each service may send only what [`grants`] gives its role. The
/// members are the users of `users` that name a role.
pub fn access_control(keys: &Keys, users: &UsersFile) -> Value {
    let all = keys.all();
    let mut rules = vec![
        json!({"id": "members-receive", "flows": ["egress"], "permission": "allow", "key_exprs": [all],
               "messages": ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                            "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]}),
        json!({"id": "members-subscribe", "flows": ["ingress"], "permission": "allow", "key_exprs": [all],
               "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]}),
    ];
    let mut subjects = Vec::new();
    let mut policies = Vec::new();
    let members: Vec<&str> = users.users().filter(|u| Role::named(u).is_some()).collect();
    if !members.is_empty() {
        subjects.push(json!({"id": "members", "usernames": members}));
        policies.push(json!({"rules": ["members-receive", "members-subscribe"], "subjects": ["members"]}));
    }
    for role in Role::ALL {
        if !users.users().any(|u| u == role.name()) {
            continue;
        }
        let g = grants(role, keys);
        let name = role.name();
        let mut own = Vec::new();
        for (what, messages, exprs) in [
            ("put", vec!["put"], &g.put),
            ("query", vec!["query"], &g.query),
            ("serve", vec!["declare_queryable", "reply"], &g.serve),
            ("tokens", vec!["liveliness_token"], &g.tokens),
        ] {
            if exprs.is_empty() {
                continue;
            }
            let id = format!("{name}-{what}");
            rules.push(json!({"id": id, "flows": ["ingress"], "permission": "allow", "messages": messages, "key_exprs": exprs}));
            own.push(id);
        }
        subjects.push(json!({"id": name, "usernames": [name]}));
        policies.push(json!({"rules": own, "subjects": [name]}));
    }
    json!({"enabled": true, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies})
}

/// A Zenoh user/password dictionary: one `user:password` per line, blank
/// lines ignored (the format Zenoh reads).
#[derive(Clone)]
pub struct UsersFile {
    path: PathBuf,
    entries: Vec<(String, String)>,
}

impl std::fmt::Debug for UsersFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never the passwords.
        f.debug_struct("UsersFile").field("path", &self.path).field("users", &self.users().collect::<Vec<_>>()).finish()
    }
}

impl UsersFile {
    /// Reads and checks the file; every error names the file and the fix.
    pub fn read(path: &Path) -> Result<UsersFile, StartError> {
        let bad = |message: String| StartError::Invalid(format!("Zenoh users file {}: {message}", path.display()));
        let text = std::fs::read_to_string(path)
            .map_err(|e| bad(format!("cannot read it ({e}); write one `user:password` line per service, readable by this user only")))?;
        let mut entries: Vec<(String, String)> = Vec::new();
        for (n, line) in text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())) {
            if line.is_empty() {
                continue;
            }
            let Some((user, password)) = line.split_once(':') else {
                return Err(bad(format!("line {n} is not `user:password`")));
            };
            let (user, password) = (user.trim(), password.trim());
            if user.is_empty() || password.is_empty() {
                return Err(bad(format!("line {n} has an empty user or password")));
            }
            if entries.iter().any(|(u, _)| u == user) {
                return Err(bad(format!("line {n} names user {user:?} a second time")));
            }
            entries.push((user.to_string(), password.to_string()));
        }
        if entries.is_empty() {
            return Err(bad("holds no `user:password` line".into()));
        }
        Ok(UsersFile { path: path.to_path_buf(), entries })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn users(&self) -> impl Iterator<Item = &str> {
        self.entries.iter().map(|(u, _)| u.as_str())
    }

    fn password(&self, user: &str) -> Option<&str> {
        self.entries.iter().find(|(u, _)| u == user).map(|(_, p)| p.as_str())
    }
}

/// A service's own user name and password.
#[derive(Clone, PartialEq, Eq)]
pub struct Credentials {
    pub user: String,
    password: String,
}

impl std::fmt::Debug for Credentials {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Credentials").field("user", &self.user).finish_non_exhaustive()
    }
}

impl Credentials {
    /// The user is `ROVED_ZENOH_USER`, else the service's name; the password
    /// is `ROVED_ZENOH_PASSWORD`, else that user's line in `users`.
    pub fn resolve(service: &str, users: Option<&UsersFile>, env: &dyn Fn(&str) -> Option<String>) -> Result<Credentials, StartError> {
        let user = env("ROVED_ZENOH_USER").filter(|u| !u.trim().is_empty()).unwrap_or_else(|| service.to_string());
        let password = env("ROVED_ZENOH_PASSWORD").filter(|p| !p.is_empty()).or_else(|| users.and_then(|f| f.password(&user)).map(str::to_string));
        match password {
            Some(password) => Ok(Credentials { user, password }),
            None => Err(StartError::Invalid(format!(
                "zenoh.auth is on but user {user:?} has no password: set ROVED_ZENOH_PASSWORD, or give zenoh.users_file (ROVED_ZENOH_USERS_FILE) with a `{user}:<password>` line"
            ))),
        }
    }
}

/// Turns authentication on in a session's Zenoh config: the session
/// presents `creds`, and checks the links it accepts against `users` when
/// given (a client that accepts no links needs none).
pub fn authenticate(config: &mut zenoh::Config, creds: &Credentials, users: Option<&UsersFile>) -> Result<(), StartError> {
    let zerr = |e: Box<dyn std::error::Error + Send + Sync>| StartError::Zenoh(e.to_string());
    let quoted = |s: &str| serde_json::to_string(s).expect("a string serialises");
    config.insert_json5("transport/auth/usrpwd/user", &quoted(&creds.user)).map_err(zerr)?;
    config.insert_json5("transport/auth/usrpwd/password", &quoted(&creds.password)).map_err(zerr)?;
    if let Some(users) = users {
        config.insert_json5("transport/auth/usrpwd/dictionary_file", &quoted(&users.path.display().to_string())).map_err(zerr)?;
    }
    Ok(())
}

/// The config of a `zenohd` router for the run of `keys`: listens on
/// `listen`, accepts only the users of `users` (read there from
/// `users_path`, the file's path as the router sees it) and applies
/// [`access_control`].
pub fn zenohd_config(keys: &Keys, users: &UsersFile, users_path: &str, listen: &[String]) -> Value {
    json!({
        "mode": "router",
        "listen": {"endpoints": listen},
        "scouting": {"multicast": {"enabled": false}},
        "transport": {
            "auth": {"usrpwd": {"dictionary_file": users_path}},
            "link": {"rx": {"max_message_size": crate::args::MAX_ZENOH_MESSAGE}},
        },
        "access_control": access_control(keys, users),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn users_file(text: &str) -> (PathBuf, Result<UsersFile, StartError>) {
        let path = std::env::temp_dir().join(format!("roved-users-{}-{}", std::process::id(), text.len()));
        std::fs::write(&path, text).unwrap();
        let r = UsersFile::read(&path);
        (path, r)
    }

    #[test]
    fn only_the_learner_may_steer_the_actor() {
        let keys = Keys::new("r").unwrap();
        let owners: Vec<Role> = Role::ALL.into_iter().filter(|r| grants(*r, &keys).put.contains(&keys.control())).collect();
        assert_eq!(owners, vec![Role::Learner]);
        let weights: Vec<Role> = Role::ALL.into_iter().filter(|r| grants(*r, &keys).put.contains(&keys.policy_weights())).collect();
        assert_eq!(weights, vec![Role::Learner]);
        assert!(grants(Role::Monitor, &keys).put.is_empty() && grants(Role::Monitor, &keys).query.is_empty());
        assert_eq!(grants(Role::Oracle, &keys).serve, vec![keys.oracle_query(), keys.oracle_truth()]);
    }

    #[test]
    fn the_access_list_names_only_roles_and_denies_by_default() {
        let (path, users) = users_file("learner:a\nactor:b\n\nstranger:c\n");
        let acl = access_control(&Keys::new("r").unwrap(), &users.unwrap());
        std::fs::remove_file(path).unwrap();
        assert_eq!(acl["default_permission"], "deny");
        let subjects: Vec<&str> = acl["subjects"].as_array().unwrap().iter().map(|s| s["id"].as_str().unwrap()).collect();
        assert_eq!(subjects, vec!["members", "actor", "learner"]);
        assert_eq!(acl["subjects"][0]["usernames"], json!(["learner", "actor"]));
        let text = acl.to_string();
        assert!(!text.contains("stranger") && !text.contains("\"a\"") && text.contains("roved/r/control"), "{text}");
        // Zenoh accepts it.
        let mut c = zenoh::Config::default();
        c.insert_json5("access_control", &text).unwrap();
    }

    #[test]
    fn a_users_file_must_be_well_formed() {
        for (text, why) in [("", "no `user:password`"), ("learner\n", "line 1"), ("learner:\n", "empty"), ("a:1\na:2\n", "second time")] {
            let (path, r) = users_file(text);
            std::fs::remove_file(path).unwrap();
            let e = r.unwrap_err().to_string();
            assert!(e.contains(why) && e.contains("roved-users"), "{text:?}: {e}");
        }
        let missing = UsersFile::read(Path::new("/nonexistent/users")).unwrap_err().to_string();
        assert!(missing.contains("/nonexistent/users") && missing.contains("user:password"), "{missing}");
    }

    #[test]
    fn credentials_come_from_the_environment_or_the_users_file_and_never_show() {
        let (path, users) = users_file(" learner : s3cret \n");
        let users = users.unwrap();
        std::fs::remove_file(path).unwrap();
        let none = |_: &str| None;
        let from_file = Credentials::resolve("learner", Some(&users), &none).unwrap();
        assert_eq!((from_file.user.as_str(), from_file.password.as_str()), ("learner", "s3cret"));
        let env = |k: &str| match k {
            "ROVED_ZENOH_USER" => Some("learner".to_string()),
            "ROVED_ZENOH_PASSWORD" => Some("other".to_string()),
            _ => None,
        };
        assert_eq!(Credentials::resolve("actor", None, &env).unwrap().password, "other");
        let e = Credentials::resolve("actor", Some(&users), &none).unwrap_err().to_string();
        assert!(e.contains("ROVED_ZENOH_PASSWORD") && e.contains("actor:<password>"), "{e}");
        assert!(!format!("{from_file:?} {users:?}").contains("s3cret"));
    }
}
