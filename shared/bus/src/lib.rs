//! The ldvnav bus over iceoryx2 shared-memory publish/subscribe.
//!
//! - [`catalogue`]: every service of the set — name, payload type, QoS — in one place. Every
//!   process opens services through it with `open_or_create`, so QoS never disagrees (iceoryx2
//!   refuses to open a service whose creator asked for less).
//! - [`Domain`]: the isolation domain (iceoryx2 prefix + root path). Two service sets, or two
//!   parallel tests, in different domains never see each other.
//! - [`Bus`], [`Pub`], [`Sub`]: a node and typed ports; each pub/sub service has an event
//!   service of the same name, so a consumer can block until data arrives (no busy loop at
//!   idle) and learns when a producer appears, leaves or dies.
//! - [`merge::TimeMerge`]: the time-ordered merge of several sensor streams with watermarks,
//!   so the filter sees samples in the same order whatever their arrival timing.
//! - [`health::HeartbeatPublisher`]: heartbeats and the readiness signal a supervisor waits on.
//!
//! Delivery has two policies, chosen per service set ([`Delivery`]): live producers never block
//! (a full subscriber buffer drops the new sample, counted), replay as fast as possible is
//! lossless (the producer waits for the slowest subscriber).

pub mod catalogue;
pub mod health;
pub mod input;
pub mod merge;
mod port;
pub mod wake;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};
use thiserror::Error;

pub use iceoryx2;
pub use port::{Held, Pub, Received, Sub, WaitOutcome, Waiter};

/// The reason under a [`BusError`]: iceoryx2's error, or the domain's own check.
pub type Cause = Box<dyn std::error::Error + Send + Sync>;

/// Errors of bus setup and transport; every message names the service or node concerned and
/// leaves the reason to the source chain (printed by anyhow's `{:#}`).
#[derive(Debug, Error)]
pub enum BusError {
    /// A name iceoryx2 refuses (too long, bad characters).
    #[error("invalid {what} name {name:?}")]
    Name {
        /// node, service or domain.
        what: &'static str,
        /// The name.
        name: String,
        /// Why.
        #[source]
        source: Cause,
    },
    /// The node could not be created.
    #[error("cannot create node {node:?} in domain {domain:?}")]
    Node {
        /// Node name.
        node: String,
        /// Domain.
        domain: String,
        /// Why.
        #[source]
        source: Cause,
    },
    /// A service could not be opened or created (e.g. incompatible type or QoS).
    #[error("service {service:?}: {what}")]
    Service {
        /// Service name.
        service: String,
        /// The pub/sub service or its event service.
        what: &'static str,
        /// iceoryx2's reason.
        #[source]
        source: Cause,
    },
    /// A port could not be created or used.
    #[error("service {service:?}: {what}")]
    Port {
        /// Service name.
        service: String,
        /// publisher, subscriber, notifier, listener, send, receive...
        what: &'static str,
        /// iceoryx2's reason.
        #[source]
        source: Cause,
    },
}

/// How producers hand samples over when a subscriber's buffer is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Delivery {
    /// Real time: never block a producer; a full buffer drops the new sample (counted).
    #[default]
    Live,
    /// Replay as fast as possible: wait for the slowest subscriber, lose nothing.
    Lossless,
}

/// An isolation domain: every iceoryx2 resource of a service set carries its name in the file
/// prefix and lives under its own root directory.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Domain {
    /// Domain name: letters, digits, `-` and `_` (it becomes part of file names).
    pub name: String,
}

impl Domain {
    /// A domain by name (checked).
    pub fn new(name: &str) -> Result<Self, BusError> {
        let ok = !name.is_empty()
            && name.len() <= 32
            && name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        if !ok {
            return Err(BusError::Name {
                what: "domain",
                name: name.to_string(),
                source: "1–32 characters of [A-Za-z0-9_-]".into(),
            });
        }
        Ok(Self {
            name: name.to_string(),
        })
    }

    /// A fresh domain for a test or a one-off run: the name plus the process id and a counter.
    pub fn unique(stem: &str) -> Self {
        use std::sync::atomic::{AtomicU32, Ordering};
        static N: AtomicU32 = AtomicU32::new(0);
        let n = N.fetch_add(1, Ordering::Relaxed);
        let stem: String = stem.chars().take(16).collect();
        Self {
            name: format!("{stem}-{}-{n}", std::process::id()),
        }
    }

