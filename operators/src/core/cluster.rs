//! Authenticated setup of a multi-process dataflow.
//!
//! timely's own cluster setup accepts whoever connects first as the process it claims to be,
//! panics on a connection that sends nothing useful, and retries a missing peer forever. This
//! module connects the processes itself, proves every connection with an HMAC-SHA256 challenge
//! over a shared secret before any data flows, gives up at a deadline with an error naming the
//! peer, and then hands the connected sockets to timely
//! (`initialize_networking_from_sockets`), so the dataflow itself is timely's as before.
//!
//! **What is protected**: a process joins only if it knows the secret (`WKSP_CLUSTER_SECRET`,
//! the same on every process), and both ends of each connection prove it, so neither a stray
//! client nor a fake process 0 gets in. **What is not**: after the handshake the frames travel
//! in plain text and are not integrity-checked, so a network that can be eavesdropped or
//! tampered with needs a tunnel (WireGuard, SSH). Without a secret the handshake still runs
//! with an empty key, which stops port scans and strays but not another local user, and so
//! every address must then be a loopback address.
//!
//! The handshake, for each pair `i > j` (process `i` dials process `j`, as in timely):
//!
//! | step | who | bytes |
//! |---|---|---|
//! | 1 | j → i | [`MAGIC`], `nonce_j` (32), `j` (u64 LE), `n` (u64 LE) |
//! | 2 | i → j | [`MAGIC`], `i` (u64 LE), `nonce_i` (32), `HMAC(key, "dial" ‖ nonce_j ‖ nonce_i ‖ i ‖ j ‖ n)` (32) |
//! | 3 | j → i | `1` and `HMAC(key, "answer" ‖ nonce_i ‖ nonce_j ‖ j ‖ i ‖ n)` (32), or `0` (refused) |
//!
//! Fresh nonces on both sides rule out replays, and the two labels rule out reflecting one
//! side's proof back at it. The listener proves one connection at a time, each within
//! `handshake_timeout` however slowly its bytes come, refuses a bad one with a one-line
//! warning on stderr and goes on waiting for its real peers; so a stray delays the setup by at
//! most that timeout. A dialer that gets no greeting in time dials again until the deadline;
//! one whose peer refuses it, or fails to prove the secret, stops with an error.

use std::any::Any;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use hmac::{Hmac, KeyInit, Mac};
use sha2::Sha256;
use timely::communication::Hooks;
use timely::communication::allocator::zero_copy::initialize::initialize_networking_from_sockets;
use timely::communication::allocator::{AllocatorBuilder, ProcessBuilder};

use crate::core::error::{Error, Result};

/// The first bytes of every handshake message: a connection that does not start with them is
/// not a wksp process of this protocol version.
pub const MAGIC: &[u8; 16] = b"WKSP-CLUSTER-V1\n";
/// The environment variable the CLI reads the shared secret from (never a flag: command
/// lines show in `ps`).
pub const SECRET_ENV: &str = "WKSP_CLUSTER_SECRET";

type HmacSha256 = Hmac<Sha256>;

/// How the processes of a cluster prove themselves to each other.
#[derive(Clone)]
pub struct ClusterAuth {
    /// The shared secret; `None` allows loopback addresses only.
    pub secret: Option<Vec<u8>>,
    /// How long to wait for every peer to be connected and proven.
    pub connect_timeout: Duration,
    /// How long one connection may take to complete its handshake.
    pub handshake_timeout: Duration,
}

impl Default for ClusterAuth {
    fn default() -> Self {
        Self { secret: None, connect_timeout: Duration::from_secs(60), handshake_timeout: Duration::from_secs(5) }
    }
}

impl std::fmt::Debug for ClusterAuth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ClusterAuth")
            .field("secret", &self.secret.as_ref().map(|_| "<redacted>"))
            .field("connect_timeout", &self.connect_timeout)
            .field("handshake_timeout", &self.handshake_timeout)
            .finish()
    }
}

impl ClusterAuth {
    /// The default timeouts, with the secret from [`SECRET_ENV`] when it is set and not empty.
    pub fn from_env() -> Self {
        let secret = std::env::var_os(SECRET_ENV).map(|s| s.into_encoded_bytes()).filter(|s| !s.is_empty());
        Self { secret, ..Self::default() }
    }
}

