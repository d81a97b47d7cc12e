//! Recordings of a manikin instance: [`layout`] (the MCAP file's channels, schemas and metadata,
//! and reading a file back), [`foxglove`] (the links and skins for Foxglove's 3-D panel), [`recorder`] (every sample of the five services and the service's
//! configuration into a file, losing nothing) and [`replay`] (a recording's inputs fed back through
//! the service's own tick, every output compared bit for bit).

pub mod foxglove;
pub mod layout;
pub mod recorder;
pub mod replay;

/// A file or a recording that cannot be used, said as such (the CLI exits 2 on it).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct Refused(pub String);

/// A [`Refused`] error.
pub(crate) fn refused(msg: impl Into<String>) -> anyhow::Error {
    anyhow::Error::new(Refused(msg.into()))
}
