//! The quinn shell: endpoints, TLS (a fresh self-signed certificate per listener, pinned by the
//! caller through the pairing code), the pairing handshake on the control stream, and the
//! listener's door (one caller; wrong codes and latecomers refused before any media).

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};
use quinn::crypto::rustls::{QuicClientConfig, QuicServerConfig};
use quinn::{
    Connection, Endpoint, EndpointConfig, RecvStream, SendStream, TransportConfig, VarInt,
};
use rustls::pki_types::{CertificateDer, PrivateKeyDer, PrivatePkcs8KeyDer, ServerName, UnixTime};
use tokio::time::timeout;

use super::control::{Control, VERSION};
use super::impair::Impairment;
use super::pairing::{
    fingerprint, proof_wait, Gate, PairingCode, Verdict, EXPORTER_LABEL, PROOF_RTTS,
};
use super::socket;

/// 2: voice (its datagrams, `Bye` with the voice count, `Clock`, `Heard`). 3: the
/// progressive setup (`Ready` with the setup's generation, frames with its parity bit, the
/// predicted mesh and the table-less quick reference in setups).
pub const ALPN: &[u8] = b"facecall/3";
/// Application close codes.
pub const CLOSE_BYE: u32 = 0;
pub const CLOSE_WRONG_CODE: u32 = 1;
pub const CLOSE_CODE_EXHAUSTED: u32 = 2;
pub const CLOSE_PROTOCOL: u32 = 3;
/// The QUIC handshake's bound. Before it completes there is no round-trip measure; quinn's
/// idle timeout ends a handshake that hears nothing, and this one that hears but never ends.
const HANDSHAKE_LIMIT: Duration = Duration::from_secs(20);
/// Callers greeted at once (quinn's own door holds `max_incoming` more): a caller who stays
/// silent holds one place for at most its proof wait, and the real caller gets another.
const MAX_GREETING: usize = 8;

#[derive(Clone, Debug)]
pub struct LinkConfig {
    pub impair: Impairment,
    pub seed: u64,
    /// The call ends when nothing arrives for this long.
    pub idle_timeout: Duration,
    pub keep_alive: Duration,
}

impl Default for LinkConfig {
    fn default() -> Self {
        Self {
            impair: Impairment::default(),
            seed: 1,
            idle_timeout: Duration::from_secs(15),
            keep_alive: Duration::from_secs(2),
        }
    }
}

// rustls 0.23.48 deprecates its ring provider for lacking post-quantum key exchange; the
// aws-lc-rs one has it but needs a C toolchain build of AWS-LC. Classical X25519 it is, for now.
#[allow(deprecated)]
fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

fn transport(cfg: &LinkConfig, peer_bidi: u32) -> Result<Arc<TransportConfig>> {
    let mut t = TransportConfig::default();
    t.max_concurrent_bidi_streams(VarInt::from_u32(peer_bidi))
        .max_concurrent_uni_streams(VarInt::from_u32(4))
        .max_idle_timeout(Some(cfg.idle_timeout.try_into().context("idle timeout")?))
        .keep_alive_interval(Some(cfg.keep_alive))
        .datagram_receive_buffer_size(Some(64 * 1024))
        // A second or two of media at the highest rates: older frames are worth less than
        // the newest, and quinn drops the oldest first.
        .datagram_send_buffer_size(8 * 1024)
        // Path MTU probes are 1.2-1.5 kB each: more than a second of media, for packets that
        // never come near 1200 bytes.
        .mtu_discovery_config(None);
    // Acknowledge every few packets, not each one: at ~25 packets a second a packet's worth of
    // ACK is a large share of the rate.
    let mut ack = quinn::AckFrequencyConfig::default();
    ack.ack_eliciting_threshold(VarInt::from_u32(10))
        .max_ack_delay(Some(Duration::from_millis(200)));
    t.ack_frequency_config(Some(ack));
    Ok(Arc::new(t))
}

fn endpoint_config() -> EndpointConfig {
    let mut e = EndpointConfig::default();
    // One connection per endpoint: connection IDs would only add bytes to every packet.
    e.cid_generator(|| Box::new(NoConnectionIds));
    e
}

