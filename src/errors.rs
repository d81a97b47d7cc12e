//! How `manikin` fails: bad input (a file, a flag, a recording) exits 2 with what and where, a
//! failure at run time exits 1.

/// Exit status for an error: 2 when any cause in its chain is bad input ([`BadInputError`],
/// also under added context), 1 otherwise.
pub fn exit_code(e: &anyhow::Error) -> i32 {
    if e.chain().any(|c| {
        c.is::<BadInputError>()
            || c.is::<service::config::ConfigError>()
            || c.is::<recording::Refused>()
            || c.is::<bridge::Refused>()
    }) {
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
