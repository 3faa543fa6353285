//! The label journal: every answered round is appended (and synced) before
//! the learner trains on it, so that labels bought after the last
//! checkpoint survive a crash: a resumed learner takes the journaled rounds
//! that came after its checkpoint again, instead of asking (and paying)
//! for new ones. After each checkpoint the journal starts empty, so it
//! holds at most the rounds between two checkpoints.
//!
//! Records are a little-endian u32 length and the round in roved's wire
//! encoding; a record cut short by a crash mid-write is dropped on open.

use crate::feedback::JournaledRound;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

pub struct Journal {
    path: PathBuf,
    file: File,
}

impl Journal {
    /// Opens (or creates) the journal at `path` and reads its whole records.
    pub fn open(path: &Path) -> std::io::Result<(Self, Vec<JournaledRound>)> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        let bytes = std::fs::read(path).unwrap_or_default();
        let (mut rounds, mut at) = (Vec::new(), 0usize);
        while let Some(len) = bytes.get(at..at + 4).map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")) as usize) {
            let Some(body) = bytes.get(at + 4..at + 4 + len) else { break };
            match roved_proto::decode::<JournaledRound>(body) {
                Ok(r) => rounds.push(r),
                Err(e) => {
                    tracing::warn!(path = %path.display(), error = %e, "label journal: an unreadable record and what follows are dropped");
                    break;
                }
            }
            at += 4 + len;
        }
        // Appends always go to the end, also after `set_len`.
        let file = OpenOptions::new().create(true).append(true).open(path)?;
        // Drop a torn tail, so that new records follow the last whole one.
        file.set_len(at as u64)?;
        Ok((Journal { path: path.to_path_buf(), file }, rounds))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends a round and syncs it to disk.
    pub fn append(&mut self, r: &JournaledRound) -> std::io::Result<()> {
        let body = roved_proto::encode(r);
        let len = u32::try_from(body.len()).map_err(|_| std::io::Error::other("a journal record over 4 GiB"))?;
        let mut rec = Vec::with_capacity(4 + body.len());
        rec.extend_from_slice(&len.to_le_bytes());
        rec.extend_from_slice(&body);
        self.file.write_all(&rec)?;
        self.file.sync_data()
    }

    /// Empties the journal (after a checkpoint holds what it held).
    pub fn clear(&mut self) -> std::io::Result<()> {
        self.file.set_len(0)?;
        self.file.sync_data()
    }
}
