//! `align` and `navfilter`: the two halves of `ldvnav_fusion::Fusion` as processes.

use std::path::PathBuf;
use std::time::Duration;

use clap::Args;
use ldvnav_bus::catalogue::{Align, FilterStatusTopic, Nav};
use ldvnav_bus::health::{DEFAULT_INTERVAL, HeartbeatPublisher};
use ldvnav_bus::input::{InputStats, Next, Sample, SensorInput, StreamUse};
use ldvnav_bus::{Delivery, Pub, Sub, monotonic_ns};
use ldvnav_fusion::{Aligner, Chain, NavHalf, NavStage, Outputs, SampleError, SampleSink};
use ldvnav_samples::{NavSolution, StreamKind, nav_health, service_state};

use crate::acq::write_stamps;
use crate::out_queue::OutQueue;
use crate::snapshot::SnapshotWriter;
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
    /// expected sample and polls, `event` waits for every notification. Event by default: on
    /// a loaded machine the polling spin costs the process its wake-up preference and the
    /// latency goes to milliseconds unless it runs SCHED_FIFO (BENCHMARKS.md, table 2).
    #[arg(long, value_enum, default_value = "event")]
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
            tracing::warn!(
                "{}: rejected ({} so far): {}",
                self.service,
                self.n,
                Chain(e)
            );
        }
    }
}

