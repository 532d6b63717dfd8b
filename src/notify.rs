//! systemd's service notification protocol (sd_notify(3)): `READY=1` once the
//! daemon hears its autopilot, `WATCHDOG=1` from the service loop at half of
//! `WATCHDOG_USEC`, `STATUS=` lines for `systemctl status`, `STOPPING=1` on
//! the way out. Without `NOTIFY_SOCKET` (not started by systemd with
//! `Type=notify`) nothing is sent.
//!
//! Written by hand rather than with the `sd-notify` crate: the protocol is one
//! datagram of `KEY=VALUE` lines to the Unix socket named in `NOTIFY_SOCKET`
//! (a path, or `@name` for Linux's abstract namespace), which std's
//! `UnixDatagram` covers without `unsafe`; the crate would add a dependency
//! for about thirty lines. The socket is non-blocking: a notification that
//! cannot be delivered at once is dropped, never a stall of the loop.
//! `WATCHDOG_PID`, when set to another process, means the watchdog is not ours.

use std::ffi::OsString;
use std::io;
use std::os::unix::net::UnixDatagram;
use std::path::PathBuf;
use std::time::Duration;

/// `NOTIFY_SOCKET` or `WATCHDOG_USEC` that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum NotifyError {
    /// An address this implementation cannot reach (e.g. `vsock:`).
    #[error("NOTIFY_SOCKET `{0}`: expected an absolute path or @abstract-name")]
    Address(String),
    /// Not a positive number of microseconds.
    #[error("WATCHDOG_USEC `{0}`: expected a positive number of microseconds")]
    Watchdog(String),
    /// The local socket could not be made.
    #[error("NOTIFY_SOCKET: {0}")]
    Socket(#[from] io::Error),
}

#[derive(Debug)]
enum Target {
    Path(PathBuf),
    #[cfg(any(target_os = "linux", target_os = "android"))]
    Abstract(Vec<u8>),
}

/// A connection to systemd's notification socket.
#[derive(Debug)]
pub struct Notifier {
    socket: UnixDatagram,
    target: Target,
    watchdog: Option<Duration>,
}

impl Notifier {
    /// From the environment systemd sets (`NOTIFY_SOCKET`, `WATCHDOG_USEC`,
    /// `WATCHDOG_PID`); `None` when `NOTIFY_SOCKET` is unset.
    pub fn from_env() -> Result<Option<Notifier>, NotifyError> {
        Notifier::from_vars(
            std::env::var_os("NOTIFY_SOCKET"),
            std::env::var("WATCHDOG_USEC").ok(),
            std::env::var("WATCHDOG_PID").ok(),
            std::process::id(),
        )
    }

    /// From these values of the variables (`pid`: this process).
    pub fn from_vars(
        socket: Option<OsString>,
        watchdog_usec: Option<String>,
        watchdog_pid: Option<String>,
        pid: u32,
    ) -> Result<Option<Notifier>, NotifyError> {
        let Some(socket) = socket.filter(|s| !s.is_empty()) else {
            return Ok(None);
        };
        let text = socket.to_string_lossy().into_owned();
        let target = if text.starts_with('/') {
            Target::Path(PathBuf::from(socket))
        } else if let Some(name) = text.strip_prefix('@') {
            #[cfg(any(target_os = "linux", target_os = "android"))]
            {
                Target::Abstract(name.as_bytes().to_vec())
            }
            #[cfg(not(any(target_os = "linux", target_os = "android")))]
            {
                let _ = name;
                return Err(NotifyError::Address(text));
            }
        } else {
            return Err(NotifyError::Address(text));
        };
        let ours = watchdog_pid.is_none_or(|p| p.trim().parse::<u32>().ok() == Some(pid));
        let watchdog = match watchdog_usec.filter(|_| ours) {
            Some(v) => match v.trim().parse::<u64>() {
                Ok(us) if us > 0 => Some(Duration::from_micros(us)),
                _ => return Err(NotifyError::Watchdog(v)),
            },
            None => None,
        };
        let socket = UnixDatagram::unbound()?;
        socket.set_nonblocking(true)?;
        Ok(Some(Notifier {
            socket,
            target,
            watchdog,
        }))
    }

    /// How often to send `WATCHDOG=1`: half of `WATCHDOG_USEC` (sd_watchdog_enabled(3)).
    pub fn watchdog_interval(&self) -> Option<Duration> {
        self.watchdog.map(|w| w / 2)
    }

