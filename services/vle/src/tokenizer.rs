//! CLIP's byte-pair-encoding tokenizer (Radford et al. 2021), as OpenAI's
//! `clip.simple_tokenizer.SimpleTokenizer` and open_clip define it; LIV and
//! DecisionNCE use it unchanged.
//!
//! Text is cleaned (HTML entities decoded twice, runs of whitespace made one
//! space, trimmed, lower-cased), split by CLIP's pattern (contractions,
//! letter runs, single digits, other non-space runs), each piece's UTF-8
//! bytes mapped to printable characters, and merged by the 48,894 ranked
//! merges; the vocabulary is the 256 byte characters, the same with the
//! word-end mark `</w>`, one token per merge, then the start and end
//! tokens (49,408 in all). [`ClipTokenizer::tokenize`] gives the model's
//! 77 ids: start, the text's ids, end, zeros; a longer text is cut and its
//! last id made the end token.
//!
//! Not ported: `ftfy.fix_text` (repairs of mis-decoded text); texts that
//! need it tokenize differently from the reference.

use regex::Regex;
use std::collections::HashMap;
use std::io::Read;
use std::path::Path;

/// Tokens per text of every CLIP text tower.
pub const CONTEXT_LENGTH: usize = 77;
/// Merges of `bpe_simple_vocab_16e6` that CLIP uses (49,152 - 256 - 2).
const MERGES: usize = 48_894;

#[derive(Debug, thiserror::Error)]
pub enum TokenizerError {
    #[error("CLIP merges file {path}: {message} (expected OpenAI's bpe_simple_vocab_16e6.txt[.gz] or a Hugging Face CLIP merges.txt; services/vle/assets/clip-bpe-merges.txt.gz is one)")]
    Merges { path: String, message: String },
}

pub struct ClipTokenizer {
    byte_chars: [char; 256],
    ranks: HashMap<(String, String), usize>,
    encoder: HashMap<String, u32>,
    pattern: Regex,
    pub start: u32,
    pub end: u32,
}

/// GPT-2's reversible map from bytes to printable characters: printable
/// Latin-1 bytes map to themselves, the others to code points from 256 on.
/// The order (printable ones first) is the vocabulary's.
fn byte_chars() -> ([char; 256], Vec<u8>) {
    let mut order: Vec<u8> = (b'!'..=b'~').chain(0xA1..=0xAC).chain(0xAE..=0xFF).collect();
    let mut chars = ['\0'; 256];
    for &b in &order {
        chars[b as usize] = char::from(b);
    }
    let mut next = 256u32;
    for b in 0..=255u8 {
        if !order.contains(&b) {
            order.push(b);
            chars[b as usize] = char::from_u32(next).expect("valid code point");
            next += 1;
        }
    }
    (chars, order)
}

impl ClipTokenizer {
    /// Reads the merges from `path` (gzip if it ends in `.gz`); the first
    /// line is a header, the next 48,894 are merges `a b`.
    pub fn from_file(path: &Path) -> Result<Self, TokenizerError> {
        let bad = |message: String| TokenizerError::Merges { path: path.display().to_string(), message };
        let raw = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
        let text = if path.extension().is_some_and(|e| e == "gz") {
            let mut s = String::new();
            flate2::read::GzDecoder::new(&raw[..]).read_to_string(&mut s).map_err(|e| bad(format!("not gzip UTF-8 text: {e}")))?;
            s
        } else {
            String::from_utf8(raw).map_err(|e| bad(format!("not UTF-8: {e}")))?
        };
        let merges: Vec<(String, String)> = text
            .split('\n')
            .skip(1)
            .take_while(|line| !line.is_empty())
            .take(MERGES)
            .enumerate()
            .map(|(i, line)| {
                let mut parts = line.split_whitespace();
                match (parts.next(), parts.next(), parts.next()) {
                    (Some(a), Some(b), None) => Ok((a.to_string(), b.to_string())),
                    _ => Err(bad(format!("line {} is {line:?}, not a merge `a b`", i + 2))),
                }
            })
            .collect::<Result<_, _>>()?;
        if merges.len() != MERGES {
            return Err(bad(format!("{} merges, CLIP needs {MERGES}", merges.len())));
        }
        Ok(Self::from_merges(merges))
    }

