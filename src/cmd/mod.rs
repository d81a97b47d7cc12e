//! The subcommands of `manikin`, one module each.

pub mod bench;
pub mod bridge;
pub mod common;
pub mod demo;
pub mod device_sim;
pub mod fk;
pub mod mocap;
pub mod model;
pub mod plot;
pub mod record;
pub mod recording;
pub mod replay;
pub mod replay_mcap;
pub mod serve;
pub mod view;
pub mod watch;

/// Exit status for an error: 2 when any cause in its chain is bad input ([`BadInputError`],
/// also under added context), 1 otherwise.
pub fn exit_code(e: &anyhow::Error) -> i32 {
    if e
        .chain()
        .any(|c| c.is::<BadInputError>() || c.is::<service::config::ConfigError>())
    {
        2
    } else {
        1
    }
}

/// An error message that is bad input (exit status 2).
#[derive(Debug)]
pub struct BadInputError(pub String);

impl std::fmt::Display for BadInputError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for BadInputError {}

/// Shorthand: a bad-input error with a message.
pub fn bad_input(msg: impl Into<String>) -> anyhow::Error {
    anyhow::Error::new(BadInputError(msg.into()))
}