    /// The iceoryx2 file prefix of this domain.
    pub fn prefix(&self) -> String {
        format!("ldvnav_{}_", self.name)
    }

    /// The iceoryx2 root directory of this domain.
    pub fn root_path(&self) -> String {
        format!("/tmp/iceoryx2/ldvnav-{}/", self.name)
    }

    /// The iceoryx2 configuration of this domain.
    pub fn config(&self) -> Result<Config, BusError> {
        let bad = |e| BusError::Name {
            what: "domain",
            name: self.name.clone(),
            source: Box::new(e),
        };
        let mut cfg = Config::default();
        cfg.global.prefix = FileName::new(self.prefix().as_bytes()).map_err(bad)?;
        let root = Path::new(self.root_path().as_bytes()).map_err(bad)?;
        cfg.global.set_root_path(&root);
        Ok(cfg)
    }

    /// True when the domain has a root directory: something ran or runs in it. A client that
    /// only talks to a running set (`ldvnav ctl`, `ldvnav record`) checks this first, so asking
    /// about a domain that does not exist creates nothing.
    pub fn exists(&self) -> bool {
        std::path::Path::new(&self.root_path()).is_dir()
    }

    /// True when no process of this domain is alive (none ever ran, or every node has exited
    /// or died). iceoryx2's node list, which reads the node monitors without creating anything.
    pub fn is_unused(&self) -> bool {
        if !self.exists() {
            return true;
        }
        let Ok(cfg) = self.config() else {
            return false;
        };
        let mut alive = false;
        let listed = Node::<ipc::Service>::list(&cfg, |state| {
            if matches!(state, NodeState::Alive(_) | NodeState::Inaccessible(_)) {
                alive = true;
                return CallbackProgression::Stop;
            }
            CallbackProgression::Continue
        });
        listed.is_ok() && !alive
    }

    /// Removes everything of the domain if no process of it is alive: after a clean stop
    /// nothing is left behind, and a set starting in a domain that crashed before starts from
    /// nothing (dead nodes' directories, the management segment). Returns whether it did.
    pub fn remove_if_unused(&self) -> bool {
        if self.is_unused() {
            self.remove_leftovers();
            return true;
        }
        false
    }

    /// The process id a [`Domain::unique`] name carries, if this is one (`stem-pid-n`).
    fn unique_owner(&self) -> Option<i32> {
        let mut parts = self.name.rsplitn(3, '-');
        let n = parts.next()?;
        let pid = parts.next()?;
        parts.next()?;
        n.parse::<u32>().ok()?;
        pid.parse::<i32>().ok().filter(|p| *p > 0)
    }

    /// Removes the leftovers of [`Domain::unique`] domains whose process is gone and in which
    /// no node is alive: what a one-off run killed before its guard could run (SIGTERM or
    /// SIGKILL of `ldvnav bench`, a test harness killed mid-test) left in /dev/shm and
    /// /tmp/iceoryx2. A domain whose process id is alive again (reused) is kept. Returns how
    /// many domains it removed.
    pub fn sweep_dead_unique() -> usize {
        // A domain's root directory under /tmp/iceoryx2 and its files in /dev/shm (either may
        // be left without the other).
        let names_in = |dir: &str, prefix: &str, end: Option<char>| -> Vec<String> {
            std::fs::read_dir(dir)
                .map(|rd| {
                    rd.flatten()
                        .filter_map(|e| {
                            let f = e.file_name().to_string_lossy().into_owned();
                            let rest = f.strip_prefix(prefix)?;
                            let name = match end {
                                Some(c) => rest.split(c).next()?,
                                None => rest,
                            };
                            Some(name.to_string())
                        })
                        .collect()
                })
                .unwrap_or_default()
        };
        let mut names = names_in("/tmp/iceoryx2", "ldvnav-", None);
        names.extend(names_in("/dev/shm", "ldvnav_", Some('_')));
        names.sort();
        names.dedup();
        let mut removed = 0;
        for name in names {
            let d = Domain { name };
            let Some(pid) = d.unique_owner() else {
                continue;
            };
            if process_alive(pid) {
                continue;
            }
            if d.remove_if_unused() {
                removed += 1;
            }
        }
        removed
    }