/// The workers and processes of a dataflow: timely's configuration, and how a cluster's
/// processes authenticate (unused unless `timely` is a `Cluster`).
#[derive(Clone, Debug)]
pub struct Workers {
    /// Threads and processes, as timely describes them.
    pub timely: timely::Config,
    /// The cluster's secret and deadlines.
    pub auth: ClusterAuth,
}

impl From<timely::Config> for Workers {
    fn from(timely: timely::Config) -> Self {
        Self { timely, auth: ClusterAuth::default() }
    }
}

impl Workers {
    /// This process's index in the cluster (0 outside a cluster).
    pub fn process(&self) -> usize {
        match &self.timely.communication {
            timely::CommunicationConfig::Cluster { process, .. } => *process,
            _ => 0,
        }
    }
}

/// Runs `func` on every worker, as `timely::execute` does, except that a cluster is connected
/// and authenticated by [`connect`] first.
pub fn execute<T, F>(workers: Workers, func: F) -> Result<timely::communication::WorkerGuards<T>>
where
    T: Send + 'static,
    F: Fn(&mut timely::worker::Worker) -> T + Send + Sync + 'static,
{
    let worker_config = workers.timely.worker.clone();
    match workers.timely.communication {
        timely::CommunicationConfig::Cluster { threads, process, addresses, zerocopy, .. } => {
            if zerocopy {
                return Err(Error::Config("the zero-copy cluster allocator is not supported; use the default".into()));
            }
            let (builders, guard) = connect(process, &addresses, threads, &workers.auth)?;
            timely::execute::execute_from(builders, guard, worker_config, func).map_err(Error::Dataflow)
        }
        other => timely::execute(timely::Config { communication: other, worker: worker_config }, func).map_err(Error::Dataflow),
    }
}

/// Connects process `me` to every other process of `addresses` (one `host:port` per process),
/// proves each connection (module doc), and builds timely's allocators over the sockets.
pub fn connect(me: usize, addresses: &[String], threads: usize, auth: &ClusterAuth) -> Result<(Vec<AllocatorBuilder>, Box<dyn Any + Send>)> {
    let sockets = connect_sockets(me, addresses, auth)?;
    let process_allocators = ProcessBuilder::new_typed_vector(threads, Hooks::default().refill, None);
    let (builders, guard) = initialize_networking_from_sockets(process_allocators, sockets, me, threads, Hooks::default())
        .map_err(|e| Error::Dataflow(format!("starting the cluster's network threads: {e}")))?;
    Ok((builders.into_iter().map(AllocatorBuilder::Tcp).collect(), Box::new(guard)))
}

/// The proven sockets of process `me`: one per other process, in process order, `None` at `me`.
pub fn connect_sockets(me: usize, addresses: &[String], auth: &ClusterAuth) -> Result<Vec<Option<TcpStream>>> {
    let n = addresses.len();
    if me >= n {
        return Err(Error::Config(format!("process {me} is not below the cluster's {n} processes")));
    }
    if auth.connect_timeout.is_zero() || auth.handshake_timeout.is_zero() {
        return Err(Error::Config("the cluster's connect and handshake timeouts must be positive".into()));
    }
    let resolved: Vec<Vec<SocketAddr>> = addresses.iter().enumerate().map(|(p, a)| resolve(p, a)).collect::<Result<_>>()?;
    if auth.secret.is_none() {
        for (p, addrs) in resolved.iter().enumerate() {
            if addrs.iter().any(|a| !a.ip().is_loopback()) {
                return Err(Error::Config(format!(
                    "process {p}'s address {} is not a loopback address: set {SECRET_ENV} (the same secret on every process) to run a cluster across hosts",
                    addresses[p]
                )));
            }
        }
    }
    let key = auth.secret.clone().unwrap_or_default();
    let setup = Setup { me, n, key: &key, auth, deadline: Instant::now() + auth.connect_timeout };
    // Bind before dialing, so that a peer dialing us meets a listener as early as possible.
    let listener = if me + 1 < n { Some(bind(&addresses[me], &resolved[me])?) } else { None };
    // A dialer that fails stops the listener too, instead of leaving it to wait out the deadline.
    let dial_failed = AtomicBool::new(false);
    let (dialed, accepted) = std::thread::scope(|scope| {
        let dialer = scope.spawn(|| {
            let dialed = (0..me).map(|j| dial(&setup, j, &addresses[j], &resolved[j])).collect::<Result<Vec<_>>>();
            dial_failed.store(dialed.is_err(), Ordering::Relaxed);
            dialed
        });
        let accepted = match &listener {
            Some(listener) => accept_all(&setup, &addresses[me], listener, &dial_failed),
            None => Ok(Vec::new()),
        };
        let dialed = dialer.join().unwrap_or_else(|_| Err(Error::Internal("the cluster dialer panicked".into())));
        (dialed, accepted)
    });
    let mut sockets: Vec<Option<TcpStream>> = dialed?.into_iter().map(Some).collect();
    sockets.push(None);
    sockets.extend(accepted?.into_iter().map(Some));
    for socket in sockets.iter().flatten() {
        let io = |e: std::io::Error| Error::Dataflow(format!("configuring a cluster socket: {e}"));
        socket.set_read_timeout(None).map_err(io)?;
        socket.set_write_timeout(None).map_err(io)?;
        socket.set_nodelay(true).map_err(io)?;
    }
    Ok(sockets)
}

