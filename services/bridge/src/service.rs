//! The `bridge` service: chosen iceoryx2 topics of one domain published on Zenoh keys
//! `ldvnav/<vehicle>/<topic>` (`--out`), and Zenoh keys published into the domain (`--in`).
//!
//! Two halves of a vehicle's set (the sensors' computer, the navigation computer), each with
//! its own supervisor and iceoryx2 domain, are joined by one bridge each: the acquisition side
//! sends the sensor streams out, the navigation side takes them in and may send its solutions
//! back or on to a fleet back end (docs/bridge.md).
//!
//! Per incoming topic it counts what it forwarded, what it refused (a wrong type or version, a
//! malformed attachment: never published), what the producer's sequence numbers say was lost
//! on the way, what arrived older than `--max-age-ms` (dropped: a live filter cannot use it)
//! and the transport latency (the sending bridge's stamp against the receiving clock); the
//! sums go into its heartbeat (`ctl status`: `samples_out`, `lost`), the detail into the
//! `--stats` JSON file (every second, and once more as it stops) and a log line every 10 s
//! (and as it stops).

use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use clap::{Args, ValueEnum};
use ldvnav_bus::health::{DEFAULT_INTERVAL, HeartbeatPublisher};
use ldvnav_bus::{Bus, Delivery, Domain, WaitOutcome, Waiter};
use ldvnav_samples::service_state;
use ldvnav_service::{BusArgs, Failure};
use serde::Serialize;
use zenoh::Wait;
use zenoh::qos::CongestionControl;

use crate::flow::{self, ACK_EVERY, Credit, OutFlow};
use crate::topics::{self, InPort, OutPort, TOPICS};
use crate::wire::Attachment;

/// Zenoh's role for this process.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ZenohMode {
    /// Talks directly to the peers it connects to or that connect to it (a vehicle's
    /// computers on one network, no router needed).
    Peer,
    /// Only through the one router or peer it connects to (a vehicle behind a back end).
    Client,
}

/// Zenoh arguments shared by the service and the fleet recorder.
#[derive(Args, Debug, Clone)]
pub struct ZenohArgs {
    /// Zenoh mode.
    #[arg(long = "zenoh-mode", value_enum, default_value = "peer")]
    pub mode: ZenohMode,
    /// Endpoint to listen on (repeatable; peer mode). Loopback by default: another address
    /// opens the vehicle's streams, unauthenticated, to that network.
    #[arg(long)]
    pub listen: Vec<String>,
    /// Endpoint to connect to (repeatable), e.g. `tcp/10.0.0.2:7447`; retried until it answers.
    #[arg(long)]
    pub connect: Vec<String>,
}

/// The default listening endpoint of a peer: loopback only.
pub const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:7447";

impl ZenohArgs {
    /// The Zenoh configuration: the mode, the endpoints, no multicast scouting (a bridge
    /// talks to the endpoints it is given, never to whatever answers on the LAN).
    pub fn config(&self) -> Result<zenoh::Config, Failure> {
        let listen: Vec<String> = match (self.mode, self.listen.is_empty()) {
            (ZenohMode::Peer, true) => vec![DEFAULT_LISTEN.to_string()],
            _ => self.listen.clone(),
        };
        if self.mode == ZenohMode::Client && self.connect.is_empty() {
            return Err(config_err(anyhow::anyhow!(
                "--zenoh-mode client needs --connect ENDPOINT (the router or peer to talk through)"
            )));
        }
        let json = |v: &[String]| serde_json::to_string(v).unwrap_or_else(|_| "[]".into());
        let mode = match self.mode {
            ZenohMode::Peer => "peer",
            ZenohMode::Client => "client",
        };
        let mut c = zenoh::Config::default();
        let set = |c: &mut zenoh::Config, k: &str, v: String| {
            c.insert_json5(k, &v)
                .map_err(|e| config_err(anyhow::anyhow!("zenoh config `{k}` = {v}: {e}")))
        };
        set(&mut c, "mode", format!("\"{mode}\""))?;
        set(&mut c, "listen/endpoints", json(&listen))?;
        set(&mut c, "connect/endpoints", json(&self.connect))?;
        set(&mut c, "scouting/multicast/enabled", "false".into())?;
        // A peer that is not there yet (the other computer still booting) is retried, not
        // fatal: both halves of a set start in any order.
        if self.mode == ZenohMode::Peer {
            set(&mut c, "connect/exit_on_failure", "false".into())?;
        }
        // Retried every second at most (Zenoh's default backs off to 4 s): a computer that
        // comes up, or a link that comes back, is joined within a second.
        set(
            &mut c,
            "connect/retry",
            "{ period_init_ms: 250, period_max_ms: 1000, period_increase_factor: 2 }".into(),
        )?;
        Ok(c)
    }
}

