//! The answer cache of the image oracles: every answer the gateway paid
//! for, on disk, keyed by a hash of exactly what was asked (the model, the
//! prompts and their version, the goal, the image bytes). A query asked
//! again (a repeated comparison, or the same one after a gateway restart or
//! a crash between the oracle's answer and the ledger) is answered from
//! here and never paid twice.
//!
//! A comparison's first step is kept too (its text, `answer = "compared"`),
//! so that a crash between the two steps costs no second vision request.
//!
//! The file is JSON lines, one answer per line, appended and synced
//! before the answer is used; a line cut short by a crash is skipped on
//! open (that answer was never used).

use roved_proto::Preference;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

/// A hash of what was asked.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CacheKey([u8; 32]);

impl CacheKey {
    /// The key of a question: each part goes in with its length, so no two
    /// different questions share the bytes that are hashed.
    pub fn of(parts: &[&[u8]]) -> CacheKey {
        let mut h = Sha256::new();
        for p in parts {
            h.update((p.len() as u64).to_le_bytes());
            h.update(p);
        }
        CacheKey(h.finalize().into())
    }

    pub fn hex(&self) -> String {
        self.0.iter().map(|b| format!("{b:02x}")).collect()
    }

    fn from_hex(s: &str) -> Option<CacheKey> {
        if s.len() != 64 || !s.is_ascii() {
            return None;
        }
        let mut out = [0u8; 32];
        for (i, b) in out.iter_mut().enumerate() {
            *b = u8::from_str_radix(&s[2 * i..2 * i + 2], 16).ok()?;
        }
        Some(CacheKey(out))
    }
}

/// What the oracle said: a preference, or that it could not tell (a
/// skipped label, still paid for).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cached {
    Prefer(Preference),
    Unsure,
}

#[derive(Serialize, Deserialize)]
struct Line {
    key: String,
    /// "left", "right", "equal", "unsure", or "compared" (the first step).
    answer: String,
    tokens: u64,
    /// The first step's text (`compared` only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    comparison: Option<String>,
}

fn word(c: Cached) -> &'static str {
    match c {
        Cached::Prefer(Preference::Left) => "left",
        Cached::Prefer(Preference::Right) => "right",
        Cached::Prefer(Preference::Equal) => "equal",
        Cached::Unsure => "unsure",
    }
}

fn parse_word(w: &str) -> Option<Cached> {
    Some(match w {
        "left" => Cached::Prefer(Preference::Left),
        "right" => Cached::Prefer(Preference::Right),
        "equal" => Cached::Prefer(Preference::Equal),
        "unsure" => Cached::Unsure,
        _ => return None,
    })
}

pub struct AnswerCache {
    path: PathBuf,
    file: File,
    answers: HashMap<CacheKey, Cached>,
    comparisons: HashMap<CacheKey, String>,
    /// Lines skipped on open (cut short or unreadable).
    pub skipped: usize,
}

