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

use std::time::Duration;

use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};
use thiserror::Error;

pub use iceoryx2;
pub use port::{Held, Pub, Received, Sub, WaitOutcome, Waiter};

/// Errors of bus setup and transport; every message names the service or node concerned.
#[derive(Debug, Error)]
pub enum BusError {
    /// A name iceoryx2 refuses (too long, bad characters).
    #[error("invalid {what} name {name:?}: {why}")]
    Name {
        /// node, service or domain.
        what: &'static str,
        /// The name.
        name: String,
        /// iceoryx2's reason.
        why: String,
    },
    /// The node could not be created.
    #[error("cannot create node {node:?} in domain {domain:?}: {why}")]
    Node {
        /// Node name.
        node: String,
        /// Domain.
        domain: String,
        /// iceoryx2's reason.
        why: String,
    },
    /// A service could not be opened or created (e.g. incompatible type or QoS).
    #[error("service {service:?}: {why}")]
    Service {
        /// Service name.
        service: String,
        /// iceoryx2's reason.
        why: String,
    },
    /// A port could not be created or used.
    #[error("service {service:?}: {what}: {why}")]
    Port {
        /// Service name.
        service: String,
        /// publisher, subscriber, notifier, listener, send, receive...
        what: &'static str,
        /// iceoryx2's reason.
        why: String,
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
                why: "1–32 characters of [A-Za-z0-9_-]".into(),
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
        let bad = |why: String| BusError::Name {
            what: "domain",
            name: self.name.clone(),
            why,
        };
        let mut cfg = Config::default();
        cfg.global.prefix =
            FileName::new(self.prefix().as_bytes()).map_err(|e| bad(format!("{e:?}")))?;
        let root = Path::new(self.root_path().as_bytes()).map_err(|e| bad(format!("{e:?}")))?;
        cfg.global.set_root_path(&root);
        Ok(cfg)
    }

    /// Removes what iceoryx2 leaves behind after every node of the domain exited (a small
    /// management file per prefix in /dev/shm and the root directory). For tests and one-off
    /// runs; never call it while a set runs in the domain.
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
        let cfg = domain.config()?;
        let node_name = NodeName::new(name).map_err(|e| BusError::Name {
            what: "node",
            name: name.to_string(),
            why: format!("{e:?}"),
        })?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&cfg)
            .create::<ipc::Service>()
            .map_err(|e| BusError::Node {
                node: name.to_string(),
                domain: domain.name.clone(),
                why: format!("{e:?}"),
            })?;
        let _ = node.try_cleanup_dead_nodes();
        install_stop_handler();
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

    /// Sleeps up to `d`; `false` once SIGINT or SIGTERM was received (the service then stops
    /// gracefully). A signal cuts the sleep short.
    pub fn wait(&self, d: Duration) -> bool {
        if !stop_requested() {
            let ts = libc::timespec {
                tv_sec: d.as_secs().min(i32::MAX as u64) as libc::time_t,
                tv_nsec: d.subsec_nanos() as libc::c_long,
            };
            // SAFETY: valid timespec; a null remainder pointer is allowed.
            unsafe {
                libc::nanosleep(&ts, std::ptr::null_mut());
            }
        }
        !stop_requested()
    }

    /// True once SIGINT or SIGTERM was received (an atomic load: cheap enough per sample).
    pub fn stop_requested(&self) -> bool {
        stop_requested()
    }

    /// Removes resources of nodes whose processes died.
    pub fn cleanup_dead_nodes(&self) {
        let _ = self.node.try_cleanup_dead_nodes();
    }
}

static STOP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

extern "C" fn on_stop_signal(_: libc::c_int) {
    // Only an atomic store: async-signal-safe.
    STOP.store(true, std::sync::atomic::Ordering::SeqCst);
}

/// SIGTERM and SIGINT set a flag instead of killing the process, so a service finishes its
/// loop, publishes STOPPING and exits 0. (iceoryx2's own handler is installed only by
/// `Node::wait`, which ldvnav does not call: its per-call `nanosleep` cost a system call per
/// sample.)
fn install_stop_handler() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let handler: extern "C" fn(libc::c_int) = on_stop_signal;
        // SAFETY: the handler only performs an atomic store.
        unsafe {
            libc::signal(libc::SIGTERM, handler as libc::sighandler_t);
            libc::signal(libc::SIGINT, handler as libc::sighandler_t);
        }
    });
}

/// True once this process received SIGTERM or SIGINT (after [`Bus::open`]).
pub fn stop_requested() -> bool {
    STOP.load(std::sync::atomic::Ordering::SeqCst)
}

/// CLOCK_MONOTONIC [ns]: one clock shared by every process of the machine, so a stamp taken
/// by a producer can be compared with one taken by a consumer (latency), and it never jumps
/// with NTP (heartbeat timeouts). Never sensor time.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC is always supported on
    // Linux, so the call cannot fail.
    unsafe {
        libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts);
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}