    /// Send one notification (`KEY=VALUE` lines).
    pub fn notify(&self, state: &str) -> io::Result<()> {
        let bytes = state.as_bytes();
        match &self.target {
            Target::Path(p) => self.socket.send_to(bytes, p).map(|_| ()),
            #[cfg(any(target_os = "linux", target_os = "android"))]
            Target::Abstract(name) => {
                #[cfg(target_os = "android")]
                use std::os::android::net::SocketAddrExt;
                #[cfg(target_os = "linux")]
                use std::os::linux::net::SocketAddrExt;
                let addr = std::os::unix::net::SocketAddr::from_abstract_name(name)?;
                self.socket.send_to_addr(bytes, &addr).map(|_| ())
            }
        }
    }

    /// `READY=1` with a status line.
    pub fn ready(&self, status: &str) -> io::Result<()> {
        self.notify(&format!("READY=1\nSTATUS={}", one_line(status)))
    }

    /// `STATUS=` for `systemctl status`.
    pub fn status(&self, status: &str) -> io::Result<()> {
        self.notify(&format!("STATUS={}", one_line(status)))
    }

    /// `WATCHDOG=1`.
    pub fn watchdog(&self) -> io::Result<()> {
        self.notify("WATCHDOG=1")
    }

    /// `STOPPING=1` with a status line.
    pub fn stopping(&self, status: &str) -> io::Result<()> {
        self.notify(&format!("STOPPING=1\nSTATUS={}", one_line(status)))
    }
}

fn one_line(s: &str) -> String {
    s.replace('\n', " ")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp_socket(tag: &str) -> (PathBuf, UnixDatagram) {
        let dir = std::env::temp_dir().join(format!("propguard-notify-{}-{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("notify.sock");
        let server = UnixDatagram::bind(&path).unwrap();
        server.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        (path, server)
    }

    fn recv(server: &UnixDatagram) -> String {
        let mut buf = [0u8; 512];
        let n = server.recv(&mut buf).expect("a notification");
        String::from_utf8_lossy(&buf[..n]).into_owned()
    }

    #[test]
    fn notifications_reach_a_socket_bound_as_notify_socket() {
        let (path, server) = temp_socket("path");
        let n = Notifier::from_vars(Some(path.clone().into()), Some("3000000".into()), None, 7)
            .unwrap()
            .expect("a notifier");
        assert_eq!(n.watchdog_interval(), Some(Duration::from_millis(1500)));
        n.ready("monitoring\nudp:127.0.0.1:14540").unwrap();
        assert_eq!(recv(&server), "READY=1\nSTATUS=monitoring udp:127.0.0.1:14540");
        n.watchdog().unwrap();
        assert_eq!(recv(&server), "WATCHDOG=1");
        n.stopping("bye").unwrap();
        assert_eq!(recv(&server), "STOPPING=1\nSTATUS=bye");
        let _ = std::fs::remove_dir_all(path.parent().unwrap());
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn abstract_socket_names_work() {
        use std::os::linux::net::SocketAddrExt;
        let name = format!("propguard-notify-test-{}", std::process::id());
        let addr = std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes()).unwrap();
        let server = UnixDatagram::bind_addr(&addr).unwrap();
        server.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let n = Notifier::from_vars(Some(format!("@{name}").into()), None, None, 7)
            .unwrap()
            .unwrap();
        assert_eq!(n.watchdog_interval(), None);
        n.watchdog().unwrap();
        assert_eq!(recv(&server), "WATCHDOG=1");
    }

    #[test]
    fn variables_are_read_as_systemd_means_them() {
        assert!(Notifier::from_vars(None, Some("100".into()), None, 7)
            .unwrap()
            .is_none());
        assert!(Notifier::from_vars(Some("".into()), None, None, 7)
            .unwrap()
            .is_none());
        let e = Notifier::from_vars(Some("vsock:2:1".into()), None, None, 7).unwrap_err();
        assert!(e.to_string().contains("vsock:2:1"), "{e}");
        let e = Notifier::from_vars(Some("/run/x".into()), Some("soon".into()), None, 7).unwrap_err();
        assert!(e.to_string().contains("WATCHDOG_USEC"), "{e}");
        // The watchdog of another process is not ours.
        let n = Notifier::from_vars(Some("/run/x".into()), Some("100000".into()), Some("8".into()), 7)
            .unwrap()
            .unwrap();
        assert_eq!(n.watchdog_interval(), None);
        let n = Notifier::from_vars(Some("/run/x".into()), Some("100000".into()), Some("7".into()), 7)
            .unwrap()
            .unwrap();
        assert_eq!(n.watchdog_interval(), Some(Duration::from_millis(50)));
    }
}
