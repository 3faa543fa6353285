//! The wire format of roved — the only place where messages that cross Zenoh
//! are defined.
//!
//! Every payload is a MessagePack (rmp-serde) array `[schema_version, body]`.
//! [`encode`] writes it; [`decode`] checks the size limit and the schema
//! version before it decodes the body, and returns a typed [`DecodeError`]
//! for every way an input can be wrong. It never panics.
//!
//! Key expressions live in [`keys`], namespaced by run id.

pub mod keys;
pub mod le;
pub mod messages;

pub use keys::Keys;
pub use messages::*;

use serde::{de::DeserializeOwned, Deserialize, Serialize};

/// Version of the message schema. Bump it on any incompatible change.
pub const SCHEMA_VERSION: u16 = 7;

/// Largest payload any service accepts (64 MiB); larger inputs are refused
/// before any decoding work is done.
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;

/// Why a payload could not be decoded.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum DecodeError {
    #[error("message of {size} bytes is over the {limit}-byte limit")]
    TooLarge { size: usize, limit: usize },
    #[error("message ends early (truncated)")]
    Truncated,
    #[error("schema version {found} is not the supported version {expected}")]
    UnknownVersion { found: u16, expected: u16 },
    #[error("malformed message: {0}")]
    Malformed(String),
    #[error("{0} trailing bytes after the message")]
    TrailingBytes(usize),
}

#[derive(Serialize)]
struct EnvelopeRef<'a, T>(u16, &'a T);

#[derive(Deserialize)]
struct Header(u16, serde::de::IgnoredAny);

#[derive(Deserialize)]
struct Envelope<T>(serde::de::IgnoredAny, T);

/// Encodes a message with the current schema version.
pub fn encode<T: Serialize>(msg: &T) -> Vec<u8> {
    // Serialising plain data into a Vec cannot fail: every type here is
    // serde-derived with no fallible custom serialisers.
    rmp_serde::to_vec(&EnvelopeRef(SCHEMA_VERSION, msg)).expect("encoding into memory")
}

/// Decodes a message, checking size, version, truncation and trailing bytes.
pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, DecodeError> {
    decode_with_limit(bytes, MAX_MESSAGE_BYTES)
}

/// [`decode`] with an explicit size limit.
pub fn decode_with_limit<T: DeserializeOwned>(bytes: &[u8], limit: usize) -> Result<T, DecodeError> {
    if bytes.len() > limit {
        return Err(DecodeError::TooLarge { size: bytes.len(), limit });
    }
    let Header(version, _) = from_slice_exact::<Header>(bytes)?;
    if version != SCHEMA_VERSION {
        return Err(DecodeError::UnknownVersion { found: version, expected: SCHEMA_VERSION });
    }
    let Envelope(_, body) = from_slice_exact::<Envelope<T>>(bytes)?;
    Ok(body)
}

fn from_slice_exact<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, DecodeError> {
    let mut de = rmp_serde::Deserializer::new(bytes);
    let value = T::deserialize(&mut de).map_err(classify)?;
    let rest = de.into_inner().len();
    if rest != 0 {
        return Err(DecodeError::TrailingBytes(rest));
    }
    Ok(value)
}

fn classify(e: rmp_serde::decode::Error) -> DecodeError {
    use rmp_serde::decode::Error as E;
    match &e {
        E::InvalidMarkerRead(io) | E::InvalidDataRead(io) if io.kind() == std::io::ErrorKind::UnexpectedEof => DecodeError::Truncated,
        E::LengthMismatch(_) => DecodeError::Truncated,
        _ => {
            // rmp reports a short string/bin body as a generic error too.
            let text = e.to_string();
            if text.contains("failed to fill whole buffer") || text.contains("UnexpectedEof") {
                DecodeError::Truncated
            } else {
                DecodeError::Malformed(text)
            }
        }
    }
}

#[cfg(test)]
mod tests;
