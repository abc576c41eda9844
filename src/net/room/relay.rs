//! The relay: moq-relay's library in this process, on QUIC at the given address with a
//! certificate it makes for itself. It admits any path (rooms are named by 80 bits of their
//! code's hash, and what they carry is sealed end to end: the relay is trusted with timing
//! and sizes only). Relays cluster by dialling another (`cluster_root`): a participant on
//! either reaches the rooms of both.

use std::net::SocketAddr;

use anyhow::{Context, Result};

/// The process-wide TLS crypto for moq (ours, for the direct calls, names its own).
pub fn install_crypto() {
    let _ = moq_tokio::rustls::crypto::aws_lc_rs::default_provider().install_default();
}

pub struct Relay {
    pub addr: SocketAddr,
    shutdown: moq_relay::shutdown::Trigger,
    task: tokio::task::JoinHandle<Result<()>>,
}

impl Relay {
    /// Binds and starts the relay on the current tokio runtime.
    pub async fn start(bind: SocketAddr, cluster_root: Option<SocketAddr>) -> Result<Self> {
        install_crypto();
        let mut config = moq_relay::Config::default();
        config.listen.bind = Some(moq_tokio::listen::Bind::Addr(bind));
        config.listen.tls.generate = vec!["localhost".into()];
        config.auth.public = vec![moq_auth::Pattern::all()];
        // A self-made certificate on the other relay too: the media is sealed end to end.
        config.connect.tls.insecure = Some(true);
        if let Some(root) = cluster_root {
            config.cluster.connect =
                vec![moq_relay::cluster::Peer::new(format!("https://{root}/"))];
        }
        let relay = moq_relay::Relay::load(config)
            .await
            .with_context(|| format!("relay: cannot start on {bind}"))?;
        let addr = relay.quic_addr()?;
        let shutdown = relay.shutdown_trigger().clone();
        let task = tokio::spawn(relay.with_signals(false).run());
        Ok(Self {
            addr,
            shutdown,
            task,
        })
    }

    /// Runs until the relay stops (an error) or the process is stopped.
    pub async fn wait(self) -> Result<()> {
        self.task.await?
    }

    pub fn stop(&self) {
        self.shutdown.start();
    }
}