/// Arguments of the bridge service.
#[derive(Args, Debug, Clone)]
pub struct BridgeArgs {
    #[command(flatten)]
    #[allow(missing_docs)]
    pub bus: BusArgs,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub zenoh: ZenohArgs,
    /// The vehicle: the second part of every key (`ldvnav/<vehicle>/<topic>`).
    #[arg(long, default_value = "vehicle")]
    pub vehicle: String,
    /// A topic of this domain to publish on Zenoh (repeatable): imu/increments, ldv/doppler,
    /// gps/fix, align/solution, nav/solution, nav/filter_status, health/heartbeat.
    #[arg(long = "out")]
    pub out_topics: Vec<String>,
    /// A topic to take from Zenoh into this domain (repeatable; any of `--out`'s but
    /// health/heartbeat).
    #[arg(long = "in")]
    pub in_topics: Vec<String>,
    /// Incoming samples older than this (the sending bridge's stamp against this host's
    /// clock) are dropped and counted `expired` [ms]: after a link outage the backlog is
    /// history, and a live set takes the outage as a gap. Needs the hosts' clocks in step
    /// (PTP, NTP). 0: never (lossless replay).
    #[arg(long, default_value_t = 0)]
    pub max_age_ms: u64,
    /// Lossless sets only: an incoming topic is announced ready to the sending bridge (which
    /// sends nothing before) once this many consumers subscribe to it in this domain.
    #[arg(long, default_value_t = 0)]
    pub wait_subscribers: usize,
    /// Per-topic counters and latency as JSON, rewritten every second.
    #[arg(long)]
    pub stats: Option<PathBuf>,
}

use ldvnav_service::failure::{bus as bus_err, config as config_err, runtime};

/// A checked vehicle name: one key chunk, no wildcards.
pub fn check_vehicle(v: &str) -> Result<(), Failure> {
    let ok = !v.is_empty()
        && v.len() <= 64
        && v.chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
    if ok {
        Ok(())
    } else {
        Err(config_err(anyhow::anyhow!(
            "--vehicle {v:?}: 1–64 characters of [A-Za-z0-9_-] (it is one part of a Zenoh key)"
        )))
    }
}

/// The Zenoh key of a topic of a vehicle.
pub fn key(vehicle: &str, topic: &str) -> String {
    format!("ldvnav/{vehicle}/{topic}")
}

/// Latencies kept per topic for the percentiles (about 20 s of IMU at 200 Hz).
const LATENCY_WINDOW: usize = 4096;

/// Counters of one topic and direction.
#[derive(Debug, Default, Clone, Serialize)]
pub struct TopicStats {
    /// The topic.
    pub topic: String,
    /// `out` (iceoryx2 → Zenoh) or `in` (Zenoh → iceoryx2).
    pub direction: &'static str,
    /// The Zenoh key.
    pub key: String,
    /// Samples forwarded.
    pub forwarded: u64,
    /// Incoming samples refused (wrong type or version, malformed), never published.
    pub refused: u64,
    /// Samples missing by the producers' sequence numbers (lost before this bridge).
    pub lost: u64,
    /// Sequence gaps (each a run of lost samples).
    pub gaps: u64,
    /// Incoming samples older than `--max-age-ms`, dropped.
    pub expired: u64,
    /// Incoming samples at or behind the last sequence number of their producer, dropped.
    pub duplicates: u64,
    /// Outgoing samples Zenoh did not take (a session error).
    pub send_errors: u64,
    /// Median latency over the last samples [ms] (incoming only).
    pub latency_p50_ms: Option<f64>,
    /// 99th percentile [ms].
    pub latency_p99_ms: Option<f64>,
    /// Largest latency since start [ms].
    pub latency_max_ms: Option<f64>,
    /// The last refusal, for the log.
    pub last_refusal: Option<String>,
    #[serde(skip)]
    last_seq: HashMap<u128, u64>,
    #[serde(skip)]
    latencies_ns: VecDeque<i64>,
    #[serde(skip)]
    max_latency_ns: Option<i64>,
    #[serde(skip)]
    last_rx: Option<Instant>,
    #[serde(skip)]
    mean_interval_s: f64,
}

