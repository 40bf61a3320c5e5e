//! `align` and `navfilter`: the two halves of `ldvnav_fusion::Fusion` as processes.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::Duration;

use clap::Args;
use ldvnav_bus::catalogue::{Align, FilterStatusTopic, Nav};
use ldvnav_bus::health::{DEFAULT_INTERVAL, HeartbeatPublisher};
use ldvnav_bus::input::{InputStats, Next, Sample, SensorInput};
use ldvnav_bus::{Delivery, Pub, Sub, monotonic_ns};
use ldvnav_fusion::{Aligner, NavHalf, Outputs, SampleError, merge_key};
use ldvnav_samples::{
    AlignmentSolution, FilterStatus, NavSolution, align_phase, nav_health, service_state,
};

use crate::acq::write_stamps;
use crate::{BusArgs, Failure, NavArgs};

/// Arguments of `align` and `navfilter`.
#[derive(Args, Debug, Clone)]
pub struct ConsumerArgs {
    #[command(flatten)]
    #[allow(missing_docs)]
    pub bus: BusArgs,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub nav: NavArgs,
    /// Write `t_ns,publish_monotonic_ns` of every navigation solution to this CSV at exit
    /// (navfilter; latency benchmarks).
    #[arg(long)]
    pub stamps: Option<PathBuf>,
    /// Navfilter: write the filter state (with its covariance) here every second of sensor
    /// time, and resume from it when (re)started within `--resume-max-age-s` instead of
    /// waiting for a new alignment.
    #[arg(long)]
    pub resume_file: Option<PathBuf>,
    /// Oldest resume file accepted [s of wall time].
    #[arg(long, default_value_t = 30.0)]
    pub resume_max_age_s: f64,
    /// Wake-up on the IMU stream in live runs: `predictive` sleeps until just before the next
    /// expected sample and polls (lower latency), `event` waits for every notification.
    #[arg(long, value_enum, default_value = "predictive")]
    pub wake: WakeArg,
}

/// `--wake`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum WakeArg {
    /// Predictive (periodic streams).
    Predictive,
    /// Event per notification.
    Event,
}

/// Heart-beat and status cadence of the consumer loops.
const TICK: Duration = Duration::from_millis(50);

/// Rejected-sample messages printed in full before the log is thinned to one per 1000.
const LOG_FIRST_REJECTIONS: u64 = 10;

struct Rejections {
    service: &'static str,
    n: u64,
}

impl Rejections {
    fn note(&mut self, e: &SampleError) {
        self.n += 1;
        if self.n <= LOG_FIRST_REJECTIONS || self.n.is_multiple_of(1000) {
            eprintln!("{}: rejected ({} so far): {e}", self.service, self.n);
        }
    }
}

/// `align`: in-motion alignment; publishes the window track and the hand-over, then idles
/// (its publisher keeps the hand-over for a late or restarted filter).
pub fn run_align(a: ConsumerArgs) -> Result<(), Failure> {
    let cfg = a.nav.config()?;
    let (bus, id) = a.bus.open("align")?;
    let mut input =
        Some(SensorInput::new(&bus, cfg.imu.rate_hz, cfg.ldv.rate_hz).map_err(Failure::bus)?);
    // A hand-over is never dropped, live or not.
    let mut out_align =
        Pub::<Align>::with_delivery(&bus, Delivery::Lossless).map_err(Failure::bus)?;
    let mut hb = HeartbeatPublisher::new(&bus, &id, DEFAULT_INTERVAL).map_err(Failure::bus)?;
    let mut aligner = Aligner::new(cfg).map_err(Failure::config)?;
    hb.set_state(service_state::READY).map_err(Failure::bus)?;
    let mut out = Outputs::default();
    let mut rej = Rejections {
        service: "align",
        n: 0,
    };
    let mut last_stats = InputStats::default();
    loop {
        let Some(inp) = input.as_mut() else {
            // Done: nothing to consume; stay for the hand-over's history until stopped.
            if !bus.wait(TICK) {
                break;
            }
            hb.tick().map_err(Failure::runtime)?;
            continue;
        };
        match inp.next(&bus, TICK).map_err(Failure::runtime)? {
            Next::Sample(s) => {
                out.clear();
                let r = match &s {
                    Sample::Imu(i) => aligner.push_imu(i, &mut out),
                    Sample::Ldv(l) => aligner.push_ldv(l, &mut out),
                };
                if let Err(e) = r {
                    rej.note(&e);
                }
                for x in &out.align {
                    out_align.send(x).map_err(Failure::runtime)?;
                }
                out_align.notify_pending().map_err(Failure::runtime)?;
                if aligner.is_complete() {
                    // Unsubscribe: a lossless producer must not wait for a consumer that
                    // no longer reads.
                    input = None;
                }
            }
            Next::Idle => {}
            Next::EndOfInput | Next::Stop => break,
        }
        if let Some(i) = input.as_ref() {
            last_stats = i.stats();
        }
        hb.set_counters(
            out_align.sent(),
            rej.n,
            last_stats.lost[0] + last_stats.lost[1],
        );
        let c = aligner.counters();
        hb.set_imu_gaps(c.imu_gaps, c.imu_gap_ns as f64 * 1e-9);
        hb.tick().map_err(Failure::runtime)?;
    }
    hb.stopping();
    eprintln!("align: stopped; input {last_stats:?}, rejected {}", rej.n);
    Ok(())
}