    /// A guard that calls [`Domain::remove_leftovers`] when dropped, for a one-off run's own
    /// domain: its files go on every exit, an error's early return included. Declare it before
    /// the buses and processes of the domain, so it is dropped after them.
    pub fn leftovers_guard(&self) -> LeftoversGuard {
        LeftoversGuard(self.clone())
    }

    /// Removes what iceoryx2 leaves behind after every node of the domain exited (a small
    /// management file per prefix in /dev/shm and the root directory). For tests and one-off
    /// runs; never call it while a set runs in the domain ([`Domain::remove_if_unused`] checks).
    pub fn remove_leftovers(&self) {
        let _ = std::fs::remove_dir_all(self.root_path());
        if let Ok(rd) = std::fs::read_dir("/dev/shm") {
            let prefix = self.prefix();
            for e in rd.flatten() {
                if e.file_name().to_string_lossy().starts_with(&prefix) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
    }
}

/// True unless `pid` names no process (kill(pid, 0) fails with ESRCH); a process of another
/// user (EPERM) counts as alive.
pub fn process_alive(pid: i32) -> bool {
    match rustix::process::Pid::from_raw(pid) {
        Some(p) => !matches!(
            rustix::process::test_kill_process(p),
            Err(rustix::io::Errno::SRCH)
        ),
        None => false,
    }
}

/// Removes a one-off domain's leftovers when dropped ([`Domain::leftovers_guard`]).
#[derive(Debug)]
pub struct LeftoversGuard(Domain);

impl Drop for LeftoversGuard {
    fn drop(&mut self) {
        self.0.remove_leftovers();
    }
}

static GROUP_ACCESS: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Opens every file and directory of this process's domains (and the supervisor's logs) to the
/// owner's group too: the service-set file's `group_access = true`, for a set whose processes
/// run as several users of one group. The supervisor calls it for itself and passes
/// `LDVNAV_GROUP_ACCESS=1` to every service, which [`group_access`] also honours.
pub fn set_group_access(on: bool) {
    GROUP_ACCESS.store(on, std::sync::atomic::Ordering::SeqCst);
}

/// Whether the owner's group shares this process's domain files ([`set_group_access`] or
/// `LDVNAV_GROUP_ACCESS=1`).
pub fn group_access() -> bool {
    GROUP_ACCESS.load(std::sync::atomic::Ordering::SeqCst)
        || std::env::var("LDVNAV_GROUP_ACCESS").as_deref() == Ok("1")
}

/// The mode of a domain file or directory whose owner bits are `owner` ([`Domain::prepare`]):
/// owner-only, or the owner's group too under [`group_access`]. Never anyone else.
pub fn access_mode(owner: u32) -> u32 {
    if group_access() {
        owner | (owner >> 3)
    } else {
        owner
    }
}

impl Domain {
    /// Before iceoryx2 creates anything: the domain's root directory exists, is this user's,
    /// and only this user can enter it (iceoryx2 makes its own directories inside 0755, which
    /// behind a 0700 root no one else reaches); every file of the domain's prefix in /dev/shm is
    /// this user's. A file planted there by another user (iceoryx2's management segment is
    /// created readable and writable by everyone, and 16 bytes of garbage in it stop every
    /// process of the domain) is refused by name instead of used.
    fn prepare(&self) -> Result<(), String> {
        use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
        let me = rustix::process::geteuid().as_raw();
        let root = std::path::PathBuf::from(self.root_path());
        if let Some(parent) = root.parent()
            && !parent.exists()
        {
            // The parent is shared by every user's domains, like /tmp: sticky, so no one
            // removes or replaces another user's domain in it.
            std::fs::DirBuilder::new()
                .recursive(true)
                .mode(0o1777)
                .create(parent)
                .map_err(|e| format!("creating {}: {e}", parent.display()))?;
            let _ = std::fs::set_permissions(parent, std::fs::Permissions::from_mode(0o1777));
        }
        match std::fs::symlink_metadata(&root) {
            Err(_) => {
                std::fs::DirBuilder::new()
                    .mode(access_mode(0o700))
                    .create(&root)
                    .or_else(|e| if root.is_dir() { Ok(()) } else { Err(e) })
                    .map_err(|e| format!("creating {}: {e}", root.display()))?;
                // The umask may have taken the group's bits off.
                std::fs::set_permissions(
                    &root,
                    std::fs::Permissions::from_mode(access_mode(0o700)),
                )
                .map_err(|e| format!("restricting {}: {e}", root.display()))?;
            }
            Ok(m) if !m.is_dir() || m.uid() != me => {
                return Err(format!(
                    "{} belongs to uid {} (or is not a directory), not to this user (uid {me}): \
                     another user's domain; use another --domain",
                    root.display(),
                    m.uid()
                ));
            }
            Ok(m) => {
                // Others never; the group when this process is told so. A process started
                // without the setting (`ldvnav ctl` by hand) leaves a group-shared domain as
                // it is rather than locking the group's services out.
                let mode = m.mode() & 0o7777;
                let foreign = mode & 0o7007 != 0 || mode & 0o700 != 0o700;
                let widen = group_access() && mode & 0o070 != 0o070;
                if foreign || widen {
                    std::fs::set_permissions(
                        &root,
                        std::fs::Permissions::from_mode(access_mode(0o700)),
                    )
                    .map_err(|e| format!("restricting {}: {e}", root.display()))?;
                }
            }
        }
        for (path, m) in self.shm_files() {
            if m.uid() != me {
                return Err(format!(
                    "{} belongs to uid {}, not to this user (uid {me}): planted by another user? \
                     Remove it (as that user or root) or use another --domain",
                    path.display(),
                    m.uid()
                ));
            }
        }
        Ok(())
    }