impl TopicStats {
    fn new(topic: &str, direction: &'static str, key: String) -> Self {
        Self {
            topic: topic.into(),
            direction,
            key,
            ..Self::default()
        }
    }

    /// Accounts one received sample's sequence number; false: a duplicate (drop it).
    fn sequence(&mut self, source: u128, seq: u64) -> bool {
        match self.last_seq.insert(source, seq) {
            Some(last) if seq <= last => {
                self.last_seq.insert(source, last);
                self.duplicates += 1;
                false
            }
            Some(last) if seq > last + 1 => {
                self.gaps += 1;
                self.lost += seq - last - 1;
                true
            }
            _ => true,
        }
    }

    fn latency(&mut self, ns: i64) {
        if self.latencies_ns.len() == LATENCY_WINDOW {
            self.latencies_ns.pop_front();
        }
        self.latencies_ns.push_back(ns);
        self.max_latency_ns = Some(self.max_latency_ns.map_or(ns, |m| m.max(ns)));
    }

    fn arrived(&mut self, now: Instant) {
        if let Some(last) = self.last_rx {
            let dt = now.duration_since(last).as_secs_f64();
            self.mean_interval_s = if self.mean_interval_s == 0.0 {
                dt
            } else {
                0.99 * self.mean_interval_s + 0.01 * dt
            };
        }
        self.last_rx = Some(now);
    }

    /// An incoming topic that had samples and has had none for 1 s or 10 of its intervals.
    fn silent(&self, now: Instant) -> bool {
        self.last_rx.is_some_and(|t| {
            now.duration_since(t).as_secs_f64() > (10.0 * self.mean_interval_s).max(1.0)
        })
    }

    fn summarise(&mut self) {
        let mut v: Vec<i64> = self.latencies_ns.iter().copied().collect();
        v.sort_unstable();
        let pick = |q: f64| {
            (!v.is_empty()).then(|| v[((v.len() - 1) as f64 * q).round() as usize] as f64 / 1e6)
        };
        self.latency_p50_ms = pick(0.5);
        self.latency_p99_ms = pick(0.99);
        self.latency_max_ms = self.max_latency_ns.map(|m| m as f64 / 1e6);
    }
}

/// The whole stats file.
#[derive(Debug, Serialize)]
struct StatsFile<'a> {
    vehicle: &'a str,
    mode: ZenohMode,
    max_age_ms: u64,
    topics: Vec<&'a TopicStats>,
}

/// Unix time now [ns].
pub fn unix_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

fn check_topics(a: &BridgeArgs) -> Result<(), Failure> {
    let mut problems = Vec::new();
    for (flag, list) in [("--out", &a.out_topics), ("--in", &a.in_topics)] {
        for t in list {
            if topics::type_name(t).is_none() {
                problems.push(format!(
                    "{flag} {t:?}: not a bridged topic (one of {})",
                    TOPICS.join(", ")
                ));
            }
        }
    }
    if a.in_topics.iter().any(|t| t == "health/heartbeat") {
        problems.push(
            "--in health/heartbeat: another set's heartbeats would be taken for this set's \
             services by its supervisor (a fleet back end reads them from Zenoh instead)"
                .into(),
        );
    }
    for t in &a.in_topics {
        if a.out_topics.contains(t) {
            problems.push(format!(
                "{t:?} both --out and --in: the bridge would echo its own samples"
            ));
        }
    }
    if a.out_topics.is_empty() && a.in_topics.is_empty() {
        problems.push("no topic to bridge: give --out TOPIC and/or --in TOPIC".into());
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(config_err(anyhow::anyhow!("{}", problems.join("; "))))
    }
}

/// Samples taken from one outgoing topic before the loop looks at the others and beats: at
/// most a quarter second when every send waits on a full link.
const DRAIN_BATCH: usize = 256;
/// Received samples buffered per incoming topic between two passes of the loop.
const IN_QUEUE: usize = 16_384;
/// A lossless receiver repeats its credit this often while nothing changes: the sender may
/// start (or reconnect) after the receiver's last word, and pub/sub keeps no history.
const CREDIT_REPEAT: Duration = Duration::from_millis(100);