/// Input held by the navigation filter until its hand-over: 120 s of IMU and LDV, far more
/// than the alignment service can lag behind it (both read the same producers, which run at
/// most one subscriber buffer ahead of the slower).
const HOLD_MAX_SAMPLES: usize = 36_000;

/// `navfilter`: waits for the hand-over, then runs the filter and dead reckoning; publishes
/// the navigation solution at the IMU rate and the filter status at the LDV rate.
pub fn run_navfilter(a: ConsumerArgs) -> Result<(), Failure> {
    let cfg = a.nav.config()?;
    let (bus, id) = a.bus.open("navfilter")?;
    let mut input =
        SensorInput::new(&bus, cfg.imu.rate_hz, cfg.ldv.rate_hz).map_err(Failure::bus)?;
    let align_in = Sub::<Align>::new(&bus).map_err(Failure::bus)?;
    let mut nav_out = Pub::<Nav>::new(&bus).map_err(Failure::bus)?;
    let mut status_out = Pub::<FilterStatusTopic>::new(&bus).map_err(Failure::bus)?;
    let mut hb = HeartbeatPublisher::new(&bus, &id, DEFAULT_INTERVAL).map_err(Failure::bus)?;
    let mut navigator = NavHalf::new(cfg, false).map_err(Failure::config)?;
    if let Some(path) = &a.resume_file
        && let Some(snap) = load_snapshot(path, a.resume_max_age_s)
    {
        match navigator.resume(&snap) {
            Ok(()) => eprintln!(
                "navfilter: resumed from {} (state at {} ns)",
                path.display(),
                snap.t_ns
            ),
            Err(e) => eprintln!("navfilter: not resuming from {}: {e}", path.display()),
        }
    }
    hb.set_state(service_state::READY).map_err(Failure::bus)?;
    let mut f = Filter {
        navigator,
        held: VecDeque::new(),
        pending: None,
        window: Vec::new(),
        out: Outputs::default(),
        rej: Rejections {
            service: "navfilter",
            n: 0,
        },
        stamps: a.stamps.as_ref().map(|_| Vec::new()),
        snapshots: a.resume_file.clone().map(SnapshotWriter::start),
        last_snapshot_ns: 0,
        queue: OutQueue::new(bus.delivery()),
        last_sent: None,
        nav_seq_offset: 0,
    };
    let mut ended = false;
    // Live: when input stops while navigating, say so once (nav_health::INPUT_ENDED).
    let live = bus.delivery() == Delivery::Live;
    let mut last_input = std::time::Instant::now();
    let mut input_ended_reported = false;
    let (mut seen_silences, mut last_silence) = (0u64, None::<std::time::Instant>);
    loop {
        while let Some(r) = align_in.try_recv().map_err(Failure::runtime)? {
            if f.navigator.is_navigating() || f.pending.is_some() {
                continue;
            }
            match r.value.phase {
                // The window's messages, for the beam navigator's re-navigation.
                align_phase::TRACK => f.window.push(r.value),
                align_phase::FAILED => f.window.clear(),
                align_phase::COMPLETE => {
                    f.window.push(r.value);
                    f.pending = Some(r.value);
                    f.release_held(&mut nav_out, &mut status_out, &mut hb)?;
                }
                _ => {}
            }
        }
        align_in.take_events();
        if ended {
            // Input is over; the hand-over may still be on its way from a slower aligner.
            if f.navigator.is_navigating() || f.pending.is_some() || !bus.wait(TICK) {
                break;
            }
            hb.tick().map_err(Failure::runtime)?;
            continue;
        }
        match input.next(&bus, TICK).map_err(Failure::runtime)? {
            Next::Sample(s) => {
                last_input = std::time::Instant::now();
                input_ended_reported = false;
                f.feed(s, &mut nav_out, &mut status_out, &mut hb)?
            }
            Next::Idle => {
                f.drain(&mut nav_out, &mut status_out)?;
                if live
                    && !input_ended_reported
                    && f.queue.nav.is_empty()
                    && last_input.elapsed().as_secs_f64() > nav_health::INPUT_ENDED_AFTER_S
                    && f.navigator.is_navigating()
                {
                    input_ended_reported = true;
                    f.report_input_ended(&mut nav_out)?;
                }
                nav_out.notify_pending().map_err(Failure::runtime)?;
                status_out.notify_pending().map_err(Failure::runtime)?;
            }
            Next::EndOfInput => ended = true,
            Next::Stop => break,
        }
        let st = input.stats();
        hb.set_counters(
            nav_out.sent(),
            f.rej.n,
            st.lost[0] + st.lost[1] + nav_out.dropped(),
        );
        let c = f.navigator.counters();
        hb.set_imu_gaps(c.imu_gaps, c.imu_gap_ns as f64 * 1e-9);
        // Degraded while an input has fallen silent recently (a producer restarting, a
        // sensor dropping out), not for the rest of the run after one silence.
        let silences = st.silences.iter().sum::<u64>();
        if silences != seen_silences {
            seen_silences = silences;
            last_silence = Some(std::time::Instant::now());
        }
        let degraded = f.navigator.is_navigating()
            && (input_ended_reported
                || last_silence.is_some_and(|t| t.elapsed() < DEGRADED_AFTER_SILENCE));
        let want = if degraded {
            service_state::DEGRADED
        } else {
            service_state::READY
        };
        if hb.state() != want {
            hb.set_state(want).map_err(Failure::runtime)?;
        }
        hb.tick().map_err(Failure::runtime)?;
    }
    f.flush(&mut nav_out, &mut status_out)?;
    nav_out.notify_pending().map_err(Failure::runtime)?;
    status_out.notify_pending().map_err(Failure::runtime)?;
    hb.stopping();
    eprintln!(
        "navfilter: stopped; input {:?}, rejected {}",
        input.stats(),
        f.rej.n
    );
    if let (Some(path), Some(v)) = (&a.stamps, &f.stamps) {
        write_stamps(path, v).map_err(Failure::runtime)?;
    }
    Ok(())
}

