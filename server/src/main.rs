//! `a4a-server`: serves robot policies over gRPC (`serve`) and runs them offline (`predict`).

use a4a_server::config::{FileConfig, ServeArgs};
use anyhow::Context;
use clap::{Parser, Subcommand};

/// Forwards allocate and free tensors of many megabytes per layer; the system allocator hands
/// those back to the kernel and page-faults them in again on every call (docs/benchmarks.md).
#[cfg(feature = "mimalloc")]
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

mod bench;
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
    /// Serve models over gRPC (a4a.v1.PolicyService, health, reflection) with metrics.
    Serve(ServeArgs),
    /// Run a model on a safetensors batch of LeRobot-named inputs and write the outputs.
    Predict(predict::PredictArgs),
    /// Convert an Octo checkpoint directory (Flax msgpack) to one with model.safetensors.
    Convert(convert::ConvertArgs),
    /// Turn a stage-one (affordance) checkpoint into the stage-two initialisation, natively.
    Transfer(transfer::TransferArgs),
    /// Time `prepare` + `forward` of a safetensors batch (one JSON line per run).
    Bench(bench::BenchArgs),
}

/// Errors end the process with one line (the cause chain joined by `: `): anyhow's `Debug` form
/// would add a backtrace whenever `RUST_BACKTRACE` is set, which helps no operator.
fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    match run(Cli::parse().command) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("Error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Serve(args) => serve(args),
        Command::Predict(args) => predict::run(args),
        Command::Convert(args) => convert::run(args),
        Command::Transfer(args) => transfer::run(args),
        Command::Bench(args) => bench::run(args),
    }
}

fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let file = args.config.as_deref().map(FileConfig::read).transpose()?;
    let plan = args.plan(file.as_ref())?;
    let options = args.server_options()?;
    let embedded = if plan.iter().any(|m| matches!(m.source, a4a_server::config::ModelSource::Embedded(_))) {
        let e = a4a_server::embedded::Materialized::create().context("writing out the embedded models")?;
        tracing::info!(
            models = ?e.models.iter().map(|(n, _)| n).collect::<Vec<_>>(),
            dir = %e.root().display(),
            "no model configured: serving the embedded default models"
        );
        Some(e)
    } else {
        None
    };
    let models = a4a_server::config::load(&plan, embedded.as_ref())?;
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().context("starting tokio")?;
    runtime.block_on(async {
        let _metrics = if args.no_metrics {
            None
        } else {
            let handle = a4a_server::metrics::install()?;
            let tls = options.security.tls.as_deref();
            let listener = a4a_server::exporter::serve(args.metrics_addr, handle, tls).await?;
            tracing::info!(addr = %listener.local_addr(), tls = tls.is_some(), "metrics");
            Some(listener)
        };
        let server = a4a_server::start(models, options).await?;
        server.run_until(shutdown_signal()).await?;
        anyhow::Ok(())
    })?;
    drop(embedded);
    Ok(())
}

/// Resolves on SIGINT or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!(error = %e, "cannot listen for SIGINT");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => tracing::info!("SIGINT"),
        _ = term => tracing::info!("SIGTERM"),
    }
}