/// An outgoing topic: its iceoryx2 subscriber, Zenoh publisher and counters.
type OutTopic = (
    Box<dyn OutPort>,
    zenoh::pubsub::Publisher<'static>,
    TopicStats,
);
/// A Zenoh subscriber with its queue.
type ZSub = zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;
/// An incoming topic: its iceoryx2 publisher, Zenoh subscriber and counters.
type InTopic = (Box<dyn InPort>, ZSub, TopicStats);

/// The flow control of an outgoing topic of a lossless set ([`crate::flow`]).
struct OutCtl {
    flow: OutFlow,
    credits: ZSub,
    end: zenoh::pubsub::Publisher<'static>,
}

/// An incoming topic of a lossless set: taken in by a thread of its own, which blocks on its
/// slowest consumer as a lossless producer does, while the other topics go on (the far
/// merge may be waiting for one of them).
struct LosslessIn {
    stats: Arc<Mutex<TopicStats>>,
    thread: Option<std::thread::JoinHandle<Result<(), Failure>>>,
}

/// Accounts one received sample (type and version checked first: a refused sample never
/// enters the set, nor the loss and latency figures); its attachment when it is to be
/// published.
fn take_in(
    id: &str,
    port: &mut dyn InPort,
    st: &mut TopicStats,
    sample: &zenoh::sample::Sample,
    max_age_ns: i64,
    now: Instant,
) -> Option<Attachment> {
    st.arrived(now);
    let payload = sample.payload().to_bytes();
    let att = sample.attachment().map(|z| z.to_bytes());
    let p = match port.accept(&payload, att.as_deref()) {
        Ok(p) => p,
        Err(e) => {
            st.refused += 1;
            if st.refused.is_power_of_two() {
                eprintln!("{id}: {}: refused ({} so far): {e}", st.key, st.refused);
            }
            st.last_refusal = Some(e.to_string());
            return None;
        }
    };
    if !st.sequence(p.source, p.seq) {
        return None;
    }
    let latency = unix_ns() - p.sent_unix_ns;
    st.latency(latency);
    if max_age_ns > 0 && latency > max_age_ns {
        st.expired += 1;
        return None;
    }
    Some(p)
}

/// What a lossless incoming topic's thread needs.
struct InThread {
    id: String,
    topic: String,
    domain: Domain,
    data: ZSub,
    end: ZSub,
    credit: zenoh::pubsub::Publisher<'static>,
    receiver: u64,
    wait_subscribers: usize,
    stats: Arc<Mutex<TopicStats>>,
}

fn lock(st: &Mutex<TopicStats>) -> std::sync::MutexGuard<'_, TopicStats> {
    st.lock().unwrap_or_else(|p| p.into_inner())
}

/// One lossless incoming topic: its own node (iceoryx2 ports stay in the thread that made
/// them), publishes every accepted sample (waiting for the slowest consumer), grants the
/// sender credit ([`crate::flow`]) and ends the stream when the sender says it ended.
fn lossless_in(t: InThread) -> Result<(), Failure> {
    let node = format!("{}-{}", t.id, t.topic.replace('/', "-"));
    let bus = Bus::open(&node, &t.domain, Delivery::Lossless).map_err(bus_err)?;
    // Its publisher appears with the first sample: a lossless consumer that sees a producer
    // and then nothing for 2 s takes the stream for silent (and would let the other stream's
    // later samples go first).
    let mut port = topics::in_port(&bus, &t.topic, true)
        .unwrap_or_else(|| unreachable!("checked"))
        .map_err(bus_err)?;
    // Nothing may come before the consumers listen: the sender waits for the first credit.
    while port.subscribers() < t.wait_subscribers {
        if !bus.wait(Duration::from_millis(2)) {
            return Ok(());
        }
    }
    let mut credit = Credit {
        receiver: t.receiver,
        published: 0,
        source: 0,
        seq: 0,
    };
    let send_credit = |c: &Credit| {
        t.credit
            .put(c.encode().to_vec())
            .wait()
            .map_err(|e| runtime(anyhow::anyhow!("credit of {}: {e}", t.topic)))
    };
    send_credit(&credit)?;
    let mut last_credit = Instant::now();
    let mut unacked = 0u64;
    while !bus.stop_requested() {
        // Sent only once every sample of the stream was acknowledged, so all are published.
        while let Ok(Some(_)) = t.end.try_recv() {
            port.release();
            eprintln!(
                "{}: {}: the sender's producers ended: the stream ends here too",
                t.id, t.topic
            );
        }
        let mut next = match t.data.recv_timeout(Duration::from_millis(50)) {
            Ok(s) => s,
            Err(_) => break, // the session closed
        };
        while let Some(sample) = next.take() {
            let now = Instant::now();
            let taken = take_in(&t.id, port.as_mut(), &mut lock(&t.stats), &sample, 0, now);
            if let Some(a) = taken {
                port.publish(&bus).map_err(runtime)?;
                lock(&t.stats).forwarded += 1;
                credit.published += 1;
                (credit.source, credit.seq) = (a.source, a.seq);
                unacked += 1;
                if unacked >= ACK_EVERY {
                    send_credit(&credit)?;
                    (unacked, last_credit) = (0, Instant::now());
                }
            }
            next = t.data.try_recv().ok().flatten();
        }
        if unacked > 0 || last_credit.elapsed() >= CREDIT_REPEAT {
            send_credit(&credit)?;
            (unacked, last_credit) = (0, Instant::now());
        }
    }
    Ok(())
}

