//! The UDP socket under quinn, with an optional simulated bad network on the way out
//! (`--impair`): quinn accepts any `AsyncUdpSocket`, so the impairment sits below QUIC and QUIC
//! sees real loss, reordering and delay. Without impairment it passes datagrams straight on. Delayed datagrams wait in a bounded delay line served
//! by one task; a datagram that finds the line full is lost, as on a congested router.

use std::collections::BinaryHeap;
use std::fmt;
use std::io::{self, IoSliceMut};
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Instant;

use quinn::udp::{RecvMeta, Transmit};
use quinn::{AsyncUdpSocket, Runtime, TokioRuntime, UdpPoller};
use tokio::sync::mpsc;

use super::impair::{Bottleneck, Impairment, Rng};

const DELAY_LINE: usize = 4096;

/// A datagram waiting in a delay line (also the room path's, `room::path`).
pub(crate) struct Delayed {
    pub due: Instant,
    pub order: u64,
    pub to: SocketAddr,
    pub bytes: Vec<u8>,
}

impl PartialEq for Delayed {
    fn eq(&self, o: &Self) -> bool {
        (self.due, self.order) == (o.due, o.order)
    }
}
impl Eq for Delayed {}
impl PartialOrd for Delayed {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Delayed {
    // The heap pops its greatest: the earliest due first.
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        (o.due, o.order).cmp(&(self.due, self.order))
    }
}

pub struct ImpairedSocket {
    inner: Arc<dyn AsyncUdpSocket>,
    plan: Impairment,
    start: Instant,
    /// The fate generator, the delay line's order counter, the bottleneck.
    state: Mutex<(Rng, u64, Option<Bottleneck>)>,
    /// The delay line (None: a clean socket, datagrams go straight out).
    line: Option<mpsc::Sender<Delayed>>,
}

impl fmt::Debug for ImpairedSocket {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ImpairedSocket")
            .field("plan", &self.plan)
            .finish()
    }
}

/// A socket bound to `addr` for quinn: plain, or impaired by `plan` (seeded by `seed`).
/// Call inside a tokio runtime.
pub fn bind(addr: SocketAddr, plan: &Impairment, seed: u64) -> io::Result<Arc<dyn AsyncUdpSocket>> {
    let std_sock = std::net::UdpSocket::bind(addr)?;
    let inner = TokioRuntime.wrap_udp_socket(std_sock)?;
    let line = (!plan.is_clean()).then(|| delay_line(inner.clone()));
    Ok(Arc::new(ImpairedSocket {
        inner,
        plan: plan.clone(),
        start: Instant::now(),
        state: Mutex::new((Rng::new(seed), 0, Bottleneck::new(plan))),
        line,
    }))
}

/// The task sending delayed datagrams when they fall due, earliest first.
fn delay_line(out: Arc<dyn AsyncUdpSocket>) -> mpsc::Sender<Delayed> {
    let (tx, mut rx) = mpsc::channel::<Delayed>(DELAY_LINE);
    tokio::spawn(async move {
        let mut heap = BinaryHeap::new();
        loop {
            let next = heap.peek().map(|d: &Delayed| d.due);
            tokio::select! {
                got = rx.recv() => match got {
                    Some(d) => heap.push(d),
                    None if heap.is_empty() => break,
                    None => {}
                },
                _ = async {
                    match next {
                        Some(t) => tokio::time::sleep_until(t.into()).await,
                        None => std::future::pending::<()>().await,
                    }
                } => {
                    let now = Instant::now();
                    while heap.peek().is_some_and(|d| d.due <= now) {
                        if let Some(d) = heap.pop() {
                            let t = Transmit {
                                destination: d.to,
                                ecn: None,
                                contents: &d.bytes,
                                segment_size: None,
                                src_ip: None,
                            };
                            // A full socket buffer loses the datagram, as UDP would.
                            let _ = out.try_send(&t);
                        }
                    }
                }
            }
        }
    });
    tx
}

impl AsyncUdpSocket for ImpairedSocket {
    fn create_io_poller(self: Arc<Self>) -> Pin<Box<dyn UdpPoller>> {
        self.inner.clone().create_io_poller()
    }

    fn try_send(&self, t: &Transmit) -> io::Result<()> {
        // Sent without ECN marks: a peer that sees ECT echoes three counters in every ACK,
        // several bytes a packet at a few kbit/s, on a path this traffic never congests.
        let t = &Transmit {
            destination: t.destination,
            ecn: None,
            contents: t.contents,
            segment_size: t.segment_size,
            src_ip: t.src_ip,
        };
        let Some(line) = &self.line else {
            return self.inner.try_send(t);
        };
        let now = Instant::now();
        // (delay, order in the line) of each copy that survives.
        let fates: Vec<(std::time::Duration, u64)> = {
            let mut s = self.state.lock().unwrap_or_else(|e| e.into_inner());
            let (rng, order, bottleneck) = &mut *s;
            let at = now - self.start;
            self.plan
                .fate(at, rng)
                .into_iter()
                // The bottleneck sits at the sender's end of the path: queue, then the delays.
                .filter_map(|d| match bottleneck.as_mut() {
                    None => Some(d),
                    Some(b) => {
                        let fate = b.admit(at, t.contents.len());
                        tracing::trace!(
                            target: "facecall::net::impair",
                            "{} B at {:.0} ms: {}",
                            t.contents.len(),
                            at.as_secs_f64() * 1e3,
                            fate.map_or("dropped".to_string(), |done| format!(
                                "out in {:.0} ms",
                                (done - at).as_secs_f64() * 1e3
                            ))
                        );
                        fate.map(|done| done - at + d)
                    }
                })
                .map(|d| {
                    *order += 1;
                    (d, *order)
                })
                .collect()
        };
        for (d, order) in fates {
            if d.is_zero() {
                let _ = self.inner.try_send(t);
                continue;
            }
            let _ = line.try_send(Delayed {
                due: now + d,
                order,
                to: t.destination,
                bytes: t.contents.to_vec(),
            });
        }
        Ok(())
    }

    fn poll_recv(
        &self,
        cx: &mut Context,
        bufs: &mut [IoSliceMut<'_>],
        meta: &mut [RecvMeta],
    ) -> Poll<io::Result<usize>> {
        self.inner.poll_recv(cx, bufs, meta)
    }

    fn local_addr(&self) -> io::Result<SocketAddr> {
        self.inner.local_addr()
    }

    fn max_receive_segments(&self) -> usize {
        self.inner.max_receive_segments()
    }

    fn may_fragment(&self) -> bool {
        self.inner.may_fragment()
    }
}