struct Filter {
    navigator: NavHalf,
    /// Samples received before the hand-over is known.
    held: VecDeque<Sample>,
    /// A hand-over whose trigger sample has not been reached yet.
    pending: Option<AlignmentSolution>,
    /// The completed window's TRACK epochs and its COMPLETE solution.
    window: Vec<AlignmentSolution>,
    out: Outputs,
    rej: Rejections,
    stamps: Option<Vec<(u64, u64)>>,
    snapshots: Option<SnapshotWriter>,
    last_snapshot_ns: u64,
    queue: OutQueue,
    /// The last solution sent (as sent).
    last_sent: Option<NavSolution>,
    /// Solutions this process added to the navigator's sequence (the input-ended reports), so
    /// the stream's sequence numbers stay gap- and duplicate-free.
    nav_seq_offset: u64,
}

/// Outputs on their way to the bus, in the order they were made.
///
/// Live, they leave at a bounded rate. Why: at the hand-over the beam navigator re-navigates
/// the alignment window and emits it at once — 12 000 solutions and 6 000 statuses for the
/// smoke drive's 60 s — and a live publisher drops what a subscriber's buffer (4096, 2048)
/// cannot take: the recorder lost a third of the back-filled window. Paced at
/// [`LIVE_OUTPUT_RATE_HZ`] the burst drains in a quarter of a second while the live solutions
/// queue behind it (their order, and so every subscriber's sequence accounting, is kept).
/// Lossless sets block on the slowest subscriber anyway and send at once.
struct OutQueue {
    nav: VecDeque<NavSolution>,
    status: VecDeque<FilterStatus>,
    paced: bool,
    /// Samples the bucket may send now, and when it was last filled [ns].
    tokens: f64,
    filled_ns: u64,
}