fn resolve(process: usize, address: &str) -> Result<Vec<SocketAddr>> {
    let addrs: Vec<SocketAddr> =
        address.to_socket_addrs().map_err(|e| Error::Config(format!("process {process}'s address {address:?} does not resolve: {e}")))?.collect();
    if addrs.is_empty() {
        return Err(Error::Config(format!("process {process}'s address {address:?} resolves to nothing")));
    }
    Ok(addrs)
}

fn bind(address: &str, resolved: &[SocketAddr]) -> Result<TcpListener> {
    let listener = TcpListener::bind(resolved).map_err(|e| Error::Remote { endpoint: address.to_string(), message: format!("cannot listen: {e}") })?;
    listener.set_nonblocking(true).map_err(|e| Error::Remote { endpoint: address.to_string(), message: format!("cannot poll the listener: {e}") })?;
    Ok(listener)
}

/// What every connection of one process's setup shares.
struct Setup<'a> {
    me: usize,
    n: usize,
    key: &'a [u8],
    auth: &'a ClusterAuth,
    deadline: Instant,
}

/// Dials process `j` until it answers or the deadline passes, then proves the connection.
fn dial(setup: &Setup, j: usize, address: &str, resolved: &[SocketAddr]) -> Result<TcpStream> {
    let Setup { me, n, key, auth, deadline } = *setup;
    let remote = |message: String| Error::Remote { endpoint: format!("process {j} at {address}"), message };
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(remote(format!(
                "did not answer within {} s: is it running, with the same --processes and hostfile?",
                auth.connect_timeout.as_secs_f64()
            )));
        }
        let attempt = resolved.iter().find_map(|a| TcpStream::connect_timeout(a, left.min(Duration::from_secs(1))).ok());
        let Some(mut stream) = attempt else {
            std::thread::sleep(left.min(Duration::from_millis(100)));
            continue;
        };
        stream.set_write_timeout(Some(auth.handshake_timeout)).map_err(|e| remote(e.to_string()))?;
        let by = Instant::now() + auth.handshake_timeout;
        return match dial_handshake(&mut stream, me, j, n, key, by) {
            Ok(()) => Ok(stream),
            // No greeting yet: the listener may be busy refusing a stray; dial again.
            Err(Dialed::NoGreeting(_)) if Instant::now() < deadline => continue,
            Err(Dialed::NoGreeting(message) | Dialed::Failed(message)) => Err(remote(message)),
        };
    }
}

/// How a dialed handshake failed: before the listener's greeting (worth another try), or after.
enum Dialed {
    NoGreeting(String),
    Failed(String),
}

impl From<String> for Dialed {
    fn from(message: String) -> Self {
        Self::Failed(message)
    }
}