    /// The tokenizer of the merges shipped in `services/vle/assets`.
    pub fn bundled() -> Result<Self, TokenizerError> {
        Self::from_file(&Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/clip-bpe-merges.txt.gz"))
    }

    fn from_merges(merges: Vec<(String, String)>) -> Self {
        let (byte_chars, order) = byte_chars();
        let mut vocab: Vec<String> = order.iter().map(|&b| byte_chars[b as usize].to_string()).collect();
        vocab.extend(order.iter().map(|&b| format!("{}</w>", byte_chars[b as usize])));
        vocab.extend(merges.iter().map(|(a, b)| format!("{a}{b}")));
        vocab.push("<start_of_text>".into());
        vocab.push("<end_of_text>".into());
        let encoder: HashMap<String, u32> = vocab.into_iter().enumerate().map(|(i, t)| (t, i as u32)).collect();
        let ranks = merges.into_iter().enumerate().map(|(i, m)| (m, i)).collect();
        let pattern = Regex::new(r"(?i)<start_of_text>|<end_of_text>|'s|'t|'re|'ve|'m|'ll|'d|\p{L}+|\p{N}|[^\s\p{L}\p{N}]+").expect("valid pattern");
        let (start, end) = (encoder["<start_of_text>"], encoder["<end_of_text>"]);
        ClipTokenizer { byte_chars, ranks, encoder, pattern, start, end }
    }

    pub fn vocab_size(&self) -> usize {
        self.encoder.len()
    }

    /// The merged symbols of one pre-token (already byte-mapped).
    fn bpe(&self, piece: &str) -> Vec<String> {
        let chars: Vec<char> = piece.chars().collect();
        let mut word: Vec<String> = chars.iter().map(|c| c.to_string()).collect();
        if let Some(last) = word.last_mut() {
            last.push_str("</w>");
        }
        loop {
            // The adjacent pair of lowest rank, if any pair is a merge.
            let best =
                word.windows(2).filter_map(|w| self.ranks.get(&(w[0].clone(), w[1].clone())).map(|&r| (r, w[0].clone(), w[1].clone()))).min_by_key(|x| x.0);
            let Some((_, first, second)) = best else { break };
            let mut merged = Vec::with_capacity(word.len());
            let mut i = 0;
            while i < word.len() {
                if i + 1 < word.len() && word[i] == first && word[i + 1] == second {
                    merged.push(format!("{first}{second}"));
                    i += 2;
                } else {
                    merged.push(std::mem::take(&mut word[i]));
                    i += 1;
                }
            }
            word = merged;
            if word.len() == 1 {
                break;
            }
        }
        word
    }

    /// The text's token ids, without start and end tokens.
    pub fn encode(&self, text: &str) -> Vec<u32> {
        let cleaned = clean(text);
        let mut ids = Vec::new();
        for m in self.pattern.find_iter(&cleaned) {
            let mapped: String = m.as_str().bytes().map(|b| self.byte_chars[b as usize]).collect();
            for symbol in self.bpe(&mapped) {
                // Every symbol is a byte character or a merge result, all in the vocabulary.
                ids.push(self.encoder[&symbol]);
            }
        }
        ids
    }

    /// The 77 ids a CLIP text tower takes for `text`.
    pub fn tokenize(&self, text: &str) -> [u32; CONTEXT_LENGTH] {
        // start, ids, end; cut to 77 with the end token kept last, as the reference.
        let mut out = [0u32; CONTEXT_LENGTH];
        let ids = self.encode(text);
        let n = ids.len().min(CONTEXT_LENGTH - 2);
        out[0] = self.start;
        out[1..1 + n].copy_from_slice(&ids[..n]);
        out[1 + n] = self.end;
        out
    }
}

/// CLIP's cleaning without ftfy: HTML entities decoded twice, whitespace
/// runs collapsed, trimmed, lower-cased.
fn clean(text: &str) -> String {
    let text = unescape_html(&unescape_html(text));
    text.split_whitespace().collect::<Vec<_>>().join(" ").to_lowercase()
}

/// The HTML entities a task sentence can hold: the named ones of XML and
/// a few common others, and numeric `&#N;` / `&#xH;`.
fn unescape_html(s: &str) -> String {
    const NAMED: [(&str, &str); 9] = [
        ("amp", "&"),
        ("lt", "<"),
        ("gt", ">"),
        ("quot", "\""),
        ("apos", "'"),
        ("nbsp", "\u{a0}"),
        ("ndash", "\u{2013}"),
        ("mdash", "\u{2014}"),
        ("hellip", "\u{2026}"),
    ];
    let mut out = String::with_capacity(s.len());
    let mut rest = s;
    while let Some(at) = rest.find('&') {
        out.push_str(&rest[..at]);
        rest = &rest[at..];
        let decoded = rest[1..].find(';').filter(|&end| end <= 10).and_then(|end| {
            let name = &rest[1..1 + end];
            let value = if let Some(num) = name.strip_prefix("#x").or_else(|| name.strip_prefix("#X")) {
                u32::from_str_radix(num, 16).ok().and_then(char::from_u32).map(String::from)
            } else if let Some(num) = name.strip_prefix('#') {
                num.parse::<u32>().ok().and_then(char::from_u32).map(String::from)
            } else {
                NAMED.iter().find(|(n, _)| *n == name).map(|(_, v)| v.to_string())
            };
            value.map(|v| (v, end + 2))
        });
        match decoded {
            Some((v, len)) => {
                out.push_str(&v);
                rest = &rest[len..];
            }
            None => {
                out.push('&');
                rest = &rest[1..];
            }
        }
    }
    out.push_str(rest);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bytes_map_to_256_distinct_characters() {
        let (chars, order) = byte_chars();
        let mut seen: Vec<char> = chars.to_vec();
        seen.sort();
        seen.dedup();
        assert_eq!(seen.len(), 256);
        assert_eq!((chars[b'a' as usize], chars[b' ' as usize], chars[0]), ('a', '\u{120}', '\u{100}'));
        assert_eq!(order.len(), 256);
    }

    #[test]
    fn html_and_whitespace_are_cleaned() {
        assert_eq!(clean("  A &amp;amp; B\t&lt;x&gt; &#65;&#x42; &bogus; & "), "a & b <x> ab &bogus; &");
    }

    #[test]
    fn a_wrong_merges_file_is_refused_with_the_fix() {
        let dir = std::env::temp_dir().join(format!("roved-tok-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("merges.txt");
        std::fs::write(&f, "#version: 0.2\ni n\nt h\n").unwrap();
        let e = ClipTokenizer::from_file(&f).err().unwrap().to_string();
        assert!(e.contains("merges.txt") && e.contains("2 merges, CLIP needs 48894") && e.contains("bpe_simple_vocab_16e6"), "{e}");
        std::fs::write(&f, "#version: 0.2\ni n x\n").unwrap();
        assert!(ClipTokenizer::from_file(&f).err().unwrap().to_string().contains("line 2"));
        assert!(ClipTokenizer::from_file(&dir.join("none.txt")).err().unwrap().to_string().contains("none.txt"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