/// Live output rate while a backlog drains, per stream [samples/s]: well above any live rate
/// (200 Hz × a 20× replay), well below what a subscriber drains (the recorder: 2 M/s).
const LIVE_OUTPUT_RATE_HZ: f64 = 50_000.0;

/// Largest burst the bucket allows, per stream: a quarter of the smallest subscriber buffer.
const LIVE_OUTPUT_BURST: f64 = 512.0;

impl OutQueue {
    fn new(delivery: Delivery) -> Self {
        Self {
            nav: VecDeque::new(),
            status: VecDeque::new(),
            paced: delivery == Delivery::Live,
            tokens: LIVE_OUTPUT_BURST,
            filled_ns: monotonic_ns(),
        }
    }

    /// How many of each stream may go out now, at most `wanted`. The clock is read only when
    /// the bucket cannot cover them: in steady state the queue holds one epoch's outputs, and
    /// the receive path need not pay a clock read per sample.
    fn budget(&mut self, wanted: usize) -> usize {
        if !self.paced {
            return wanted;
        }
        if self.tokens >= wanted as f64 {
            return wanted;
        }
        let now = monotonic_ns();
        let dt = now.saturating_sub(self.filled_ns) as f64 * 1e-9;
        self.filled_ns = now;
        self.tokens = (self.tokens + dt * LIVE_OUTPUT_RATE_HZ).min(LIVE_OUTPUT_BURST);
        (self.tokens as usize).min(wanted)
    }
}

/// Longest hand-over during which the navigation filter keeps beating from its helper thread
/// (wall time): ten times the replica window's re-navigation on a loaded 2-core machine.
const HAND_OVER_BEAT_LIMIT: Duration = Duration::from_secs(60);

/// How long the navigation filter reports DEGRADED after an input fell silent (wall time).
const DEGRADED_AFTER_SILENCE: Duration = Duration::from_secs(5);

/// Sensor time between two resume snapshots [ns].
const SNAPSHOT_INTERVAL_NS: u64 = 1_000_000_000;

/// The resume file: the snapshot and the set it belongs to.
#[derive(serde::Serialize, serde::Deserialize)]
struct ResumeFile {
    /// `LDVNAV_EPOCH_NS` of the set that wrote it: a new run of the set (a new epoch, its sensor
    /// clock restarted) must not resume a previous run's state.
    epoch_ns: Option<u64>,
    snapshot: ldvnav_fusion::Snapshot,
}

fn set_epoch() -> Option<u64> {
    std::env::var("LDVNAV_EPOCH_NS").ok()?.parse().ok()
}

/// A resume snapshot if the file exists, parses, is recent enough and is this set's.
fn load_snapshot(path: &std::path::Path, max_age_s: f64) -> Option<ldvnav_fusion::Snapshot> {
    let meta = std::fs::metadata(path).ok()?;
    let age = meta.modified().ok()?.elapsed().unwrap_or_default();
    if age.as_secs_f64() > max_age_s {
        eprintln!(
            "navfilter: {} is {:.0} s old: aligning afresh",
            path.display(),
            age.as_secs_f64()
        );
        return None;
    }
    let text = std::fs::read_to_string(path).ok()?;
    match serde_json::from_str::<ResumeFile>(&text) {
        Ok(f) if f.epoch_ns == set_epoch() => Some(f.snapshot),
        Ok(_) => {
            eprintln!(
                "navfilter: {} is from another run of the set: aligning afresh",
                path.display()
            );
            None
        }
        Err(e) => {
            eprintln!(
                "navfilter: {}: not a snapshot ({e}): aligning afresh",
                path.display()
            );
            None
        }
    }
}