/// `align`: in-motion alignment; publishes the window track and the hand-over, then idles
/// (its publisher keeps the hand-over for a late or restarted filter).
pub fn run_align(a: ConsumerArgs) -> Result<(), Failure> {
    let cfg = a.nav.config()?;
    let (bus, id) = a.bus.open("align")?;
    let mut input =
        Some(SensorInput::new(&bus, &uses(&cfg.alignment_streams())).map_err(Failure::bus)?);
    // A hand-over is never dropped, live or not; a lossless set takes the track in slices
    // (each step's outputs go out at its end, `notify_pending` below).
    let mut out_align = match bus.delivery() {
        Delivery::Lossless => Pub::<Align>::batching(&bus),
        Delivery::Live => Pub::<Align>::with_delivery(&bus, Delivery::Lossless),
    }
    .map_err(Failure::bus)?;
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
                if let Err(e) = aligner.push(&s, &mut out) {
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
        hb.set_counters(out_align.sent(), rej.n, last_stats.lost_total());
        let c = aligner.counters();
        hb.set_imu_gaps(c.imu_gaps, c.imu_gap_ns as f64 * 1e-9);
        hb.tick().map_err(Failure::runtime)?;
    }
    hb.stopping();
    tracing::info!("align: stopped; input {last_stats:?}, rejected {}", rej.n);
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
    let streams = uses(&cfg.navigation_streams());
    let mut input = SensorInput::new(&bus, &streams).map_err(Failure::bus)?;
    // `--wake` (live only; a lossless replay always waits on events).
    input.set_predictive(a.wake == WakeArg::Predictive);
    if streams.iter().any(|u| u.kind == StreamKind::Gps) {
        tracing::info!(
            "navfilter: mode {} fuses GNSS fixes ({})",
            cfg.mode.name(),
            StreamKind::Gps.info().service
        );
    }
    let align_in = Sub::<Align>::new(&bus).map_err(Failure::bus)?;
    // Lossless: in slices, sent when full, when the input pauses and at the end.
    let mut nav_out = Pub::<Nav>::batching(&bus).map_err(Failure::bus)?;
    let mut status_out = Pub::<FilterStatusTopic>::batching(&bus).map_err(Failure::bus)?;
    let mut hb = HeartbeatPublisher::new(&bus, &id, DEFAULT_INTERVAL).map_err(Failure::bus)?;
    let mut stage = NavStage::new(
        NavHalf::new(cfg, false).map_err(Failure::config)?,
        HOLD_MAX_SAMPLES,
    );
    if let Some(path) = &a.resume_file
        && let Some(snap) = crate::snapshot::load(path, a.resume_max_age_s, set_epoch())
    {
        match stage.resume(&snap) {
            Ok(()) => tracing::info!(
                "navfilter: resumed from {} (state at {} ns)",
                path.display(),
                snap.t_ns
            ),
            Err(e) => tracing::warn!("navfilter: not resuming from {}: {e}", path.display()),
        }
    }
    hb.set_state(service_state::READY).map_err(Failure::bus)?;
    let mut f = Filter {
        stage,
        rejected: Vec::new(),
        late_reported: false,
        out: Outputs::default(),
        rej: Rejections {
            service: "navfilter",
            n: 0,
        },
        stamps: a.stamps.as_ref().map(|_| Vec::new()),
        snapshots: a
            .resume_file
            .clone()
            .map(|p| SnapshotWriter::start(p, set_epoch())),
        last_snapshot_ns: 0,
        queue: OutQueue::new(bus.delivery() == Delivery::Live),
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
        let mut aligned = false;
        while let Some(r) = align_in.try_recv().map_err(Failure::runtime)? {
            aligned = true;
            f.feed_align(&r.value, &mut nav_out, &mut status_out, &mut hb)?;
        }
        if aligned {
            // Its notifications, drained only when it delivered (they come with its data, and
            // it is polled, not waited on): a read of the event socket per input sample was
            // a third of the replay's navigation filter.
            align_in.take_events();
        }
        if ended {
            // Input is over; the hand-over may still be on its way from a slower aligner.
            if f.stage.is_navigating() || f.stage.has_hand_over() || !bus.wait(TICK) {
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
                align_in.take_events();
                f.drain(&mut nav_out, &mut status_out)?;
                if live
                    && !input_ended_reported
                    && f.queue.nav.is_empty()
                    && last_input.elapsed().as_secs_f64() > nav_health::INPUT_ENDED_AFTER_S
                    && f.stage.is_navigating()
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
        hb.set_counters(nav_out.sent(), f.rej.n, st.lost_total() + nav_out.dropped());
        let c = f.stage.navigator().counters();
        hb.set_imu_gaps(c.imu_gaps, c.imu_gap_ns as f64 * 1e-9);
        // Degraded while an input has fallen silent recently (a producer restarting, a
        // sensor dropping out), not for the rest of the run after one silence.
        let silences = st.silences_total();
        if silences != seen_silences {
            seen_silences = silences;
            last_silence = Some(std::time::Instant::now());
        }
        let degraded = f.stage.is_navigating()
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
    tracing::info!(
        "navfilter: stopped; input {:?}, rejected {}",
        input.stats(),
        f.rej.n
    );
    let internal = f.stage.navigator().counters().internal_errors;
    if internal > 0 {
        tracing::error!(
            "navfilter: {internal} internal errors (results the pipeline holds impossible: a \
             bug to report)"
        );
    }
    if let (Some(path), Some(v)) = (&a.stamps, &f.stamps) {
        write_stamps(path, v).map_err(Failure::runtime)?;
    }
    Ok(())
}

/// The stream table's rows with the sheet's rates.
fn uses(streams: &[(StreamKind, f64)]) -> Vec<StreamUse> {
    streams
        .iter()
        .map(|&(kind, rate_hz)| StreamUse { kind, rate_hz })
        .collect()
}

struct Filter {
    /// The navigator behind the hand-over cut (the same stage `Fusion` runs offline).
    stage: NavStage,
    /// Rejections of the current call (kept for its capacity).
    rejected: Vec<SampleError>,
    late_reported: bool,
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

/// Longest hand-over during which the navigation filter keeps beating from its helper thread
/// (wall time): ten times the replica window's re-navigation on a loaded 2-core machine.
const HAND_OVER_BEAT_LIMIT: Duration = Duration::from_secs(60);

/// Runs `work` (a hand-over: the beam navigator re-navigates the whole alignment window,
/// twice, with a smoother between; seconds for the replica's 300 s window on a loaded machine)
/// on a helper thread while this one keeps the heartbeats going, up to
/// [`HAND_OVER_BEAT_LIMIT`]: the supervisor took the busy filter for hung (3 s without a beat)
/// and killed it in the middle of its hand-over. A hand-over that takes longer than the limit
/// stops the beats again, so a real hang inside it is still caught.
fn beating<R: Send>(hb: &mut HeartbeatPublisher, work: impl FnOnce() -> R + Send) -> R {
    std::thread::scope(|scope| {
        let work = scope.spawn(work);
        let t0 = std::time::Instant::now();
        while !work.is_finished() {
            if t0.elapsed() < HAND_OVER_BEAT_LIMIT {
                // A beat that cannot go out now is the next one's to make.
                let _ = hb.tick();
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        work.join().unwrap_or_else(|p| std::panic::resume_unwind(p))
    })
}

/// How long the navigation filter reports DEGRADED after an input fell silent (wall time).
const DEGRADED_AFTER_SILENCE: Duration = Duration::from_secs(5);

/// Sensor time between two resume snapshots [ns].
const SNAPSHOT_INTERVAL_NS: u64 = 1_000_000_000;

/// `LDVNAV_EPOCH_NS` of this set: a resume file of another run of the set (a new epoch, its
/// sensor clock restarted) must not be resumed.
fn set_epoch() -> Option<u64> {
    std::env::var("LDVNAV_EPOCH_NS").ok()?.parse().ok()
}

impl Filter {
    /// One sample in processing order, through the stage (held, bookkeeping or navigation).
    fn feed(
        &mut self,
        s: Sample,
        nav: &mut Pub<Nav>,
        st: &mut Pub<FilterStatusTopic>,
        hb: &mut HeartbeatPublisher,
    ) -> Result<(), Failure> {
        self.out.clear();
        self.rejected.clear();
        let (stage, out, rejected) = (&mut self.stage, &mut self.out, &mut self.rejected);
        if stage.starts_with(&s) {
            // The hand-over: the beam navigator re-navigates the window first.
            beating(hb, || stage.push(&s, out, rejected));
        } else {
            stage.push(&s, out, rejected);
        }
        self.after_step(nav, st)?;
        if let Some(w) = &self.snapshots
            && s.t_ns() >= self.last_snapshot_ns + SNAPSHOT_INTERVAL_NS
            && let Some(snap) = self.stage.snapshot()
        {
            self.last_snapshot_ns = s.t_ns();
            w.offer(snap);
        }
        Ok(())
    }

    /// One alignment message: a COMPLETE one releases the held samples (and may start
    /// navigation at once, when samples past its trigger are already held).
    fn feed_align(
        &mut self,
        a: &ldvnav_samples::AlignmentSolution,
        nav: &mut Pub<Nav>,
        st: &mut Pub<FilterStatusTopic>,
        hb: &mut HeartbeatPublisher,
    ) -> Result<(), Failure> {
        self.out.clear();
        self.rejected.clear();
        let (stage, out, rejected) = (&mut self.stage, &mut self.out, &mut self.rejected);
        if stage.align_starts(a) {
            beating(hb, || stage.push_align(a, out, rejected));
        } else {
            stage.push_align(a, out, rejected);
        }
        self.after_step(nav, st)
    }

    /// Reports what the stage refused or said, and publishes its outputs.
    fn after_step(
        &mut self,
        nav: &mut Pub<Nav>,
        st: &mut Pub<FilterStatusTopic>,
    ) -> Result<(), Failure> {
        for e in &self.rejected {
            if matches!(e, SampleError::HandOver { .. }) {
                tracing::warn!("navfilter: {}", Chain(e));
            }
            self.rej.note(e);
        }
        if !self.late_reported
            && let Some(l) = self.stage.late_start()
        {
            // Started late (or restarted): the samples up to the trigger had gone.
            self.late_reported = true;
            tracing::warn!(
                "navfilter: hand-over at {} ns precedes the oldest held sample ({} ns): \
                 starting late (not byte-identical with an offline run)",
                l.trigger_t_ns,
                l.first_t_ns
            );
        }
        self.publish(nav, st)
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
        let budget = self.queue.budget(
            self.queue.nav.len().max(self.queue.status.len()),
            monotonic_ns,
        );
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
        self.queue.spend(n_nav.max(n_st));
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
        tracing::warn!(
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
