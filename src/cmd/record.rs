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
    /// AvatarState whole (raw and JSON) every N ticks, and every tick's digest (XXH3-64 of its
    /// bytes), which `replay --mcap` checks bit for bit; 1: every AvatarState whole.
    #[arg(long, value_name = "N", default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..=1000))]
    pub avatar_every: u64,
    /// The JSON views (for Foxglove's plots) of the 1 kHz DeviceState and WrenchCommand every N
    /// samples; their raw channels, which the replay reads, keep every one.
    #[arg(long, value_name = "N", default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..=1000))]
    pub view_every: u64,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    shm_types::ipc::signal::install_termination_handler();
    let summary = recorder::record(&Options {
        out: a.out,
        duration: a.duration,
        prefix: a.prefix,
        quiet: a.quiet,
        compression: a.compression,
        avatar_every: a.avatar_every,
        view_every: a.view_every,
    })?;
    let text = serde_json::to_string_pretty(&summary)?;
    if let Some(path) = &a.summary {
        std::fs::write(path, &text)
            .with_context(|| format!("writing the summary {}", path.display()))?;
    }
    println!("{text}");
    Ok(())
}
