use std::net::SocketAddr;

use clap::Args;

#[derive(Args)]
pub struct RelayArgs {
    /// Where the relay listens (QUIC), e.g. 0.0.0.0:4443 (port 0: any free port).
    #[arg(long, default_value = "0.0.0.0:4443")]
    bind: String,
    /// Another relay to cluster with: participants on either reach the rooms of both.
    #[arg(long)]
    cluster_root: Option<String>,
}

fn addr(s: &str, what: &str) -> anyhow::Result<SocketAddr> {
    use std::net::ToSocketAddrs;
    s.to_socket_addrs()
        .map_err(|e| anyhow::anyhow!("relay: {what} {s}: {e}"))?
        .next()
        .ok_or_else(|| anyhow::anyhow!("relay: {what} {s}: no address"))
}

impl RelayArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let bind = addr(&self.bind, "--bind")?;
        let root = self
            .cluster_root
            .as_deref()
            .map(|r| addr(r, "--cluster-root"))
            .transpose()?;
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()?;
        rt.block_on(async {
            let relay = facecall::net::room::relay::Relay::start(bind, root).await?;
            println!("{}", serde_json::json!({"relay": relay.addr.to_string()}));
            match root {
                Some(r) => eprintln!("relay: on {} (QUIC), clustered with {r}", relay.addr),
                None => eprintln!("relay: on {} (QUIC)", relay.addr),
            }
            tokio::select! {
                r = relay.wait() => r,
                _ = tokio::signal::ctrl_c() => {
                    eprintln!("relay: stopping");
                    Ok(())
                }
            }
        })
    }
}