/// Writes the resume snapshots on its own thread: a write can block for seconds when the disk
/// is busy (the kernel throttles writers while it writes back), and in the filter's loop that
/// stopped its heartbeats (the soak saw the navigation filter killed as hung at load 12). A
/// snapshot offered while the previous one is still being written is skipped; the next second
/// brings a newer one.
struct SnapshotWriter {
    tx: Option<std::sync::mpsc::SyncSender<ldvnav_fusion::Snapshot>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl SnapshotWriter {
    fn start(path: PathBuf) -> Self {
        let (tx, rx) = std::sync::mpsc::sync_channel::<ldvnav_fusion::Snapshot>(1);
        let thread = std::thread::spawn(move || {
            for snap in rx {
                if let Err(e) = save_snapshot(&path, &snap) {
                    eprintln!("navfilter: writing {}: {e}", path.display());
                }
            }
        });
        Self {
            tx: Some(tx),
            thread: Some(thread),
        }
    }

    fn offer(&self, snap: ldvnav_fusion::Snapshot) {
        if let Some(tx) = &self.tx {
            let _ = tx.try_send(snap);
        }
    }
}

impl Drop for SnapshotWriter {
    fn drop(&mut self) {
        // The last snapshot offered is written before the process goes.
        drop(self.tx.take());
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Writes a snapshot atomically (a reader never sees half a file).
fn save_snapshot(path: &std::path::Path, s: &ldvnav_fusion::Snapshot) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    let file = ResumeFile {
        epoch_ns: set_epoch(),
        snapshot: s.clone(),
    };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(
        &tmp,
        serde_json::to_vec(&file).map_err(std::io::Error::other)?,
    )?;
    std::fs::rename(tmp, path)
}

impl Filter {
    /// One sample in processing order. Before the hand-over it is held (or, beyond the hold
    /// limit, taken into the navigator's bookkeeping); with a hand-over pending, samples up to
    /// its trigger are bookkeeping and the first one after it starts navigation — exactly the
    /// cut `Fusion` makes in one process.
    fn feed(
        &mut self,
        s: Sample,
        nav: &mut Pub<Nav>,
        st: &mut Pub<FilterStatusTopic>,
        hb: &mut HeartbeatPublisher,
    ) -> Result<(), Failure> {
        if !self.navigator.is_navigating() {
            match self.pending {
                None => {
                    self.held.push_back(s);
                    if self.held.len() > HOLD_MAX_SAMPLES
                        && let Some(old) = self.held.pop_front()
                    {
                        self.push(old, nav, st)?;
                    }
                    return Ok(());
                }
                Some(a) => {
                    if merge_key(s.t_ns(), s.rank()) > merge_key(a.trigger_t_ns, a.trigger_stream) {
                        self.out.clear();
                        if let Err(e) = self.hand_over(hb) {
                            eprintln!("navfilter: hand-over refused: {e}");
                        }
                        // The beam navigator's re-navigated window goes out at the hand-over.
                        self.publish(nav, st)?;
                        self.pending = None;
                    }
                }
            }
        }
        self.push(s, nav, st)
    }

