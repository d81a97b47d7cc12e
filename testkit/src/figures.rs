//! Figures that regenerate. A test that measures a figure the docs quote publishes it with
//! [`figure!`](crate::figure): `figure!("contacts.fig8_overlap_mm", format!("{:.3} mm", overlap))`.
//!
//! - With `MANIKIN_FIGURES=DIR` set (as `scripts/refresh-figures` runs the tests), the figure is
//!   appended to `DIR/<test binary>-<pid>.jsonl` with the command that reproduces it; the script
//!   then writes `docs/generated/figures.md` and the values between the docs' markers
//!   `<!-- fig:KEY -->…<!-- /fig -->`.
//! - Without it (every ordinary run, CI's included), the test fails when
//!   `docs/generated/figures.md` has no row for the key: a figure the docs lost, or one never
//!   published, is found by the test that measures it.

use std::fmt::Display;
use std::io::Write;
use std::path::{Path, PathBuf};

/// The environment variable naming the directory figures are written to.
pub const ENV: &str = "MANIKIN_FIGURES";

/// Where a figure comes from: filled in by [`figure!`](crate::figure) in the test's own crate.
#[doc(hidden)]
pub struct Origin {
    /// The test's package (`CARGO_PKG_NAME`).
    pub package: &'static str,
    /// The test target (`CARGO_CRATE_NAME`).
    pub target: &'static str,
    /// The test package's manifest directory (to find `docs/generated/`).
    pub manifest_dir: &'static str,
    /// Whether the test is an integration test (`CARGO_TARGET_TMPDIR` is set for those and for
    /// benchmarks only); otherwise a unit test of the package's library.
    pub integration: bool,
}

/// Publishes `value` as the figure `key` (see the module doc). Called through [`figure!`](crate::figure).
#[doc(hidden)]
pub fn publish(origin: &Origin, key: &str, value: impl Display) {
    let value = value.to_string();
    assert!(
        valid_key(key),
        "figure key `{key}`: lowercase letters, digits, `_` and `.` only, with an area before the first `.`"
    );
    // libtest names each test's thread after the test's path in its binary.
    let test = std::thread::current().name().unwrap_or("").to_string();
    let command = if origin.integration {
        format!(
            "cargo test --workspace --test {} -- --exact {test}",
            origin.target
        )
    } else {
        format!("cargo test -p {} --lib -- --exact {test}", origin.package)
    };
    match std::env::var_os(ENV) {
        Some(dir) => write(Path::new(&dir), origin, key, &value, &command),
        None => check(origin, key, &value),
    }
}

fn valid_key(key: &str) -> bool {
    key.split_once('.')
        .is_some_and(|(area, rest)| !area.is_empty() && !rest.is_empty())
        && key
            .chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_' || c == '.')
}

fn write(dir: &Path, origin: &Origin, key: &str, value: &str, command: &str) {
    let line = serde_json::json!({
        "key": key, "value": value, "command": command, "package": origin.package,
    });
    std::fs::create_dir_all(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    let file = dir.join(format!("{}-{}.jsonl", origin.target, std::process::id()));
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&file)
        .unwrap_or_else(|e| panic!("{}: {e}", file.display()));
    writeln!(f, "{line}").unwrap_or_else(|e| panic!("{}: {e}", file.display()));
}

/// The generated table, found from the test package's directory upwards.
fn table(origin: &Origin) -> PathBuf {
    Path::new(origin.manifest_dir)
        .ancestors()
        .map(|d| d.join("docs/generated/figures.md"))
        .find(|p| p.exists())
        .unwrap_or_else(|| {
            panic!(
                "no docs/generated/figures.md above {}: run scripts/refresh-figures",
                origin.manifest_dir
            )
        })
}

fn check(origin: &Origin, key: &str, value: &str) {
    let path = table(origin);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let row = format!("| `{key}` |");
    assert!(
        text.lines().any(|l| l.starts_with(&row)),
        "{} has no row for the figure `{key}` (measured now: {value}): run scripts/refresh-figures",
        path.display()
    );
}

/// `figure!(key, value)`: publishes a measured figure the docs quote (see [`figures`](crate::figures)).
#[macro_export]
macro_rules! figure {
    ($key:expr, $value:expr) => {
        $crate::figures::publish(
            &$crate::figures::Origin {
                package: env!("CARGO_PKG_NAME"),
                target: env!("CARGO_CRATE_NAME"),
                manifest_dir: env!("CARGO_MANIFEST_DIR"),
                integration: option_env!("CARGO_TARGET_TMPDIR").is_some(),
            },
            $key,
            $value,
        )
    };
}

#[cfg(test)]
mod tests {
    use super::valid_key;

    #[test]
    fn keys_have_an_area_and_plain_characters() {
        assert!(valid_key("contacts.fig8_overlap_mm"));
        assert!(valid_key("a.b.c"));
        assert!(!valid_key("nodot"));
        assert!(!valid_key(".x"));
        assert!(!valid_key("x."));
        assert!(!valid_key("Contacts.x"));
        assert!(!valid_key("contacts.x y"));
    }
}