    /// After the node exists: iceoryx2 0.10 creates the domain's management segment (the node
    /// counter in /dev/shm) with global access, by design and without a setting, so any local
    /// user could write it; it is made owner-only here (group too under [`group_access`]).
    /// The other segments are created owner-only by iceoryx2 itself.
    fn restrict_shm(&self) -> Result<(), String> {
        use std::os::unix::fs::PermissionsExt;
        let mode = access_mode(0o600);
        for (path, m) in self.shm_files() {
            // iceoryx2 makes the management segment 0666: anything open to others is set to
            // this process's mode; a segment already restricted is left alone (see `prepare`).
            let now = m.permissions().mode() & 0o777;
            if now & 0o007 != 0 {
                match std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)) {
                    // Another process of the domain removed it between the listing and here
                    // (a node or port going away): nothing left to restrict.
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                    r => r.map_err(|e| format!("restricting {}: {e}", path.display()))?,
                }
            }
        }
        Ok(())
    }

    /// The domain's files in /dev/shm (its prefix), with their metadata (not followed).
    fn shm_files(&self) -> Vec<(std::path::PathBuf, std::fs::Metadata)> {
        let prefix = self.prefix();
        let Ok(rd) = std::fs::read_dir("/dev/shm") else {
            return Vec::new();
        };
        rd.flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
            .filter_map(|e| Some((e.path(), std::fs::symlink_metadata(e.path()).ok()?)))
            .collect()
    }
}

/// One process's node in a domain.
pub struct Bus {
    node: Node<ipc::Service>,
    domain: Domain,
    delivery: Delivery,
}