impl AnswerCache {
    /// Opens (or creates) the cache at `path` with what it holds.
    pub fn open(path: &Path) -> std::io::Result<Self> {
        let (mut answers, mut comparisons) = (HashMap::new(), HashMap::new());
        let mut skipped = 0;
        if path.exists() {
            for line in std::fs::read_to_string(path)?.lines().filter(|l| !l.trim().is_empty()) {
                let Some((key, l)) = serde_json::from_str::<Line>(line).ok().and_then(|l| Some((CacheKey::from_hex(&l.key)?, l))) else {
                    skipped += 1;
                    continue;
                };
                match (parse_word(&l.answer), l.comparison) {
                    (Some(a), _) => {
                        answers.insert(key, a);
                        comparisons.remove(&key);
                    }
                    (None, Some(text)) if l.answer == "compared" => {
                        if !answers.contains_key(&key) {
                            comparisons.insert(key, text);
                        }
                    }
                    _ => skipped += 1,
                }
            }
        }
        let mut file = std::fs::OpenOptions::new().create(true).append(true).open(path)?;
        // A torn last line gets its own line end, so the next answer
        // starts a line of its own.
        if std::fs::read(path)?.last().is_some_and(|&b| b != b'\n') {
            file.write_all(b"\n")?;
        }
        Ok(AnswerCache { path: path.to_path_buf(), file, answers, comparisons, skipped })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn get(&self, key: &CacheKey) -> Option<Cached> {
        self.answers.get(key).copied()
    }

    /// The first step's text of a comparison whose answer is not in yet.
    pub fn comparison(&self, key: &CacheKey) -> Option<&str> {
        self.comparisons.get(key).map(String::as_str)
    }

    /// Stores an answer, synced to disk before this returns.
    pub fn put(&mut self, key: CacheKey, answer: Cached, tokens: u64) -> std::io::Result<()> {
        if self.answers.contains_key(&key) {
            return Ok(());
        }
        self.append(&Line { key: key.hex(), answer: word(answer).into(), tokens, comparison: None })?;
        self.answers.insert(key, answer);
        self.comparisons.remove(&key);
        Ok(())
    }

    /// Stores a comparison's first step, synced before this returns.
    pub fn put_comparison(&mut self, key: CacheKey, text: &str, tokens: u64) -> std::io::Result<()> {
        if self.answers.contains_key(&key) || self.comparisons.contains_key(&key) {
            return Ok(());
        }
        self.append(&Line { key: key.hex(), answer: "compared".into(), tokens, comparison: Some(text.to_string()) })?;
        self.comparisons.insert(key, text.to_string());
        Ok(())
    }

    fn append(&mut self, l: &Line) -> std::io::Result<()> {
        let mut line = serde_json::to_string(l).map_err(std::io::Error::other)?;
        line.push('\n');
        self.file.write_all(line.as_bytes())?;
        self.file.sync_data()
    }

    /// Answers held (first steps not counted).
    pub fn len(&self) -> usize {
        self.answers.len()
    }

    pub fn is_empty(&self) -> bool {
        self.answers.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("roved-cache-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn keys_differ_when_any_part_differs_even_by_where_bytes_split() {
        let k = CacheKey::of(&[b"gemini-2.0-flash", b"v1", b"ab", b"c"]);
        assert_eq!(k, CacheKey::of(&[b"gemini-2.0-flash", b"v1", b"ab", b"c"]));
        assert_ne!(k, CacheKey::of(&[b"gemini-2.0-flash", b"v1", b"a", b"bc"]), "the same bytes split elsewhere");
        assert_ne!(k, CacheKey::of(&[b"gemini-2.0-flash", b"v2", b"ab", b"c"]), "another prompt version");
        assert_ne!(k, CacheKey::of(&[b"gemini-1.5-pro", b"v1", b"ab", b"c"]), "another model");
        assert_eq!(CacheKey::from_hex(&k.hex()), Some(k));
    }

    #[test]
    fn answers_survive_a_reopen_and_a_line_torn_by_a_crash_is_skipped() {
        let d = dir("reopen");
        let path = d.join("cache.jsonl");
        let (a, b, c) = (CacheKey::of(&[b"a"]), CacheKey::of(&[b"b"]), CacheKey::of(&[b"c"]));
        {
            let mut cache = AnswerCache::open(&path).unwrap();
            cache.put(a, Cached::Prefer(Preference::Right), 120).unwrap();
            cache.put(b, Cached::Unsure, 80).unwrap();
            cache.put(a, Cached::Prefer(Preference::Left), 1).unwrap();
        }
        // A crash in the middle of the third answer's line.
        let mut f = std::fs::OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(br#"{"key":"00ff","ans"#).unwrap();
        drop(f);
        let mut cache = AnswerCache::open(&path).unwrap();
        assert_eq!((cache.get(&a), cache.get(&b), cache.get(&c)), (Some(Cached::Prefer(Preference::Right)), Some(Cached::Unsure), None));
        assert_eq!((cache.len(), cache.skipped), (2, 1), "the first answer stays; the torn line is skipped");
        cache.put(c, Cached::Prefer(Preference::Left), 5).unwrap();
        let cache = AnswerCache::open(&path).unwrap();
        assert_eq!((cache.get(&c), cache.len(), cache.skipped), (Some(Cached::Prefer(Preference::Left)), 3, 1), "written after the torn line");
    }

    #[test]
    fn a_first_step_is_kept_until_its_answer_comes() {
        let path = dir("first").join("cache.jsonl");
        let k = CacheKey::of(&[b"k"]);
        {
            let mut cache = AnswerCache::open(&path).unwrap();
            cache.put_comparison(k, "Image 2 shows \"more\".\nDone", 40).unwrap();
        }
        let mut cache = AnswerCache::open(&path).unwrap();
        assert_eq!((cache.comparison(&k), cache.get(&k), cache.len()), (Some("Image 2 shows \"more\".\nDone"), None, 0));
        cache.put(k, Cached::Prefer(Preference::Right), 3).unwrap();
        let cache = AnswerCache::open(&path).unwrap();
        assert_eq!((cache.comparison(&k), cache.get(&k)), (None, Some(Cached::Prefer(Preference::Right))), "the answer supersedes it");
    }
}