/// Runs the bridge until SIGTERM/SIGINT.
pub fn run(a: BridgeArgs) -> Result<(), Failure> {
    check_vehicle(&a.vehicle)?;
    check_topics(&a)?;
    let zcfg = a.zenoh.config()?;
    let (bus, id) = a.bus.open("bridge")?;
    let mut beat = HeartbeatPublisher::new(&bus, &id, DEFAULT_INTERVAL).map_err(bus_err)?;
    beat.publish_now().map_err(bus_err)?;

    let session = zenoh::open(zcfg)
        .wait()
        .map_err(|e| config_err(anyhow::anyhow!("cannot open the Zenoh session: {e}")))?;
    // Live: a real-time stream wants the newest sample, never an old one late, and never a
    // producer held for a slow link: congestion control *drop* (Zenoh waits at most 1 ms for
    // a free batch, then drops, and drops at once while the link stays congested; the far
    // side counts the gap). This is what rmw_zenoh does for best-effort and keep-last
    // topics. Lossless (a replay): *block*, reliable; the credit of [`crate::flow`] keeps
    // the link's queues short, so a put waits for the link's throughput only, never for a
    // far consumer (Zenoh closes a session whose put has blocked for 5 s). Never `express`:
    // unbatched, each sample takes a whole slot of Zenoh's short transmission queue, and a
    // sending thread descheduled for a few milliseconds on a loaded machine dropped
    // hundreds of IMU samples (1.7 % at load 11); batched, a slot holds hundreds.
    let lossless = bus.delivery() == Delivery::Lossless;
    let congestion = match bus.delivery() {
        Delivery::Live => CongestionControl::Drop,
        Delivery::Lossless => CongestionControl::Block,
    };
    // This process's id as a lossless receiver (any value unique among a link's receivers).
    let receiver = (unix_ns() as u64) ^ (u64::from(std::process::id()) << 40);

    let mut waiter = Waiter::new();
    let mut outs: Vec<OutTopic> = Vec::new();
    let mut ctls: Vec<Option<OutCtl>> = Vec::new();
    for t in &a.out_topics {
        let port = topics::out_port(&bus, t)
            .unwrap_or_else(|| unreachable!("checked"))
            .map_err(bus_err)?;
        port.add_to(&mut waiter);
        let k = key(&a.vehicle, t);
        let publisher = session
            .declare_publisher(k.clone())
            .congestion_control(congestion)
            .wait()
            .map_err(|e| runtime(anyhow::anyhow!("zenoh publisher {k}: {e}")))?;
        // Heartbeats are never held: their producers publish them live in any set.
        let ctl = if lossless && t != "health/heartbeat" {
            let (ck, ek) = (
                flow::credit_key(&a.vehicle, t),
                flow::end_key(&a.vehicle, t),
            );
            let credits = session
                .declare_subscriber(ck.clone())
                .with(zenoh::handlers::FifoChannel::new(1024))
                .wait()
                .map_err(|e| runtime(anyhow::anyhow!("zenoh subscriber {ck}: {e}")))?;
            let end = session
                .declare_publisher(ek.clone())
                .congestion_control(CongestionControl::Block)
                .wait()
                .map_err(|e| runtime(anyhow::anyhow!("zenoh publisher {ek}: {e}")))?;
            Some(OutCtl {
                flow: OutFlow::default(),
                credits,
                end,
            })
        } else {
            None
        };
        outs.push((port, publisher, TopicStats::new(t, "out", k)));
        ctls.push(ctl);
    }
    let mut ins: Vec<InTopic> = Vec::new();
    let mut lossless_ins: Vec<LosslessIn> = Vec::new();
    for t in &a.in_topics {
        let k = key(&a.vehicle, t);
        let sub = session
            .declare_subscriber(k.clone())
            .with(zenoh::handlers::FifoChannel::new(IN_QUEUE))
            .wait()
            .map_err(|e| runtime(anyhow::anyhow!("zenoh subscriber {k}: {e}")))?;
        if lossless {
            let (ck, ek) = (
                flow::credit_key(&a.vehicle, t),
                flow::end_key(&a.vehicle, t),
            );
            let end = session
                .declare_subscriber(ek.clone())
                .with(zenoh::handlers::FifoChannel::new(16))
                .wait()
                .map_err(|e| runtime(anyhow::anyhow!("zenoh subscriber {ek}: {e}")))?;
            let credit = session
                .declare_publisher(ck.clone())
                .congestion_control(CongestionControl::Block)
                .wait()
                .map_err(|e| runtime(anyhow::anyhow!("zenoh publisher {ck}: {e}")))?;
            let stats = Arc::new(Mutex::new(TopicStats::new(t, "in", k)));
            let job = InThread {
                id: id.clone(),
                topic: t.clone(),
                domain: bus.domain().clone(),
                data: sub,
                end,
                credit,
                receiver,
                wait_subscribers: a.wait_subscribers,
                stats: stats.clone(),
            };
            let thread = std::thread::Builder::new()
                .name(format!("in {t}"))
                .spawn(move || lossless_in(job))
                .map_err(runtime)?;
            lossless_ins.push(LosslessIn {
                stats,
                thread: Some(thread),
            });
        } else {
            let port = topics::in_port(&bus, t, false)
                .unwrap_or_else(|| unreachable!("checked"))
                .map_err(bus_err)?;
            ins.push((port, sub, TopicStats::new(t, "in", k)));
        }
    }
    eprintln!(
        "{id}: up, vehicle {:?}, zenoh {:?} listen {:?} connect {:?}, out {:?}, in {:?}, max age {} ms, {}",
        a.vehicle,
        a.zenoh.mode,
        a.zenoh.listen,
        a.zenoh.connect,
        a.out_topics,
        a.in_topics,
        a.max_age_ms,
        if lossless {
            "lossless (credit-based flow control)"
        } else {
            "live"
        }
    );
    beat.set_state(service_state::READY).map_err(bus_err)?;

    let max_age_ns = (a.max_age_ms as i64).saturating_mul(1_000_000);
    // Incoming samples are polled: Zenoh delivers them on its own threads, so the loop wakes
    // every millisecond while it has incoming topics or waits for credit (the latency it
    // adds is under 1 ms).
    let idle_wait = if ins.is_empty() && !ctls.iter().any(Option::is_some) {
        Duration::from_millis(100)
    } else {
        Duration::from_millis(1)
    };
    let mut next_stats = Instant::now() + Duration::from_secs(1);
    let mut next_log = Instant::now() + Duration::from_secs(10);
    let mut degraded_topics: Vec<String> = Vec::new();
    while !bus.stop_requested() {
        for ((port, publisher, st), ctl) in outs.iter_mut().zip(ctls.iter_mut()) {
            let mut budget = DRAIN_BATCH;
            if let Some(c) = ctl.as_mut() {
                while let Ok(Some(s)) = c.credits.try_recv() {
                    match Credit::decode(&s.payload().to_bytes()) {
                        Ok(k) => c.flow.credit(&k),
                        Err(e) => {
                            st.refused += 1;
                            st.last_refusal = Some(format!("credit: {e}"));
                        }
                    }
                }
                if port.producers() > 0 {
                    c.flow.producing = true;
                }
                // Looked at every turn, samples taken or not: iceoryx2 connects a subscriber to
                // a new producer only when it looks, and a lossless producer waits only for
                // connected subscribers (a sample for one not yet connected, its buffer full, is
                // dropped).
                let _ = port.has_samples();
                budget = budget.min(c.flow.budget());
            }
            let sent_unix_ns = unix_ns();
            let mut flow = ctl.as_mut().map(|c| &mut c.flow);
            port.drain(budget, &mut |s| {
                let att = Attachment {
                    type_name: topics::type_name(&st.topic).unwrap_or_default().to_string(),
                    seq: s.seq,
                    sent_unix_ns,
                    source: s.origin,
                }
                .encode();
                match publisher.put(s.bytes.to_vec()).attachment(att).wait() {
                    Ok(()) => {
                        st.forwarded += 1;
                        if let Some(f) = flow.as_mut() {
                            f.sent(s.origin, s.seq);
                        }
                    }
                    Err(_) => st.send_errors += 1,
                }
            })
            .map_err(runtime)?;
            // Every producer gone, every sample taken and acknowledged: the stream ended.
            if let Some(c) = ctl.as_mut()
                && c.flow.producing
                && c.flow.receivers() > 0
                && c.flow.in_flight() == 0
                && port.producers() == 0
                && !port.has_samples()
            {
                c.end
                    .put(Vec::<u8>::new())
                    .wait()
                    .map_err(|e| runtime(anyhow::anyhow!("end of {}: {e}", st.topic)))?;
                c.flow.producing = false;
                eprintln!(
                    "{id}: {}: every producer left and the far side has every sample: end sent",
                    st.topic
                );
            }
        }
        let now = Instant::now();
        for (port, sub, st) in ins.iter_mut() {
            while let Ok(Some(sample)) = sub.try_recv() {
                if take_in(&id, port.as_mut(), st, &sample, max_age_ns, now).is_some() {
                    port.publish(&bus).map_err(runtime)?;
                    st.forwarded += 1;
                }
            }
        }
        for l in lossless_ins.iter_mut() {
            if l.thread.as_ref().is_some_and(|t| t.is_finished()) {
                let r = l.thread.take().map(|t| t.join());
                let topic = lock(&l.stats).topic.clone();
                match r {
                    Some(Ok(Ok(()))) if bus.stop_requested() => {}
                    Some(Ok(Err(e))) => return Err(e),
                    _ => {
                        return Err(runtime(anyhow::anyhow!(
                            "the thread taking {topic} in ended"
                        )));
                    }
                }
            }
        }

        let (mut fwd, mut refused, mut lost) = (0, 0, 0);
        for s in outs.iter().map(|o| &o.2).chain(ins.iter().map(|i| &i.2)) {
            (fwd, refused, lost) = (
                fwd + s.forwarded,
                refused + s.refused,
                lost + s.lost + s.expired,
            );
        }
        for l in &lossless_ins {
            let s = lock(&l.stats);
            (fwd, refused, lost) = (
                fwd + s.forwarded,
                refused + s.refused,
                lost + s.lost + s.expired,
            );
        }
        beat.set_counters(fwd, refused, lost);
        // A lossless stream pauses whenever its far consumers work (a hand-over): not a
        // silent link.
        let silent: Vec<String> = ins
            .iter()
            .filter(|i| i.2.silent(now))
            .map(|i| i.2.topic.clone())
            .collect();
        if silent != degraded_topics {
            let state = if silent.is_empty() {
                eprintln!("{id}: every incoming topic flows again");
                service_state::READY
            } else {
                eprintln!("{id}: silent (link down?): {}", silent.join(", "));
                service_state::DEGRADED
            };
            beat.set_state(state).map_err(bus_err)?;
            degraded_topics = silent;
        }
        beat.tick().map_err(bus_err)?;

        if now >= next_stats {
            next_stats = now + Duration::from_secs(1);
            let log = now >= next_log;
            if log {
                next_log = now + Duration::from_secs(10);
            }
            report(&id, &a, &mut outs, &mut ins, &lossless_ins, log);
        }
        if waiter.wait(idle_wait) == WaitOutcome::Interrupted && bus.stop_requested() {
            break;
        }
    }
    beat.stopping();
    // A thread waiting on a consumer that stopped first is not waited for long.
    let t0 = Instant::now();
    while lossless_ins
        .iter()
        .any(|l| l.thread.as_ref().is_some_and(|t| !t.is_finished()))
        && t0.elapsed() < Duration::from_secs(1)
    {
        std::thread::sleep(Duration::from_millis(10));
    }
    // The last second's figures, so the stats file and the log end with the whole run.
    report(&id, &a, &mut outs, &mut ins, &lossless_ins, true);
    let _ = session.close().wait();
    Ok(())
}