/// Zero-length connection IDs: the four-tuple identifies the one connection.
struct NoConnectionIds;

impl quinn::ConnectionIdGenerator for NoConnectionIds {
    fn generate_cid(&mut self) -> quinn::ConnectionId {
        quinn::ConnectionId::new(&[])
    }
    fn cid_len(&self) -> usize {
        0
    }
    fn cid_lifetime(&self) -> Option<Duration> {
        None
    }
}

/// Checks the listener's certificate against the code's fingerprint (no CA involved), and the
/// handshake signature against that certificate.
#[derive(Debug)]
struct PinnedCert {
    fingerprint: [u8; 8],
    provider: Arc<rustls::crypto::CryptoProvider>,
}

impl rustls::client::danger::ServerCertVerifier for PinnedCert {
    fn verify_server_cert(
        &self,
        end_entity: &CertificateDer<'_>,
        _intermediates: &[CertificateDer<'_>],
        _server_name: &ServerName<'_>,
        _ocsp: &[u8],
        _now: UnixTime,
    ) -> Result<rustls::client::danger::ServerCertVerified, rustls::Error> {
        if fingerprint(end_entity.as_ref()) == self.fingerprint {
            Ok(rustls::client::danger::ServerCertVerified::assertion())
        } else {
            Err(rustls::Error::InvalidCertificate(
                rustls::CertificateError::ApplicationVerificationFailure,
            ))
        }
    }

    fn verify_tls12_signature(
        &self,
        _message: &[u8],
        _cert: &CertificateDer<'_>,
        _dss: &rustls::DigitallySignedStruct,
    ) -> Result<rustls::client::danger::HandshakeSignatureValid, rustls::Error> {
        Err(rustls::Error::PeerIncompatible(
            rustls::PeerIncompatible::Tls12NotOffered,
        ))
    }

    fn verify_tls13_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &rustls::DigitallySignedStruct,
    ) -> Result<rustls::client::danger::HandshakeSignatureValid, rustls::Error> {
        rustls::crypto::verify_tls13_signature(
            message,
            cert,
            dss,
            &self.provider.signature_verification_algorithms,
        )
    }

    fn supported_verify_schemes(&self) -> Vec<rustls::SignatureScheme> {
        self.provider
            .signature_verification_algorithms
            .supported_schemes()
    }
}

/// The paired connection and its control stream.
pub struct Session {
    pub endpoint: Endpoint,
    pub conn: Connection,
    pub ctl_send: SendStream,
    pub ctl_recv: RecvStream,
    pub is_listener: bool,
}

pub async fn read_control(recv: &mut RecvStream) -> Result<Option<Control>> {
    let mut head = [0u8; 3];
    match recv.read_exact(&mut head).await {
        Ok(()) => {}
        Err(quinn::ReadExactError::FinishedEarly(0)) => return Ok(None),
        Err(e) => return Err(anyhow!("control stream: {e}")),
    }
    let n = Control::body_len(head)?;
    let mut body = vec![0u8; n];
    recv.read_exact(&mut body)
        .await
        .map_err(|e| anyhow!("control stream: {e}"))?;
    Control::decode(head[0], &body).map(Some)
}

pub async fn write_control(send: &mut SendStream, m: &Control) -> Result<()> {
    send.write_all(&m.encode())
        .await
        .map_err(|e| anyhow!("control stream: {e}"))
}

pub struct Listener {
    endpoint: Endpoint,
    gate: Gate,
    pub code: PairingCode,
    pub addr: SocketAddr,
}