impl Bus {
    /// Creates the node `name` in `domain`; `delivery` is the set's hand-over policy. Dead
    /// nodes' resources are cleaned up on creation (a producer killed with -9 leaves them).
    pub fn open(name: &str, domain: &Domain, delivery: Delivery) -> Result<Self, BusError> {
        quiet_iceoryx2_log();
        let cfg = domain.config()?;
        let refused = |why: String| BusError::Node {
            node: name.to_string(),
            domain: domain.name.clone(),
            source: why.into(),
        };
        domain.prepare().map_err(refused)?;
        let node_name = NodeName::new(name).map_err(|e| BusError::Name {
            what: "node",
            name: name.to_string(),
            source: Box::new(e),
        })?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&cfg)
            .create::<ipc::Service>()
            .map_err(|e| BusError::Node {
                node: name.to_string(),
                domain: domain.name.clone(),
                source: Box::new(e),
            })?;
        let _ = node.try_cleanup_dead_nodes();
        domain.restrict_shm().map_err(refused)?;
        Ok(Self {
            node,
            domain: domain.clone(),
            delivery,
        })
    }

    /// The node.
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    /// The domain.
    pub fn domain(&self) -> &Domain {
        &self.domain
    }

    /// The set's delivery policy.
    pub fn delivery(&self) -> Delivery {
        self.delivery
    }

    /// Sleeps up to `d`; `false` once [`stop_requested`] (SIGINT or SIGTERM after
    /// [`install_stop_signals`]: the service then stops gracefully). A signal cuts the sleep
    /// short.
    pub fn wait(&self, d: Duration) -> bool {
        if !stop_requested() {
            // One nanosleep, not restarted: a signal whose handler ran (the stop flag's) ends
            // it with EINTR, so the caller sees the stop at once. The remainder is not slept.
            let _ = rustix::thread::nanosleep(&timespec(d));
        }
        !stop_requested()
    }

    /// [`stop_requested`]: true once SIGINT or SIGTERM was received.
    pub fn stop_requested(&self) -> bool {
        stop_requested()
    }

    /// Removes resources of nodes whose processes died.
    pub fn cleanup_dead_nodes(&self) {
        let _ = self.node.try_cleanup_dead_nodes();
    }
}

/// iceoryx2 logs its own notices (no config file found, so its defaults; a dead node cleaned
/// up) to the terminal, where they landed on top of `ldvnav up`'s status line. Every problem
/// that matters comes back to ldvnav as an error, which says it with its context, so only
/// iceoryx2's errors are printed; `IOX2_LOG_LEVEL` (e.g. `Info`) brings the rest back.
fn quiet_iceoryx2_log() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| set_log_level_from_env_or(LogLevel::Error));
}

/// The process's stop flag (see [`stop_flag`]).
static STOP: std::sync::LazyLock<Arc<AtomicBool>> =
    std::sync::LazyLock::new(|| Arc::new(AtomicBool::new(false)));

/// The flag [`stop_requested`] and [`Bus::wait`] read. The library installs no signal
/// handler: which signals stop a process, and how, is its binary's decision, made once in
/// `main` with [`install_stop_signals`] (or by registering this flag itself). Setting it
/// directly stops every loop of this process as a signal would.
pub fn stop_flag() -> Arc<AtomicBool> {
    Arc::clone(&STOP)
}

/// For a binary's `main`: SIGTERM and SIGINT set [`stop_flag`] instead of killing the process,
/// so a service finishes its loop, publishes STOPPING and exits 0.
///
/// The handler (signal-hook's, an atomic store: async-signal-safe) is what also cuts a
/// blocked wait short: `poll`, `nanosleep` and `clock_nanosleep` are never restarted after a
/// handler ran (signal(7)), whatever `SA_RESTART` says, so [`Waiter::wait`] returns
/// [`WaitOutcome::Interrupted`] and [`Bus::wait`] returns `false` in the thread the signal
/// landed on. iceoryx2's own handler is installed only by `Node::wait`, which ldvnav does not
/// call (its per-call `nanosleep` cost a system call per sample).
pub fn install_stop_signals() -> std::io::Result<()> {
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(sig, stop_flag())?;
    }
    Ok(())
}

/// True once [`stop_flag`] was set: by SIGTERM or SIGINT after [`install_stop_signals`]
/// (an atomic load: cheap enough per sample).
pub fn stop_requested() -> bool {
    STOP.load(Ordering::SeqCst)
}

/// A duration as a `timespec` (seconds saturated far beyond any wait of ldvnav's).
pub(crate) fn timespec(d: Duration) -> rustix::time::Timespec {
    rustix::time::Timespec {
        tv_sec: d.as_secs().min(i32::MAX as u64) as i64,
        tv_nsec: d.subsec_nanos().into(),
    }
}

/// CLOCK_MONOTONIC [ns]: one clock shared by every process of the machine, so a stamp taken
/// by a producer can be compared with one taken by a consumer (latency), and it never jumps
/// with NTP (heartbeat timeouts). Never sensor time.
pub fn monotonic_ns() -> u64 {
    // CLOCK_MONOTONIC is always supported on Linux: the call cannot fail.
    let ts = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}