/// Summarises every topic's figures and writes the `--stats` file; with `log`, one log line
/// per topic as well.
fn report(
    id: &str,
    a: &BridgeArgs,
    outs: &mut [OutTopic],
    ins: &mut [InTopic],
    lossless_ins: &[LosslessIn],
    log: bool,
) {
    for s in outs
        .iter_mut()
        .map(|o| &mut o.2)
        .chain(ins.iter_mut().map(|i| &mut i.2))
    {
        s.summarise();
    }
    let threaded: Vec<TopicStats> = lossless_ins
        .iter()
        .map(|l| {
            let mut s = lock(&l.stats);
            s.summarise();
            s.clone()
        })
        .collect();
    let all: Vec<&TopicStats> = outs
        .iter()
        .map(|o| &o.2)
        .chain(ins.iter().map(|i| &i.2))
        .chain(threaded.iter())
        .collect();
    if let Some(path) = &a.stats {
        let file = StatsFile {
            vehicle: &a.vehicle,
            mode: a.zenoh.mode,
            max_age_ms: a.max_age_ms,
            topics: all.clone(),
        };
        let text = serde_json::to_string_pretty(&file).unwrap_or_default();
        let tmp = path.with_extension("json.tmp");
        if std::fs::write(&tmp, text).is_ok() {
            let _ = std::fs::rename(&tmp, path);
        }
    }
    if log {
        for s in all {
            eprintln!(
                "{id}: {} {}: forwarded {} refused {} lost {} ({} gaps) expired {} \
                 duplicates {} latency p50 {:.2?} p99 {:.2?} max {:.2?} ms",
                s.direction,
                s.key,
                s.forwarded,
                s.refused,
                s.lost,
                s.gaps,
                s.expired,
                s.duplicates,
                s.latency_p50_ms,
                s.latency_p99_ms,
                s.latency_max_ms
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequence_gaps_duplicates_and_new_producers() {
        let mut s = TopicStats::default();
        assert!(s.sequence(1, 10));
        assert!(s.sequence(1, 11));
        assert!(s.sequence(1, 15)); // 12, 13, 14 lost
        assert_eq!((s.lost, s.gaps), (3, 1));
        assert!(!s.sequence(1, 15)); // the same again
        assert!(!s.sequence(1, 3)); // behind
        assert_eq!(s.duplicates, 2);
        // A restarted producer (a new publisher id) starts again at 0: no loss.
        assert!(s.sequence(2, 0));
        assert!(s.sequence(1, 16));
        assert_eq!((s.lost, s.gaps), (3, 1));
    }

    #[test]
    fn latency_percentiles() {
        let mut s = TopicStats::default();
        for ms in 1..=100 {
            s.latency(ms * 1_000_000);
        }
        s.summarise();
        assert_eq!(s.latency_p50_ms, Some(51.0)); // index round(99 × 0.5) = 50
        assert_eq!(s.latency_p99_ms, Some(99.0));
        assert_eq!(s.latency_max_ms, Some(100.0));
    }

    #[test]
    fn bad_configuration_is_named() {
        let parse = |args: &[&str]| {
            use clap::Parser;
            #[derive(Parser)]
            struct Cli {
                #[command(flatten)]
                a: BridgeArgs,
            }
            let mut v = vec!["x"];
            v.extend_from_slice(args);
            Cli::parse_from(v).a
        };
        let e = check_topics(&parse(&["--out", "imu/nothing"])).unwrap_err();
        assert!(format!("{}", e.error).contains("imu/nothing"));
        let e = check_topics(&parse(&["--in", "health/heartbeat"])).unwrap_err();
        assert!(format!("{}", e.error).contains("supervisor"));
        let e =
            check_topics(&parse(&["--in", "nav/solution", "--out", "nav/solution"])).unwrap_err();
        assert!(format!("{}", e.error).contains("echo"));
        assert!(check_topics(&parse(&["--out", "imu/increments", "--in", "nav/solution"])).is_ok());
        assert!(check_vehicle("car-1").is_ok());
        assert!(check_vehicle("car/1").is_err());
        assert!(check_vehicle("*").is_err());
        let z = parse(&["--zenoh-mode", "client", "--out", "imu/increments"]);
        assert!(z.zenoh.config().is_err());
    }
}
