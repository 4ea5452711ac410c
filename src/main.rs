//! The `skydrop` binary: see [`skydrop::cli`].
use clap::Parser;
use skydrop::cli::{
    run_average, run_demo, run_envelope, run_eval, run_fly, run_plot, run_train, Cli, Command,
};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    if matches!(
        cli.cmd,
        Command::Train(_) | Command::Eval(_) | Command::Envelope(_)
    ) {
        // At these network sizes candle's matmul is about 2x faster on one thread than on
        // two (measured: docs/hp-fast.md); eval runs its own worker per core instead.
        for var in ["RAYON_NUM_THREADS", "CANDLE_NUM_THREADS"] {
            if std::env::var_os(var).is_none() {
                std::env::set_var(var, "1");
            }
        }
    }
    let rt = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("error: cannot start the async runtime: {e}");
            std::process::exit(3);
        }
    };
    let code = rt.block_on(async move {
        match cli.cmd {
            Command::Demo(a) => run_demo(a).await,
            Command::Fly(a) => run_fly(a).await,
            Command::Train(a) => {
                // Ctrl-C asks the loop to checkpoint and stop.
                let stop = Arc::new(AtomicBool::new(false));
                let s2 = stop.clone();
                tokio::spawn(async move {
                    if tokio::signal::ctrl_c().await.is_ok() {
                        eprintln!("\ninterrupt: checkpointing...");
                        s2.store(true, Ordering::Relaxed);
                    }
                });
                tokio::task::spawn_blocking(move || run_train(a, stop))
                    .await
                    .unwrap_or(3)
            }
            Command::Eval(a) => tokio::task::spawn_blocking(move || run_eval(a))
                .await
                .unwrap_or(3),
            Command::Envelope(a) => tokio::task::spawn_blocking(move || run_envelope(a))
                .await
                .unwrap_or(3),
            Command::Plot(a) => run_plot(a),
            Command::Average(a) => run_average(a),
        }
    });
    std::process::exit(code);
}
