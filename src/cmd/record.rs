//! `manikin record`: every sample of an instance's five services, and the configuration the
//! service publishes, into an MCAP file (`recording::recorder`); prints what was recorded and lost.

use std::path::PathBuf;

use anyhow::Context;
use recording::recorder::{self, Options};

#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// The MCAP file to write (replaced if it exists). It appears once the recorder is
    /// subscribed to every service, so a `serve` started after it is recorded from its first tick.
    #[arg(long, value_name = "FILE.mcap")]
    pub out: PathBuf,
    /// Stop after this many seconds (default: at SIGINT/SIGTERM).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// The instance to record.
    #[arg(long, value_name = "NAME", default_value = "manikin")]
    pub prefix: String,
    /// Also write the JSON summary (samples and samples lost per channel) to this file.
    #[arg(long, value_name = "FILE")]
    pub summary: Option<PathBuf>,
    /// Print nothing but the summary.
    #[arg(long)]
    pub quiet: bool,
    /// The chunks' compression: zstd (default) or none.
    #[arg(long, value_enum, default_value_t = recorder::Compression::Zstd)]
    pub compression: recorder::Compression,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    shm_types::ipc::signal::install_termination_handler();
    let summary = recorder::record(&Options {
        out: a.out,
        duration: a.duration,
        prefix: a.prefix,
        quiet: a.quiet,
        compression: a.compression,
    })?;
    let text = serde_json::to_string_pretty(&summary)?;
    if let Some(path) = &a.summary {
        std::fs::write(path, &text)
            .with_context(|| format!("writing the summary {}", path.display()))?;
    }
    println!("{text}");
    Ok(())
}
