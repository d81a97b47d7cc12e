//! `manikin`: one command-line tool for the service, its attached processes and its offline tools.
//! Each subcommand lives in `cmd/`; errors reach here as `anyhow` and leave with status 2 (bad input)
//! or 1 (failure at run time).

use clap::{Parser, Subcommand};

mod cmd;

#[derive(Parser)]
#[command(name = "manikin", version, about = "Passive control of a virtual manikin (Rennuit et al., IROS 2005)")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Forward kinematics and Jacobians of a URDF at given joint values, as JSON.
    Fk(cmd::fk::Args),
    /// Write the embedded anthropometric manikin as URDF.
    Model(cmd::model::Args),
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Fk(a) => cmd::fk::run(a),
        Command::Model(a) => cmd::model::run(a),
    };
    if let Err(e) = result {
        eprintln!("manikin: error: {e:#}");
        std::process::exit(cmd::exit_code(&e));
    }
}