impl Listener {
    /// Binds `addr` with a fresh certificate and code. Call inside a tokio runtime.
    pub fn bind(addr: SocketAddr, cfg: &LinkConfig) -> Result<Self> {
        let cert = rcgen::generate_simple_self_signed(vec!["facecall".into()])
            .context("making the listener's certificate")?;
        let cert_der = CertificateDer::from(cert.cert.der().to_vec());
        let key = PrivateKeyDer::Pkcs8(PrivatePkcs8KeyDer::from(cert.signing_key.serialize_der()));
        let mut secret = [0u8; 4];
        ring::rand::SecureRandom::fill(&ring::rand::SystemRandom::new(), &mut secret)
            .map_err(|_| anyhow!("no system randomness for the pairing secret"))?;
        let code = PairingCode::new(cert_der.as_ref(), secret);
        let mut tls = rustls::ServerConfig::builder_with_provider(provider())
            .with_protocol_versions(&[&rustls::version::TLS13])?
            .with_no_client_auth()
            .with_single_cert(vec![cert_der], key)?;
        tls.alpn_protocols = vec![ALPN.to_vec()];
        tls.max_early_data_size = 0;
        let mut server = quinn::ServerConfig::with_crypto(Arc::new(
            QuicServerConfig::try_from(tls).context("QUIC server TLS")?,
        ));
        server.transport_config(transport(cfg, 1)?);
        // Handshakes waiting at the door: bounded, so a flood of Initials costs bounded memory.
        server.max_incoming(8);
        let sock = socket::bind(addr, &cfg.impair, cfg.seed)
            .with_context(|| format!("cannot listen on {addr}"))?;
        let endpoint = Endpoint::new_with_abstract_socket(
            endpoint_config(),
            Some(server),
            sock,
            Arc::new(quinn::TokioRuntime),
        )?;
        let addr = endpoint.local_addr()?;
        Ok(Self {
            endpoint,
            gate: Gate::new(code),
            code,
            addr,
        })
    }

    /// Waits for the caller with the code. Callers are greeted side by side (one slow or
    /// silent caller does not hold the door); wrong codes are refused and logged; after the
    /// call is taken every later caller is refused at the QUIC level.
    pub async fn accept(mut self) -> Result<Session> {
        let mut greeting = tokio::task::JoinSet::new();
        loop {
            let greeted = tokio::select! {
                incoming = self.endpoint.accept() => {
                    let Some(incoming) = incoming else {
                        bail!("the listening endpoint closed");
                    };
                    if greeting.len() >= MAX_GREETING {
                        tracing::warn!("refused {}: {MAX_GREETING} callers at the door", incoming.remote_address());
                        incoming.refuse();
                    } else {
                        greeting.spawn(greet(incoming));
                    }
                    continue;
                }
                Some(done) = greeting.join_next() => match done {
                    Ok(g) => g,
                    Err(e) => {
                        tracing::warn!("a greeting ended: {e}");
                        continue;
                    }
                },
            };
            let (remote, conn, mut send, recv, proof) = match greeted {
                Ok(g) => g,
                Err(e) => {
                    tracing::warn!("{e:#}");
                    continue;
                }
            };
            let mut ex = [0u8; 32];
            conn.export_keying_material(&mut ex, EXPORTER_LABEL, b"")
                .map_err(|_| anyhow!("TLS exporter unavailable"))?;
            match self.gate.knock(&ex, &proof) {
                Verdict::Accept => {
                    write_control(&mut send, &Control::Welcome).await?;
                    // Those still at the door are dropped (closed), and everyone after the
                    // caller is turned away at the QUIC level.
                    greeting.abort_all();
                    let endpoint = self.endpoint.clone();
                    tokio::spawn(async move {
                        while let Some(inc) = endpoint.accept().await {
                            tracing::warn!(
                                "refused {}: the call is already taken",
                                inc.remote_address()
                            );
                            inc.refuse();
                        }
                    });
                    return Ok(Session {
                        endpoint: self.endpoint,
                        conn,
                        ctl_send: send,
                        ctl_recv: recv,
                        is_listener: true,
                    });
                }
                Verdict::WrongCode | Verdict::Busy => {
                    tracing::warn!("refused {remote}: wrong pairing code");
                    conn.close(VarInt::from_u32(CLOSE_WRONG_CODE), b"wrong pairing code");
                }
                Verdict::Exhausted => {
                    conn.close(VarInt::from_u32(CLOSE_CODE_EXHAUSTED), b"code given up");
                    bail!(
                        "{} wrong pairing codes: the code is given up; listen again for a new one",
                        self.gate.failures
                    );
                }
            }
        }
    }
}

/// What a caller at the door has said: its connection, the control stream and its proof.
type Greeted = (SocketAddr, Connection, SendStream, RecvStream, [u8; 32]);