fn dial_handshake(stream: &mut TcpStream, me: usize, j: usize, n: usize, key: &[u8], by: Instant) -> std::result::Result<(), Dialed> {
    let lost = |e: std::io::Error| format!("{}: not a wksp process, or a wksp of another version", broke_off(&e));
    let mut hello = [0u8; 16 + 32 + 16];
    read_by(stream, &mut hello, by).map_err(|e| Dialed::NoGreeting(lost(e)))?;
    if &hello[..16] != MAGIC {
        return Err(Dialed::Failed("answered with something other than a wksp cluster handshake".into()));
    }
    let nonce_j: [u8; 32] = hello[16..48].try_into().map_err(|_| "short nonce".to_string())?;
    let (their_index, their_n) = (u64_at(&hello, 48), u64_at(&hello, 56));
    if their_index != j as u64 || their_n != n as u64 {
        return Err(Dialed::Failed(format!(
            "says it is process {their_index} of {their_n}, where this process expects process {j} of {n}: the hostfiles or --processes differ"
        )));
    }
    let nonce_i: [u8; 32] = rand::random();
    let mut reply = Vec::with_capacity(16 + 8 + 32 + 32);
    reply.extend_from_slice(MAGIC);
    reply.extend_from_slice(&(me as u64).to_le_bytes());
    reply.extend_from_slice(&nonce_i);
    reply.extend_from_slice(&proof(key, b"dial", &nonce_j, &nonce_i, me, j, n)?);
    stream.write_all(&reply).map_err(lost)?;
    let mut status = [0u8; 1];
    read_by(stream, &mut status, by).map_err(lost)?;
    if status[0] != 1 {
        return Err(Dialed::Failed(format!("refused this process: the cluster secret ({SECRET_ENV}) differs between the processes")));
    }
    let mut answer = [0u8; 32];
    read_by(stream, &mut answer, by).map_err(lost)?;
    verifier(key, b"answer", &nonce_i, &nonce_j, j, me, n)?
        .verify_slice(&answer)
        .map_err(|_| Dialed::Failed(format!("failed to prove the cluster secret ({SECRET_ENV}): a different secret, or not a wksp peer")))
}

