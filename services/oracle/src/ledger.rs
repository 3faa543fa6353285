//! The budget ledger: an append-only JSON-lines file with one record per
//! oracle query made. The count of records is the budget used, so the
//! budget holds across restarts; a query already recorded is answered from
//! the ledger without being asked (and charged) again. A query is known
//! by its two segments, in either order, whatever its pair id: a peer that
//! asks the same comparison again, under a new id or with the sides
//! swapped, is answered from the ledger for free. Each record also keeps
//! the two segments' true returns when it was made: a resumed learner's
//! new actor takes the steps after the checkpoint again, with new contents
//! under the same step numbers, and a comparison whose segments no longer
//! hold what was judged is a new query, not a recorded one.
//!
//! The file is locked while a gateway holds it open: a second gateway on
//! the same ledger refuses to start, so two processes can never spend one
//! budget twice.

use roved_proto::{OracleOutcome, SegmentPair, SegmentRef};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

/// What identifies a query: the pair id and both segments (pair ids alone
/// restart with a restarted learner).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct LedgerKey {
    pub pair_id: u64,
    pub left: SegmentRef,
    pub right: SegmentRef,
}

impl LedgerKey {
    pub fn of(p: &SegmentPair) -> Self {
        LedgerKey { pair_id: p.pair_id, left: p.left, right: p.right }
    }
}

#[derive(Serialize, Deserialize)]
struct Record {
    request_id: u64,
    key: LedgerKey,
    outcome: OracleOutcome,
    /// The true returns of `key.left` and `key.right` when it was asked.
    #[serde(default)]
    returns: Option<[f32; 2]>,
}

/// What came of a query, and the true returns of its segments then.
type Judged = (OracleOutcome, Option<[f32; 2]>);

/// A query to record: its key, what came of it, the segments' true returns.
pub type Entry = (LedgerKey, OracleOutcome, Option<[f32; 2]>);

#[derive(Debug, thiserror::Error)]
pub enum LedgerError {
    #[error("oracle ledger {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("oracle ledger {path} is held by another oracle gateway: stop that one first (two gateways must never share one budget)")]
    Locked { path: PathBuf },
    #[error("oracle ledger {path} line {line} is corrupt ({message}); it is the record of queries spent: repair or move it aside only if you mean to reset the budget")]
    Corrupt { path: PathBuf, line: usize, message: String },
}

pub struct Ledger {
    path: PathBuf,
    file: File,
    /// Outcomes and true returns by (left, right) segments.
    answers: HashMap<(SegmentRef, SegmentRef), Judged>,
    used: u64,
}

/// The outcome with the sides swapped.
fn swapped(o: OracleOutcome) -> OracleOutcome {
    use roved_proto::Preference::{Equal, Left, Right};
    match o {
        OracleOutcome::Answered(Left) => OracleOutcome::Answered(Right),
        OracleOutcome::Answered(Right) => OracleOutcome::Answered(Left),
        OracleOutcome::Answered(Equal) => OracleOutcome::Answered(Equal),
        other => other,
    }
}

impl Ledger {
    /// Opens (or creates) the ledger and reads back what it holds.
    pub fn open(path: &Path) -> Result<Self, LedgerError> {
        let io = |source| LedgerError::Io { path: path.to_path_buf(), source };
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let mut answers = HashMap::new();
        let mut used = 0;
        if path.exists() {
            let reader = BufReader::new(File::open(path).map_err(io)?);
            for (i, line) in reader.lines().enumerate() {
                let line = line.map_err(io)?;
                if line.trim().is_empty() {
                    continue;
                }
                let rec: Record =
                    serde_json::from_str(&line).map_err(|e| LedgerError::Corrupt { path: path.to_path_buf(), line: i + 1, message: e.to_string() })?;
                answers.insert((rec.key.left, rec.key.right), (rec.outcome, rec.returns));
                used += 1;
            }
        }
        let file = OpenOptions::new().create(true).append(true).open(path).map_err(io)?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => return Err(LedgerError::Locked { path: path.to_path_buf() }),
            Err(std::fs::TryLockError::Error(e)) => return Err(io(e)),
        }
        Ok(Ledger { path: path.to_path_buf(), file, answers, used })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn used(&self) -> u64 {
        self.used
    }

    /// The recorded outcome of this comparison, asked either way round,
    /// unless its segments' true returns are now known (`returns`) and
    /// differ from those it was judged on.
    pub fn recorded(&self, key: &LedgerKey, returns: Option<[f32; 2]>) -> Option<OracleOutcome> {
        let same = |then: Option<[f32; 2]>, now: Option<[f32; 2]>| match (then, now) {
            (Some(a), Some(b)) => a[0].to_bits() == b[0].to_bits() && a[1].to_bits() == b[1].to_bits(),
            _ => true,
        };
        if let Some((o, then)) = self.answers.get(&(key.left, key.right)) {
            return same(*then, returns).then_some(*o);
        }
        let (o, then) = self.answers.get(&(key.right, key.left))?;
        same(*then, returns.map(|[l, r]| [r, l])).then_some(swapped(*o))
    }

    /// Appends the records and syncs them to disk before returning.
    pub fn append(&mut self, request_id: u64, records: &[Entry]) -> std::io::Result<()> {
        if records.is_empty() {
            return Ok(());
        }
        let mut text = String::new();
        for (key, outcome, returns) in records {
            text.push_str(&serde_json::to_string(&Record { request_id, key: *key, outcome: *outcome, returns: *returns }).expect("record serialises"));
            text.push('\n');
        }
        self.file.write_all(text.as_bytes())?;
        self.file.sync_data()?;
        for (key, outcome, returns) in records {
            // A comparison asked again on new contents replaces its record
            // either way round.
            self.answers.remove(&(key.right, key.left));
            self.answers.insert((key.left, key.right), (*outcome, *returns));
        }
        self.used += records.len() as u64;
        Ok(())
    }
}