/// One caller at the door: the QUIC handshake, then its hello with the pairing proof,
/// waited for as many round trips as QUIC's loss recovery may need (`proof_wait`).
async fn greet(incoming: quinn::Incoming) -> Result<Greeted> {
    let remote = incoming.remote_address();
    let started = std::time::Instant::now();
    let connecting = incoming
        .accept()
        .with_context(|| format!("refused {remote}"))?;
    let conn = match timeout(HANDSHAKE_LIMIT, connecting).await {
        Ok(Ok(c)) => c,
        Ok(Err(e)) => bail!(
            "handshake with {remote} failed after {}: {e}",
            since(started)
        ),
        Err(_) => bail!(
            "handshake with {remote} did not complete in {}",
            since(started)
        ),
    };
    let rtt = conn.rtt();
    let wait = proof_wait(rtt);
    let hello = timeout(wait, async {
        let (send, mut recv) = conn.accept_bi().await?;
        let m = read_control(&mut recv).await?;
        anyhow::Ok((send, recv, m))
    })
    .await;
    let (send, recv, m) = match hello {
        Ok(Ok(x)) => x,
        Ok(Err(e)) => {
            conn.close(VarInt::from_u32(CLOSE_PROTOCOL), b"no pairing proof");
            bail!("{remote}: no pairing proof ({e})");
        }
        Err(_) => {
            conn.close(VarInt::from_u32(CLOSE_PROTOCOL), b"no pairing proof");
            bail!("{remote}: no pairing proof in {}", tried(&conn, rtt, wait));
        }
    };
    match m {
        Some(Control::Hello { version, proof }) if version == VERSION => {
            Ok((remote, conn, send, recv, proof))
        }
        Some(Control::Hello { version, .. }) => {
            conn.close(VarInt::from_u32(CLOSE_PROTOCOL), b"protocol version");
            bail!("{remote}: protocol version {version}, ours {VERSION}");
        }
        _ => {
            conn.close(VarInt::from_u32(CLOSE_PROTOCOL), b"expected hello");
            bail!("{remote}: its first message was not a hello");
        }
    }
}

/// Seconds since `t`, for messages.
fn since(t: std::time::Instant) -> String {
    format!("{:.1} s", t.elapsed().as_secs_f64())
}

/// How long a wait on `conn` lasted, the round trip it was counted in, and what QUIC lost
/// meanwhile, for messages.
fn tried(conn: &Connection, rtt: Duration, wait: Duration) -> String {
    format!(
        "{:.1} s ({PROOF_RTTS} round trips of {} ms, within {}..{} s; QUIC resent {} lost packets)",
        wait.as_secs_f64(),
        rtt.as_millis(),
        super::pairing::PROOF_WAIT_MIN.as_secs(),
        super::pairing::PROOF_WAIT_MAX.as_secs(),
        conn.stats().path.lost_packets
    )
}

