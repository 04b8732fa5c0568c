//! `a4a-server`: serves robot policies over gRPC (`serve`) and runs them offline (`predict`).

use clap::{Parser, Subcommand};

mod convert;
mod predict;
mod transfer;

/// The a4a inference server.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a model on a safetensors batch of LeRobot-named inputs and write the outputs.
    Predict(predict::PredictArgs),
    /// Convert an Octo checkpoint directory (Flax msgpack) to one with model.safetensors.
    Convert(convert::ConvertArgs),
    /// Turn a stage-one (affordance) checkpoint into the stage-two initialisation, natively.
    Transfer(transfer::TransferArgs),
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Predict(args) => predict::run(args),
        Command::Convert(args) => convert::run(args),
        Command::Transfer(args) => transfer::run(args),
    }
}