/// Fills `buf` from `stream` by the instant `by`, however the bytes trickle in: each read
/// waits only for the time left, so a slow sender cannot stretch a handshake.
fn read_by(stream: &mut TcpStream, buf: &mut [u8], by: Instant) -> std::io::Result<()> {
    let mut filled = 0;
    while filled < buf.len() {
        let left = by.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(std::io::ErrorKind::TimedOut.into());
        }
        stream.set_read_timeout(Some(left))?;
        match stream.read(&mut buf[filled..]) {
            Ok(0) => return Err(std::io::ErrorKind::UnexpectedEof.into()),
            Ok(k) => filled += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

/// Accepts connections until every process above `me` is connected and proven; a connection
/// that fails its handshake is refused with a warning, and waiting goes on.
fn accept_all(setup: &Setup, address: &str, listener: &TcpListener, dial_failed: &AtomicBool) -> Result<Vec<TcpStream>> {
    let Setup { me, n, key, auth, deadline } = *setup;
    let mut peers: Vec<Option<TcpStream>> = (me + 1..n).map(|_| None).collect();
    while peers.iter().any(Option::is_none) {
        if dial_failed.load(Ordering::Relaxed) {
            // The dialer's error is the one to report.
            return Ok(Vec::new());
        }
        if Instant::now() >= deadline {
            let missing: Vec<String> = peers.iter().enumerate().filter(|(_, p)| p.is_none()).map(|(k, _)| (me + 1 + k).to_string()).collect();
            return Err(Error::Remote {
                endpoint: format!("process {me} (this one) at {address}"),
                message: format!(
                    "process {} did not connect within {} s: is it running, with the same --processes, hostfile and {SECRET_ENV}?",
                    missing.join(", "),
                    auth.connect_timeout.as_secs_f64()
                ),
            });
        }
        match listener.accept() {
            Ok((mut stream, from)) => {
                let by = Instant::now() + auth.handshake_timeout;
                let proven = stream
                    .set_nonblocking(false)
                    .and_then(|_| stream.set_write_timeout(Some(auth.handshake_timeout)))
                    .map_err(|e| e.to_string())
                    .and_then(|_| accept_handshake(&mut stream, me, n, key, &peers, by));
                match proven {
                    Ok(i) => peers[i - me - 1] = Some(stream),
                    Err(reason) => eprintln!("wksp cluster: process {me} refused a connection from {from}: {reason}"),
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => return Err(Error::Remote { endpoint: address.to_string(), message: format!("accepting a connection: {e}") }),
        }
    }
    Ok(peers.into_iter().flatten().collect())
}

/// The listener's side; returns the proven peer's process index.
fn accept_handshake(stream: &mut TcpStream, me: usize, n: usize, key: &[u8], peers: &[Option<TcpStream>], by: Instant) -> std::result::Result<usize, String> {
    let lost = |e: std::io::Error| broke_off(&e);
    let nonce_j: [u8; 32] = rand::random();
    let mut hello = Vec::with_capacity(16 + 32 + 16);
    hello.extend_from_slice(MAGIC);
    hello.extend_from_slice(&nonce_j);
    hello.extend_from_slice(&(me as u64).to_le_bytes());
    hello.extend_from_slice(&(n as u64).to_le_bytes());
    stream.write_all(&hello).map_err(lost)?;
    // The magic first, so that a client of another protocol is named as such at once.
    let mut reply = [0u8; 16 + 8 + 32 + 32];
    read_by(stream, &mut reply[..16], by).map_err(lost)?;
    if &reply[..16] != MAGIC {
        return Err("not a wksp cluster handshake".into());
    }
    read_by(stream, &mut reply[16..], by).map_err(lost)?;
    let claimed = u64_at(&reply, 16);
    let nonce_i: [u8; 32] = reply[24..56].try_into().map_err(|_| "short nonce".to_string())?;
    let refuse = |stream: &mut TcpStream, reason: String| {
        let _ = stream.write_all(&[0]);
        Err(reason)
    };
    if claimed <= me as u64 || claimed >= n as u64 {
        return refuse(stream, format!("it claims process {claimed}, which does not dial process {me} of {n}"));
    }
    let i = claimed as usize;
    if verifier(key, b"dial", &nonce_j, &nonce_i, i, me, n)?.verify_slice(&reply[56..88]).is_err() {
        return refuse(stream, format!("it claims process {i} but does not prove the cluster secret ({SECRET_ENV})"));
    }
    if peers[i - me - 1].is_some() {
        return refuse(stream, format!("process {i} is already connected"));
    }
    let mut answer = Vec::with_capacity(33);
    answer.push(1);
    answer.extend_from_slice(&proof(key, b"answer", &nonce_i, &nonce_j, me, i, n)?);
    stream.write_all(&answer).map_err(lost)?;
    Ok(i)
}

/// A failed handshake read or write, in words.
fn broke_off(e: &std::io::Error) -> String {
    match e.kind() {
        std::io::ErrorKind::UnexpectedEof => "the connection closed mid-handshake".into(),
        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut => "the handshake timed out".into(),
        _ => format!("the handshake broke off ({e})"),
    }
}

fn u64_at(bytes: &[u8], at: usize) -> u64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&bytes[at..at + 8]);
    u64::from_le_bytes(b)
}

/// The MAC over one side's view of a connection: `label ‖ nonce_a ‖ nonce_b ‖ from ‖ to ‖ n`.
fn verifier(key: &[u8], label: &[u8], nonce_a: &[u8; 32], nonce_b: &[u8; 32], from: usize, to: usize, n: usize) -> std::result::Result<HmacSha256, String> {
    let mut mac = <HmacSha256 as KeyInit>::new_from_slice(key).map_err(|e| format!("the cluster secret is not a usable HMAC key: {e}"))?;
    mac.update(label);
    mac.update(nonce_a);
    mac.update(nonce_b);
    for v in [from, to, n] {
        mac.update(&(v as u64).to_le_bytes());
    }
    Ok(mac)
}

fn proof(key: &[u8], label: &[u8], nonce_a: &[u8; 32], nonce_b: &[u8; 32], from: usize, to: usize, n: usize) -> std::result::Result<[u8; 32], String> {
    Ok(verifier(key, label, nonce_a, nonce_b, from, to, n)?.finalize().into_bytes().into())
}