/// Calls the listener at `addr` that gave out `code`.
pub async fn connect(code: &PairingCode, addr: SocketAddr, cfg: &LinkConfig) -> Result<Session> {
    let mut tls = rustls::ClientConfig::builder_with_provider(provider())
        .with_protocol_versions(&[&rustls::version::TLS13])?
        .dangerous()
        .with_custom_certificate_verifier(Arc::new(PinnedCert {
            fingerprint: code.fingerprint,
            provider: provider(),
        }))
        .with_no_client_auth();
    tls.alpn_protocols = vec![ALPN.to_vec()];
    tls.enable_early_data = false;
    let mut client = quinn::ClientConfig::new(Arc::new(
        QuicClientConfig::try_from(tls).context("QUIC client TLS")?,
    ));
    client.transport_config(transport(cfg, 0)?);
    let bind: SocketAddr = if addr.is_ipv6() {
        "[::]:0".parse()?
    } else {
        "0.0.0.0:0".parse()?
    };
    let sock = socket::bind(bind, &cfg.impair, cfg.seed)?;
    let endpoint = Endpoint::new_with_abstract_socket(
        endpoint_config(),
        None,
        sock,
        Arc::new(quinn::TokioRuntime),
    )?;
    let connecting = endpoint
        .connect_with(client, addr, "facecall")
        .with_context(|| format!("cannot call {addr}"))?;
    let started = std::time::Instant::now();
    let conn = match timeout(HANDSHAKE_LIMIT, connecting).await {
        Err(_) | Ok(Err(quinn::ConnectionError::TimedOut)) => {
            bail!("no answer from {addr} in {}", since(started))
        }
        Ok(Err(e)) => return Err(refusal(e, addr)),
        Ok(Ok(c)) => c,
    };
    let mut ex = [0u8; 32];
    conn.export_keying_material(&mut ex, EXPORTER_LABEL, b"")
        .map_err(|_| anyhow!("TLS exporter unavailable"))?;
    let (mut send, mut recv) = conn.open_bi().await.map_err(|e| refusal(e, addr))?;
    write_control(
        &mut send,
        &Control::Hello {
            version: VERSION,
            proof: code.proof(&ex),
        },
    )
    .await?;
    let rtt = conn.rtt();
    let wait = proof_wait(rtt);
    let reply = timeout(wait, read_control(&mut recv)).await;
    match reply {
        Ok(Ok(Some(Control::Welcome))) => Ok(Session {
            endpoint,
            conn,
            ctl_send: send,
            ctl_recv: recv,
            is_listener: false,
        }),
        Ok(Ok(other)) => bail!("{addr} answered {other:?} to the pairing proof"),
        Ok(Err(e)) => match conn.close_reason() {
            Some(r) => Err(refusal(r, addr)),
            None => Err(e),
        },
        Err(_) => bail!(
            "{addr} did not answer the pairing proof in {}",
            tried(&conn, rtt, wait)
        ),
    }
}

/// One line for why a call did not go through.
/// `PORT` (on every interface) or `ADDR:PORT`.
pub fn parse_listen(s: &str) -> Result<SocketAddr> {
    if let Ok(port) = s.trim().parse::<u16>() {
        return Ok(SocketAddr::from(([0, 0, 0, 0], port)));
    }
    s.trim()
        .parse()
        .with_context(|| format!("{s}: expected PORT or ADDR:PORT"))
}

/// The address other machines reach this one at (the route to the internet's source
/// address; nothing is sent).
pub fn outward_ip() -> Option<std::net::IpAddr> {
    let s = std::net::UdpSocket::bind("0.0.0.0:0").ok()?;
    s.connect("192.0.2.1:9").ok()?;
    s.local_addr().ok().map(|a| a.ip())
}

/// `CODE@HOST:PORT`, as a listener prints it: the code checked, the host looked up.
pub fn parse_peer(s: &str) -> Result<(PairingCode, SocketAddr)> {
    use std::net::ToSocketAddrs;
    let (code, host) = s
        .trim()
        .rsplit_once('@')
        .with_context(|| format!("'{s}': expected CODE@HOST:PORT, as the listener printed it"))?;
    let code = PairingCode::parse(code)?;
    let addr = host
        .to_socket_addrs()
        .with_context(|| format!("'{host}': not a HOST:PORT"))?
        .next()
        .with_context(|| format!("'{host}': no address"))?;
    Ok((code, addr))
}

pub fn refusal(e: quinn::ConnectionError, addr: SocketAddr) -> anyhow::Error {
    use quinn::ConnectionError as E;
    match &e {
        E::ApplicationClosed(c) if c.error_code == VarInt::from_u32(CLOSE_WRONG_CODE) => {
            anyhow!("{addr} refused the call: wrong pairing code")
        }
        E::ApplicationClosed(c) if c.error_code == VarInt::from_u32(CLOSE_CODE_EXHAUSTED) => {
            anyhow!("{addr} refused the call: too many wrong codes, the code is given up")
        }
        E::ConnectionClosed(c) if c.error_code == quinn::TransportErrorCode::CONNECTION_REFUSED => {
            anyhow!("{addr} refused the call: someone else is already in it")
        }
        // Our verifier's refusal surfaces as a TLS alert, locally or from the peer.
        E::TransportError(_) | E::ConnectionClosed(_) if e.to_string().contains("certificate") => {
            anyhow!(
                "{addr}: its certificate does not match the pairing code (a wrong code, or someone in between)"
            )
        }
        E::TimedOut => anyhow!("{addr} stopped answering"),
        _ => anyhow!("call to {addr}: {e}"),
    }
}
