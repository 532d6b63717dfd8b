//! A faulty UDP link for tests: sits between the daemon (which connects to
//! the proxy's port) and the SITL, and impairs each direction on its own —
//! loss (independent, and in bursts), duplication, reordering (a datagram
//! held back behind the next), jitter (a random delay up to a limit) and
//! blackouts (everything dropped between two wall-clock instants). Seeded,
//! so a failing case can be replayed; every datagram is counted.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::net::UdpSocket;
use tokio::time::Instant;

/// Impairments of one direction.
#[derive(Debug, Clone, Default)]
pub struct Impairment {
    /// Probability that a datagram is lost.
    pub loss: f64,
    /// Probability that a loss starts a burst; a burst drops this many more.
    pub burst: (f64, u32),
    /// Probability that a datagram is sent twice.
    pub duplicate: f64,
    /// Probability that a datagram is held back and sent after the next one.
    pub reorder: f64,
    /// Largest random extra delay (uniform in [0, jitter]); the order is
    /// kept (a link is a FIFO: a datagram waits for the one before it).
    pub jitter: Duration,
    /// Wall-clock windows, from the proxy's start, in which nothing passes.
    pub blackouts: Vec<(Duration, Duration)>,
}

/// What passed in one direction.
#[derive(Debug, Default)]
pub struct Counts {
    pub received: AtomicU64,
    pub forwarded: AtomicU64,
    pub lost: AtomicU64,
    pub blacked_out: AtomicU64,
    pub duplicated: AtomicU64,
    pub reordered: AtomicU64,
}

impl Counts {
    /// (received, forwarded, lost, blacked out, duplicated, reordered).
    pub fn snapshot(&self) -> [u64; 6] {
        [
            &self.received,
            &self.forwarded,
            &self.lost,
            &self.blacked_out,
            &self.duplicated,
            &self.reordered,
        ]
        .map(|c| c.load(Ordering::Relaxed))
    }
}

/// A running proxy.
pub struct Proxy {
    /// Where the daemon should connect.
    pub addr: SocketAddr,
    /// Daemon → autopilot.
    pub up: Arc<Counts>,
    /// Autopilot → daemon.
    pub down: Arc<Counts>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Proxy {
    /// Start a proxy to `autopilot` on its own thread.
    pub fn start(autopilot: SocketAddr, up: Impairment, down: Impairment, seed: u64) -> Proxy {
        let (addr_tx, addr_rx) = std::sync::mpsc::channel();
        let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let (up_counts, down_counts) = (Arc::new(Counts::default()), Arc::new(Counts::default()));
        let (uc, dc) = (up_counts.clone(), down_counts.clone());
        let thread = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .unwrap();
            rt.block_on(async move {
                let front = Arc::new(UdpSocket::bind("127.0.0.1:0").await.unwrap());
                let back = Arc::new(UdpSocket::bind("127.0.0.1:0").await.unwrap());
                back.connect(autopilot).await.unwrap();
                addr_tx.send(front.local_addr().unwrap()).unwrap();
                let started = Instant::now();
                let peer: Arc<tokio::sync::Mutex<Option<SocketAddr>>> = Arc::default();
                let up_task = {
                    let (front, back, peer) = (front.clone(), back.clone(), peer.clone());
                    tokio::spawn(async move {
                        let mut lane = Lane::new(up, uc, ChaCha8Rng::seed_from_u64(seed), started);
                        let mut buf = vec![0u8; 2048];
                        while let Ok((n, from)) = front.recv_from(&mut buf).await {
                            *peer.lock().await = Some(from);
                            for (delay, datagram) in lane.pass(&buf[..n]) {
                                let back = back.clone();
                                send_later(delay, async move {
                                    let _ = back.send(&datagram).await;
                                });
                            }
                        }
                    })
                };
                let down_task = {
                    let (front, back, peer) = (front.clone(), back.clone(), peer.clone());
                    tokio::spawn(async move {
                        let mut lane = Lane::new(down, dc, ChaCha8Rng::seed_from_u64(seed ^ 0xd0), started);
                        let mut buf = vec![0u8; 2048];
                        while let Ok(n) = back.recv(&mut buf).await {
                            let Some(to) = *peer.lock().await else { continue };
                            for (delay, datagram) in lane.pass(&buf[..n]) {
                                let front = front.clone();
                                send_later(delay, async move {
                                    let _ = front.send_to(&datagram, to).await;
                                });
                            }
                        }
                    })
                };
                let _ = stop_rx.await;
                up_task.abort();
                down_task.abort();
            });
        });
        Proxy {
            addr: addr_rx
                .recv_timeout(Duration::from_secs(10))
                .expect("proxy address"),
            up: up_counts,
            down: down_counts,
            stop: Some(stop),
            thread: Some(thread),
        }
    }
}

