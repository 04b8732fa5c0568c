//! `a4a-server`: serves robot policies over gRPC (`serve`) and runs them offline (`predict`).

use std::sync::Arc;

use a4a_server::config::{FileConfig, ServeArgs};
use a4a_server::reload::{PlanLoader, Reloader};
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
    Serve(Box<ServeArgs>),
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
/// How long mimalloc keeps freed pages before handing them back to the kernel, unless
/// `MIMALLOC_PURGE_DELAY` says otherwise. Its default (1 s in mimalloc 3, 10 ms in 2) is shorter
/// than the gaps in which π0's prefix-sized buffers lie unused (the ten expert steps, the time
/// between two requests): they went back to the kernel and were page-faulted in again, zeroed
/// huge page by huge page (13% of a real-size chunk in the kernel; one `bench` run took 921k page
/// faults at 10 ms, 188k at 1 s, 100k at 10 s, 88k never purging). Ten seconds keep them across
/// chunks and the requests of a control loop; an idle server (or a reload's old weights) still
/// hands them back, after ten times that for arena memory.
#[cfg(feature = "mimalloc")]
const PURGE_DELAY_MS: std::ffi::c_long = 10_000;

#[cfg(feature = "mimalloc")]
fn tune_allocator() {
    // `mi_option_purge_delay` in mimalloc's option enum (v2 and v3), which the Rust bindings do
    // not name; checked against its documented defaults before it is changed.
    const PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_some() {
        return;
    }
    // SAFETY: reading and setting an option has no preconditions.
    unsafe {
        if matches!(libmimalloc_sys::mi_option_get(PURGE_DELAY), 10 | 1000) {
            libmimalloc_sys::mi_option_set(PURGE_DELAY, PURGE_DELAY_MS);
        } else {
            tracing::warn!("mimalloc's purge delay is not where this build expects it; left as it is");
        }
    }
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    #[cfg(feature = "mimalloc")]
    tune_allocator();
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
        Command::Serve(args) => serve(*args),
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
    // Hosts of one machine kind differ (AMX, AVX-512 BF16, AVX-512F only): say which kernel runs.
    tracing::info!(host = %a4a_models::nn::gemm::describe(), "cpu");
    let models = a4a_server::config::load(&plan, embedded.as_ref())?;
    let loader = Arc::new(PlanLoader::new(&plan, embedded.as_ref())?);
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().context("starting tokio")?;
    let served = runtime.block_on(async {
        let signal = shutdown_signal();
        let hangups = hangup_signal();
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
        server.reloader().set_loader(loader);
        let reloads = tokio::spawn(reload_on_hangup(hangups, Arc::clone(server.reloader())));
        server.run_until(signal).await?;
        reloads.abort();
        anyhow::Ok(())
    });
    // Dropping the runtime would wait for every blocking task (a preprocessing job, the join
    // of a model thread stuck in one kernel); the drain has already answered their callers.
    runtime.shutdown_timeout(RUNTIME_SHUTDOWN);
    drop(embedded);
    served
}

/// How long the runtime gets to stop its tasks after the drain (see `server.rs` for the rest of
/// the one-second budget after the drain deadline).
const RUNTIME_SHUTDOWN: std::time::Duration = std::time::Duration::from_millis(100);

/// SIGHUP's stream, if there is one.
#[cfg(unix)]
type Hangups = Option<tokio::signal::unix::Signal>;
/// No SIGHUP here: hot reload only through the admin RPC.
#[cfg(not(unix))]
type Hangups = Option<std::convert::Infallible>;

/// SIGHUP's stream, registered now so that a SIGHUP during warm-up does not end the process
/// (its default action).
fn hangup_signal() -> Hangups {
    #[cfg(unix)]
    match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()) {
        Ok(s) => Some(s),
        Err(e) => {
            tracing::error!(error = %e, "cannot listen for SIGHUP; hot reload only through the admin RPC");
            None
        }
    }
    #[cfg(not(unix))]
    None
}

/// Reloads every model on each SIGHUP (docs/operations.md, "Hot reload"); the reloader logs and
/// counts each outcome.
async fn reload_on_hangup(hangups: Hangups, reloader: Arc<Reloader>) {
    #[cfg(unix)]
    {
        let Some(mut hangups) = hangups else { return };
        while hangups.recv().await.is_some() {
            tracing::info!("SIGHUP: reloading every model");
            if let Err(e) = reloader.reload(&[]).await {
                tracing::error!(error = %e, "reload refused");
            }
        }
    }
    #[cfg(not(unix))]
    let _ = (hangups, reloader);
}

/// Resolves on SIGINT or SIGTERM. The handlers are registered when this is called (before the
/// models warm up), not when the future is first polled, so that no early signal kills the
/// process without a drain.
fn shutdown_signal() -> impl std::future::Future<Output = ()> {
    #[cfg(unix)]
    let term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate());
    #[cfg(unix)]
    let int = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::interrupt());
    async move {
        #[cfg(unix)]
        {
            let wait = |s: std::io::Result<tokio::signal::unix::Signal>, name: &'static str| async move {
                match s {
                    Ok(mut s) => {
                        s.recv().await;
                        tracing::info!("{name}");
                    }
                    Err(e) => {
                        tracing::error!(error = %e, "cannot listen for {name}");
                        std::future::pending::<()>().await;
                    }
                }
            };
            tokio::select! {
                _ = wait(term, "SIGTERM") => {}
                _ = wait(int, "SIGINT") => {}
            }
        }
        #[cfg(not(unix))]
        {
            if let Err(e) = tokio::signal::ctrl_c().await {
                tracing::error!(error = %e, "cannot listen for Ctrl-C");
                std::future::pending::<()>().await;
            }
            tracing::info!("Ctrl-C");
        }
    }
}
