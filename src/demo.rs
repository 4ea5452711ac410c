//! `skydrop demo`: the built-in SITL in-process, in lockstep, on a free loopback UDP port.

use skydrop_sitl::fc::FcConfig;
use skydrop_sitl::preset::Preset;
use skydrop_sitl::scenario::{SimParams, StartKind};
use skydrop_sitl::server::{Server, ServerConfig};
use tokio::sync::oneshot;

/// A running in-process SITL.
pub struct SitlHandle {
    /// Connection string for the companion (`udpout:127.0.0.1:PORT`).
    pub conn: String,
    /// Stops the server.
    stop: Option<oneshot::Sender<()>>,
    /// The server task.
    task: tokio::task::JoinHandle<()>,
}

impl SitlHandle {
    /// Stops the SITL and waits for it.
    pub async fn stop(mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        let _ = (&mut self.task).await;
    }
}

/// Starts a lockstep SITL of `preset` flying scenario `seed`, listening on 127.0.0.1:0 (UDP).
pub async fn start_sitl(preset: Preset, sim: SimParams, seed: u32) -> anyhow::Result<SitlHandle> {
    let mut fc = FcConfig::new(preset);
    fc.sim = sim;
    fc.lockstep = true;
    let scenario = fc.generate(seed as u64, StartKind::Guidance);
    let mut cfg = ServerConfig::new(fc, scenario);
    cfg.tcp = vec![];
    cfg.out = vec![];
    cfg.udpin = vec!["127.0.0.1:0".parse()?];
    let server = Server::bind(cfg).await?;
    let addr = server
        .addrs()
        .udpin
        .first()
        .copied()
        .ok_or_else(|| anyhow::anyhow!("the SITL bound no UDP port"))?;
    let (tx, rx) = oneshot::channel();
    let task = tokio::spawn(async move {
        let _ = server
            .run(async {
                let _ = rx.await;
            })
            .await;
    });
    Ok(SitlHandle {
        conn: format!("udpout:{addr}"),
        stop: Some(tx),
        task,
    })
}