impl Drop for Proxy {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn send_later(delay: Duration, send: impl std::future::Future<Output = ()> + Send + 'static) {
    if delay.is_zero() {
        tokio::spawn(send);
    } else {
        tokio::spawn(async move {
            tokio::time::sleep(delay).await;
            send.await;
        });
    }
}

/// One direction's impairment state.
struct Lane {
    config: Impairment,
    counts: Arc<Counts>,
    rng: ChaCha8Rng,
    started: Instant,
    burst_left: u32,
    held: Option<Vec<u8>>,
    /// When the previous datagram leaves (since `started`).
    last_release: Duration,
}

impl Lane {
    fn new(config: Impairment, counts: Arc<Counts>, rng: ChaCha8Rng, started: Instant) -> Lane {
        Lane {
            config,
            counts,
            rng,
            started,
            burst_left: 0,
            held: None,
            last_release: Duration::ZERO,
        }
    }

    /// What to send for one received datagram: (delay, bytes) pairs.
    fn pass(&mut self, datagram: &[u8]) -> Vec<(Duration, Vec<u8>)> {
        let c = &self.counts;
        c.received.fetch_add(1, Ordering::Relaxed);
        let now = self.started.elapsed();
        if self.config.blackouts.iter().any(|(a, b)| (*a..*b).contains(&now)) {
            c.blacked_out.fetch_add(1, Ordering::Relaxed);
            return Vec::new();
        }
        if self.burst_left > 0 {
            self.burst_left -= 1;
            c.lost.fetch_add(1, Ordering::Relaxed);
            return Vec::new();
        }
        if self.rng.gen_bool(self.config.loss.clamp(0.0, 1.0)) {
            c.lost.fetch_add(1, Ordering::Relaxed);
            if self.rng.gen_bool(self.config.burst.0.clamp(0.0, 1.0)) {
                self.burst_left = self.config.burst.1;
            }
            return Vec::new();
        }
        let mut out = Vec::with_capacity(3);
        if self.held.is_none() && self.rng.gen_bool(self.config.reorder.clamp(0.0, 1.0)) {
            self.held = Some(datagram.to_vec());
            c.reordered.fetch_add(1, Ordering::Relaxed);
            return out;
        }
        let jitter = self.config.jitter.as_secs_f64();
        let extra = Duration::from_secs_f64(if jitter > 0.0 {
            self.rng.gen_range(0.0..jitter)
        } else {
            0.0
        });
        let release = (now + extra).max(self.last_release);
        self.last_release = release;
        let delay = release - now;
        out.push((delay, datagram.to_vec()));
        if self.rng.gen_bool(self.config.duplicate.clamp(0.0, 1.0)) {
            c.duplicated.fetch_add(1, Ordering::Relaxed);
            out.push((delay, datagram.to_vec()));
        }
        if let Some(h) = self.held.take() {
            out.push((delay, h));
        }
        c.forwarded.fetch_add(out.len() as u64, Ordering::Relaxed);
        out
    }
}
