//! The participant's path to the relay, impaired (`--impair` in a room): the MoQ client's
//! QUIC runs over a socket we do not own, so the bad network is a UDP forwarder on
//! loopback between it and the relay. Each way has its own fate draws and bottleneck
//! (`way=` picks which are impaired): loss and delay towards the relay hit what this
//! participant publishes, from it what it receives (`way=down,rate=…` is a slow subscriber).

use std::collections::BinaryHeap;
use std::io;
use std::net::{Ipv4Addr, Ipv6Addr, SocketAddr};
use std::time::{Duration, Instant};

use tokio::net::UdpSocket;

use crate::net::impair::{Bottleneck, Impairment, Rng};
use crate::net::socket::Delayed;

/// At most this many datagrams wait in the delay line; more are lost, as on a full router.
const LINE: usize = 4096;

/// One way of the path: its plan (None: clean), draws and bottleneck.
struct Way {
    plan: Option<Impairment>,
    rng: Rng,
    bottleneck: Option<Bottleneck>,
}

impl Way {
    fn new(plan: &Impairment, on: bool, seed: u64) -> Self {
        Self {
            plan: on.then(|| plan.clone()),
            rng: Rng::new(seed),
            bottleneck: if on { Bottleneck::new(plan) } else { None },
        }
    }

    /// The delays after which copies of a datagram of `bytes` leave (empty: lost).
    fn fate(&mut self, at: Duration, bytes: usize) -> Vec<Duration> {
        let Some(plan) = &self.plan else {
            return vec![Duration::ZERO];
        };
        let b = &mut self.bottleneck;
        plan.fate(at, &mut self.rng)
            .into_iter()
            .filter_map(|d| match b.as_mut() {
                None => Some(d),
                Some(b) => b.admit(at, bytes).map(|done| done - at + d),
            })
            .collect()
    }
}

/// Starts the forwarder to `relay`; returns the address to connect to instead. It runs
/// until the runtime ends (the participant's call).
pub async fn start(relay: SocketAddr, plan: &Impairment, seed: u64) -> io::Result<SocketAddr> {
    let (near, far): (SocketAddr, SocketAddr) = if relay.is_ipv4() {
        (
            (Ipv4Addr::LOCALHOST, 0).into(),
            (Ipv4Addr::UNSPECIFIED, 0).into(),
        )
    } else {
        (
            (Ipv6Addr::LOCALHOST, 0).into(),
            (Ipv6Addr::UNSPECIFIED, 0).into(),
        )
    };
    let client_side = UdpSocket::bind(near).await?;
    let relay_side = UdpSocket::bind(far).await?;
    let addr = client_side.local_addr()?;
    let mut up = Way::new(plan, plan.way.up(), seed);
    let mut down = Way::new(plan, plan.way.down(), seed ^ 0x9e37_79b9_7f4a_7c15);
    tokio::spawn(async move {
        let start = Instant::now();
        let mut client: Option<SocketAddr> = None;
        let mut heap: BinaryHeap<Delayed> = BinaryHeap::new();
        let mut order = 0u64;
        let (mut a, mut b) = (vec![0u8; 65_536], vec![0u8; 65_536]);
        loop {
            let next = heap.peek().map(|d| d.due);
            // (destination, datagram, the way it goes)
            let got: Option<(SocketAddr, usize, bool)> = tokio::select! {
                r = client_side.recv_from(&mut a) => match r {
                    Ok((n, from)) => {
                        client = Some(from);
                        Some((relay, n, true))
                    }
                    Err(_) => None,
                },
                r = relay_side.recv_from(&mut b) => match (r, client) {
                    (Ok((n, from)), Some(c)) if from == relay => Some((c, n, false)),
                    _ => None,
                },
                _ = async {
                    match next {
                        Some(t) => tokio::time::sleep_until(t.into()).await,
                        None => std::future::pending::<()>().await,
                    }
                } => None,
            };
            if let Some((to, n, towards_relay)) = got {
                let (way, bytes) = if towards_relay {
                    (&mut up, &a[..n])
                } else {
                    (&mut down, &b[..n])
                };
                let now = Instant::now();
                for d in way.fate(now - start, n) {
                    if d.is_zero() {
                        send(&client_side, &relay_side, relay, to, bytes);
                    } else if heap.len() < LINE {
                        order += 1;
                        heap.push(Delayed {
                            due: now + d,
                            order,
                            to,
                            bytes: bytes.to_vec(),
                        });
                    }
                }
            }
            let now = Instant::now();
            while heap.peek().is_some_and(|d| d.due <= now) {
                if let Some(d) = heap.pop() {
                    send(&client_side, &relay_side, relay, d.to, &d.bytes);
                }
            }
        }
    });
    Ok(addr)
}

/// Sends towards the relay from the relay side's socket, towards the client from the
/// client side's. A full buffer loses the datagram, as UDP would.
fn send(
    client_side: &UdpSocket,
    relay_side: &UdpSocket,
    relay: SocketAddr,
    to: SocketAddr,
    bytes: &[u8],
) {
    let s = if to == relay { relay_side } else { client_side };
    let _ = s.try_send_to(bytes, to);
}

#[cfg(test)]
mod tests {
    use super::*;

    async fn echo() -> (UdpSocket, SocketAddr) {
        let s = UdpSocket::bind((Ipv4Addr::LOCALHOST, 0)).await.unwrap();
        let a = s.local_addr().unwrap();
        (s, a)
    }

    /// Sends `n` datagrams to the relay through the path and echoes each back: how many
    /// come back.
    async fn round_trips(plan: &str, n: usize) -> usize {
        let (relay, relay_addr) = echo().await;
        let via = start(relay_addr, &Impairment::parse(plan).unwrap(), 7)
            .await
            .unwrap();
        tokio::spawn(async move {
            let mut buf = [0u8; 2048];
            while let Ok((k, from)) = relay.recv_from(&mut buf).await {
                let _ = relay.send_to(&buf[..k], from).await;
            }
        });
        let c = UdpSocket::bind((Ipv4Addr::LOCALHOST, 0)).await.unwrap();
        let mut back = 0;
        let mut buf = [0u8; 2048];
        for i in 0..n {
            c.send_to(&(i as u32).to_le_bytes(), via).await.unwrap();
            if let Ok(Ok((4, _))) =
                tokio::time::timeout(Duration::from_millis(20), c.recv_from(&mut buf)).await
            {
                back += 1;
            }
        }
        back
    }

    #[tokio::test]
    async fn a_clean_path_forwards_both_ways() {
        assert_eq!(round_trips("", 200).await, 200);
    }

    #[tokio::test]
    async fn loss_on_one_way_is_that_way_only() {
        // 30 % each way loses about half the round trips; one way only, about 30 %.
        let both = round_trips("loss=0.3", 300).await as f64 / 300.0;
        let down = round_trips("loss=0.3,way=down", 300).await as f64 / 300.0;
        assert!((both - 0.49).abs() < 0.08, "both ways: {both}");
        assert!((down - 0.7).abs() < 0.08, "down only: {down}");
    }
}
