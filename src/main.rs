//! The `skydrop` binary: see [`skydrop::cli`].
use clap::Parser;
use skydrop::cli::{run_demo, run_fly, Cli, Command};

fn main() {
    tracing_subscriber::fmt().with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into())).with_writer(std::io::stderr).init();
    let cli = Cli::parse();
    let rt = match tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build() {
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
        }
    });
    std::process::exit(code);
}