    /// The hand-over: the beam navigator re-navigates the whole alignment window, twice, with
    /// a smoother between (seconds for the replica's 300 s window on a loaded machine). It runs
    /// on a helper thread while this one keeps the heartbeats going, up to
    /// [`HAND_OVER_BEAT_LIMIT`]: the supervisor took the busy filter for hung (3 s without a
    /// beat) and killed it in the middle of its hand-over. A hand-over that takes longer than
    /// the limit stops the beats again, so a real hang inside it is still caught.
    fn hand_over(&mut self, hb: &mut HeartbeatPublisher) -> Result<(), ldvnav_fusion::StartError> {
        let (navigator, window, out) = (&mut self.navigator, &self.window, &mut self.out);
        std::thread::scope(|scope| {
            let work = scope.spawn(|| navigator.start_with(window, out));
            let t0 = std::time::Instant::now();
            while !work.is_finished() {
                if t0.elapsed() < HAND_OVER_BEAT_LIMIT {
                    let _ = hb.tick();
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            work.join().unwrap_or_else(|p| std::panic::resume_unwind(p))
        })
    }

    fn release_held(
        &mut self,
        nav: &mut Pub<Nav>,
        st: &mut Pub<FilterStatusTopic>,
        hb: &mut HeartbeatPublisher,
    ) -> Result<(), Failure> {
        if let (Some(a), Some(first)) = (self.pending, self.held.front())
            && merge_key(first.t_ns(), first.rank()) > merge_key(a.trigger_t_ns, a.trigger_stream)
        {
            // Started late (or restarted): the samples up to the trigger are gone; start at
            // the first one held. Not byte-identical with an offline run, and said so.
            eprintln!(
                "navfilter: hand-over at {} ns precedes the oldest held sample ({} ns): starting late",
                a.trigger_t_ns,
                first.t_ns()
            );
        }
        while let Some(s) = self.held.pop_front() {
            self.feed(s, nav, st, hb)?;
        }
        Ok(())
    }

    fn push(
        &mut self,
        s: Sample,
        nav: &mut Pub<Nav>,
        st: &mut Pub<FilterStatusTopic>,
    ) -> Result<(), Failure> {
        self.out.clear();
        let r = match &s {
            Sample::Imu(i) => self.navigator.push_imu(i, &mut self.out),
            Sample::Ldv(l) => self.navigator.push_ldv(l, &mut self.out),
        };
        if let Err(e) = r {
            self.rej.note(&e);
        }
        self.publish(nav, st)?;
        if let Some(w) = &self.snapshots
            && s.t_ns() >= self.last_snapshot_ns + SNAPSHOT_INTERVAL_NS
            && let Some(snap) = self.navigator.snapshot()
        {
            self.last_snapshot_ns = s.t_ns();
            w.offer(snap);
        }
        Ok(())
    }

    /// Queues what the last call produced and sends what the pace allows.
    fn publish(
        &mut self,
        nav: &mut Pub<Nav>,
        st: &mut Pub<FilterStatusTopic>,
    ) -> Result<(), Failure> {
        self.queue.nav.extend(self.out.nav.iter().copied());
        self.queue.status.extend(self.out.status.iter().copied());
        self.drain(nav, st)
    }

    /// Sends queued outputs, as many as the pace allows.
    fn drain(
        &mut self,
        nav: &mut Pub<Nav>,
        st: &mut Pub<FilterStatusTopic>,
    ) -> Result<(), Failure> {
        if self.queue.nav.is_empty() && self.queue.status.is_empty() {
            return Ok(());
        }
        let budget = self
            .queue
            .budget(self.queue.nav.len().max(self.queue.status.len()));
        let (n_nav, n_st) = (
            budget.min(self.queue.nav.len()),
            budget.min(self.queue.status.len()),
        );
        for mut x in self.queue.nav.drain(..n_nav) {
            x.seq += self.nav_seq_offset;
            nav.send(&x).map_err(Failure::runtime)?;
            self.last_sent = Some(x);
            if let Some(v) = self.stamps.as_mut() {
                v.push((x.t_ns, monotonic_ns()));
            }
        }
        for x in self.queue.status.drain(..n_st) {
            st.send(&x).map_err(Failure::runtime)?;
        }
        if self.queue.paced {
            self.queue.tokens -= n_nav.max(n_st) as f64;
        }
        Ok(())
    }

    /// Input has stopped: the latest solution once more, flagged no longer aided
    /// ([`nav_health::INPUT_ENDED`]), so a viewer or the supervisor knows the track ends here.
    fn report_input_ended(&mut self, nav: &mut Pub<Nav>) -> Result<(), Failure> {
        let Some(mut x) = self.last_sent else {
            return Ok(());
        };
        x.seq += 1;
        x.health =
            (x.health & !nav_health::LDV_AIDING) | nav_health::COASTING | nav_health::INPUT_ENDED;
        self.nav_seq_offset += 1;
        nav.send(&x).map_err(Failure::runtime)?;
        self.last_sent = Some(x);
        eprintln!(
            "navfilter: no input for {:.0} s after sensor time {:.2} s: the drive ended or the \
             sources are gone; the solution is no longer aided",
            nav_health::INPUT_ENDED_AFTER_S,
            x.t_ns as f64 * 1e-9
        );
        Ok(())
    }

    /// Sends everything still queued (at the end of the run), paced.
    fn flush(
        &mut self,
        nav: &mut Pub<Nav>,
        st: &mut Pub<FilterStatusTopic>,
    ) -> Result<(), Failure> {
        while !(self.queue.nav.is_empty() && self.queue.status.is_empty()) {
            self.drain(nav, st)?;
            std::thread::sleep(Duration::from_millis(1));
        }
        Ok(())
    }
}
