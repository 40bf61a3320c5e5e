//! `viz`: the live view of a running set. A consumer like the recorder: it subscribes to every
//! stream the set publishes and serves them to Foxglove over the Foxglove WebSocket protocol
//! (the Foxglove SDK's server), so a user watches the drive while it happens.
//!
//! What a viewer gets (docs/foxglove-layout.json arranges it):
//!
//! | topic | schema | what |
//! |---|---|---|
//! | `/nav/location_fix` | `foxglove.LocationFix` (JSON) | the filter position on the Map panel |
//! | `/nav/pose` | `foxglove.PoseInFrame` (JSON) | the vehicle pose in the 3D panel, east-north-up at the alignment's position |
//! | `/nav/trajectory` | `foxglove.PosesInFrame` (JSON) | the path driven so far, in the same frame |
//! | `/nav/solution`, `/nav/filter_status`, `/ldv/doppler`, `/imu/increments`, `/align/solution`, `/health/heartbeat` | the recording's `ldvnav_msgs` (ros2msg, CDR) | plots and raw messages, exactly the fields of a recording |
//! | `/health/log` | `foxglove.Log` (JSON) | services joining, restarting, degrading, going silent; the filter's flags set and cleared |
//!
//! The messages are those of a recording (the same schemas, conversions and topics), so one
//! layout serves the live view and an MCAP file. Every log time is sensor time, like a
//! recording's.
//!
//! **Never slows the set.** The viz is a separate process; in a live set the producers never
//! block on a subscriber (a full buffer drops the sample for that subscriber alone), and this
//! loop only drains its buffers and decimates: the high-rate streams are forwarded at
//! `--rate-hz` of sensor time, and nothing is encoded for a channel no viewer subscribed to.
//! A slow viewer loses messages in the SDK's per-client queue (the oldest go first), never
//! upstream.

use std::collections::{BTreeMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use clap::Args;
use foxglove::websocket::{ChannelView, Client, ServerListener};
use foxglove::{
    ChannelBuilder, PartialMetadata, RawChannel, Schema, SinkId, WebSocketServer,
    WebSocketServerHandle,
};
use ldvnav_bus::catalogue::{Align, FilterStatusTopic, HeartbeatTopic, Imu, Ldv, Nav, Topic};
use ldvnav_bus::health::{DEFAULT_INTERVAL, HeartbeatPublisher};
use ldvnav_bus::{Sub, Waiter};
use ldvnav_record::{
    ChannelSpec, LocationFix, LogEvent, LogLevel, POSE_FRAME, Pose, PoseInFrame, RecordSample,
};
use ldvnav_samples::service_state;
use ldvnav_samples::{AlignmentSolution, Heartbeat, NavSolution, align_phase, nav_health};
use ldvnav_service::failure::{bus as bus_err, config, runtime};
use ldvnav_service::{BusArgs, Failure};
use serde::Serialize;

/// Arguments of the viz service.
#[derive(Args, Debug, Clone)]
pub struct VizArgs {
    #[command(flatten)]
    #[allow(missing_docs)]
    pub bus: BusArgs,
    /// Address the WebSocket server listens on. Loopback by default: the server has no
    /// authentication, so another address (e.g. 0.0.0.0) shows the drive to the whole network.
    #[arg(long, default_value = "127.0.0.1")]
    pub address: String,
    /// TCP port of the WebSocket server (Foxglove's default).
    #[arg(long, default_value_t = 8765)]
    pub port: u16,
    /// Highest rate at which each high-rate stream (solution, pose, fix, IMU, LDV, filter
    /// status, alignment track) is forwarded [Hz of sensor time]; a plot needs no more, and
    /// the viewer's and this process's CPU stay small.
    #[arg(long, default_value_t = 20.0)]
    pub rate_hz: f64,
    /// Most poses kept in /nav/trajectory: when full, every other one is dropped and the
    /// spacing between kept poses doubles (an endless drive keeps its whole shape).
    #[arg(long, default_value_t = 2000)]
    pub trajectory_poses: usize,
    /// Messages queued per viewer before the oldest are dropped (a slow viewer loses them;
    /// the set never waits).
    #[arg(long, default_value_t = 4096)]
    pub backlog_messages: usize,
}

/// Topic of the trajectory.
pub const TRAJECTORY_TOPIC: &str = "/nav/trajectory";
/// Foxglove's schema name of a list of poses (the 3D panel draws it as a line or arrows).
pub const POSES_SCHEMA: &str = "foxglove.PosesInFrame";
/// Spacing of the trajectory's poses before any thinning [m].
const TRAJECTORY_SPACING_M: f64 = 1.0;
/// The trajectory is sent this often [ns of sensor time]: it grows slowly, and each message
/// carries all of it.
const TRAJECTORY_PERIOD_NS: u64 = 1_000_000_000;
/// A service whose heartbeat has not come for this long is reported silent [wall time]: the
/// set's default liveness lease (config/vehicle.toml).
const SILENT_AFTER: Duration = Duration::from_secs(3);
/// Samples taken from one stream before the loop beats again (as the recorder does).
const DRAIN_BATCH: usize = 2048;

/// A Foxglove channel from a recording channel's description.
fn channel_of(spec: &ChannelSpec) -> Result<Arc<RawChannel>, Failure> {
    ChannelBuilder::new(spec.topic)
        .message_encoding(spec.message_encoding)
        .schema(Schema::new(
            spec.schema_name,
            spec.schema_encoding,
            spec.schema_text.clone().into_bytes(),
        ))
        .build_raw()
        .map_err(|e| runtime(anyhow::anyhow!("channel {}: {e}", spec.topic)))
}

/// The `foxglove.PosesInFrame` channel, its pose schema taken from the PoseInFrame channel's.
fn trajectory_spec() -> ChannelSpec {
    let pose_schema: serde_json::Value =
        serde_json::from_str(&ldvnav_record::pose_spec().schema_text).unwrap_or_default();
    let props = &pose_schema["properties"];
    let schema = serde_json::json!({
        "title": POSES_SCHEMA,
        "description": "The path driven so far, from the ldvnav navigation filter",
        "type": "object",
        "properties": {
            "timestamp": props["timestamp"],
            "frame_id": { "type": "string" },
            "poses": { "type": "array", "items": props["pose"] }
        }
    });
    ChannelSpec {
        topic: TRAJECTORY_TOPIC,
        schema_name: POSES_SCHEMA,
        schema_encoding: ldvnav_record::JSON_SCHEMA_ENCODING,
        schema_text: schema.to_string(),
        message_encoding: ldvnav_record::JSON_MESSAGE_ENCODING,
        type_name: POSES_SCHEMA,
    }
}

/// `foxglove.PosesInFrame`.
#[derive(Serialize)]
struct PosesInFrame<'a> {
    timestamp: ldvnav_record::FoxgloveTime,
    frame_id: &'a str,
    poses: &'a [Pose],
}

/// Lets one sample through per period of sensor time (on a grid, so the forwarded stamps do
/// not drift with the input's phase); starts over when time goes back (the alignment's
/// back-filled window, a new drive).
struct Decimator {
    period_ns: u64,
    next_ns: u64,
    last_ns: u64,
}

impl Decimator {
    fn new(period_ns: u64) -> Self {
        Self {
            period_ns: period_ns.max(1),
            next_ns: 0,
            last_ns: 0,
        }
    }

    fn take(&mut self, t_ns: u64) -> bool {
        if t_ns < self.last_ns {
            self.next_ns = 0;
        }
        self.last_ns = t_ns;
        if t_ns < self.next_ns {
            return false;
        }
        self.next_ns = (t_ns / self.period_ns + 1) * self.period_ns;
        true
    }
}

/// One forwarded recording stream: its channel and decimation.
struct Forward<T: Topic> {
    sub: Sub<T>,
    channel: Arc<RawChannel>,
    every: Option<Decimator>,
    buf: Vec<u8>,
}

impl<T: Topic> Forward<T>
where
    T::Payload: RecordSample,
{
    /// Subscribes (and wakes `waiter` on this stream's data).
    fn new(
        bus: &ldvnav_bus::Bus,
        period_ns: Option<u64>,
        waiter: &mut Waiter,
    ) -> Result<Self, Failure> {
        let sub = Sub::<T>::new(bus).map_err(bus_err)?;
        waiter.add(&sub);
        Ok(Self {
            sub,
            channel: channel_of(&<T::Payload as RecordSample>::STREAM.spec())?,
            every: period_ns.map(Decimator::new),
            buf: Vec::new(),
        })
    }

    /// Takes what is waiting (at most [`DRAIN_BATCH`]), forwards the decimated samples to
    /// subscribed viewers and hands each sample to `each` (with whether it passed the
    /// decimation); how many were taken.
    fn drain(
        &mut self,
        clock: &mut SensorClock,
        mut each: impl FnMut(&T::Payload, bool),
    ) -> Result<usize, Failure> {
        let mut n = 0;
        while n < DRAIN_BATCH
            && let Some(r) = self.sub.try_recv().map_err(runtime)?
        {
            n += 1;
            let t = r.value.log_time_ns();
            if let Some(t) = t {
                clock.saw(t);
            }
            let pass = match (&mut self.every, t) {
                (Some(d), Some(t)) => d.take(t),
                _ => true,
            };
            if pass && self.channel.has_sinks() {
                self.buf.clear();
                r.value.encode(&mut self.buf);
                self.channel.log_with_meta(&self.buf, clock.meta(t));
            }
            each(&r.value, pass);
        }
        self.sub.take_events();
        Ok(n)
    }
}

/// The latest sensor time seen: the log time of what has none of its own (heartbeats, log
/// lines), as a recording logs them.
#[derive(Default)]
struct SensorClock {
    now_ns: u64,
}

impl SensorClock {
    fn saw(&mut self, t_ns: u64) {
        self.now_ns = self.now_ns.max(t_ns);
    }
    fn meta(&self, t_ns: Option<u64>) -> PartialMetadata {
        at(t_ns.unwrap_or(self.now_ns))
    }
}

/// A message's log time [ns of sensor time].
fn at(t_ns: u64) -> PartialMetadata {
    PartialMetadata {
        log_time: Some(t_ns),
    }
}

/// The path driven, thinned to a bounded number of poses.
struct Trajectory {
    poses: Vec<Pose>,
    spacing_m: f64,
    max: usize,
}

impl Trajectory {
    fn push(&mut self, p: Pose) {
        let far = self.poses.last().is_none_or(|q| {
            let (dx, dy, dz) = (
                p.position.x - q.position.x,
                p.position.y - q.position.y,
                p.position.z - q.position.z,
            );
            (dx * dx + dy * dy + dz * dz).sqrt() >= self.spacing_m
        });
        if !far {
            return;
        }
        self.poses.push(p);
        if self.poses.len() > self.max.max(2) {
            let mut i = 0;
            self.poses.retain(|_| {
                i += 1;
                i % 2 == 1
            });
            self.spacing_m *= 2.0;
        }
    }
}

/// What the health log remembers of one service.
struct Seen {
    pid: u32,
    state: u32,
    lost: u64,
    heard: Instant,
    silent: bool,
}

fn state_name(s: u32) -> &'static str {
    match s {
        service_state::STARTING => "starting",
        service_state::READY => "ready",
        service_state::DEGRADED => "degraded",
        service_state::STOPPING => "stopping",
        _ => "unknown state",
    }
}

/// Health events from heartbeats, the solution's flags and the alignment's phase. The last
/// [`LOG_KEPT`] lines are kept and sent to each viewer that subscribes, so a viewer that
/// connects mid-drive sees how the set got where it is.
struct Health {
    channel: Arc<RawChannel>,
    services: BTreeMap<String, Seen>,
    nav_flags: Option<u32>,
    kept: VecDeque<(u64, Vec<u8>)>,
    /// Viewers that subscribed to the log since the last replay.
    joined: Arc<Mutex<Vec<SinkId>>>,
}

/// Health log lines kept for viewers that connect later.
const LOG_KEPT: usize = 500;

/// Tells the loop which viewers subscribed to the health log.
struct OnSubscribe {
    topic: &'static str,
    joined: Arc<Mutex<Vec<SinkId>>>,
}

impl ServerListener for OnSubscribe {
    fn on_subscribe(&self, client: Client, channel: ChannelView) {
        if channel.topic() == self.topic
            && let Some(sink) = client.sink_id()
            && let Ok(mut j) = self.joined.lock()
        {
            j.push(sink);
        }
    }
}

/// How the health log names a flag of the solution's health word as it is set and cleared
/// (LDV aiding is reported apart, when it is lost and when it returns).
fn flag_text(bit: u32) -> Option<&'static str> {
    Some(match bit {
        nav_health::COASTING => "COASTING (no aiding for 1 s: the SINS coasts)",
        nav_health::FWD_BEAM_EXCLUDED => "FWD_BEAM_EXCLUDED (forward beam faulty)",
        nav_health::BWD_BEAM_EXCLUDED => "BWD_BEAM_EXCLUDED (backward beam faulty)",
        nav_health::COVARIANCE_REPAIRED => "COVARIANCE_REPAIRED",
        nav_health::INPUT_REJECTED => "INPUT_REJECTED (bad samples refused)",
        nav_health::RESUMED => "RESUMED (restarted from its snapshot)",
        nav_health::LDV_RATE_LOW => "LDV_RATE_LOW (LDV samples arrive too slowly)",
        _ => return None,
    })
}

impl Health {
    fn log(&mut self, t_ns: u64, level: LogLevel, name: &str, msg: String) {
        let Ok(bytes) = serde_json::to_vec(&LogEvent::new(t_ns, level, name, msg)) else {
            return;
        };
        self.channel.log_with_meta(&bytes, at(t_ns));
        if self.kept.len() == LOG_KEPT {
            self.kept.pop_front();
        }
        self.kept.push_back((t_ns, bytes));
    }

    /// Sends the kept lines to the viewers that subscribed since the last call.
    fn replay(&mut self) {
        let joined = match self.joined.lock() {
            Ok(mut j) if !j.is_empty() => std::mem::take(&mut *j),
            _ => return,
        };
        for sink in joined {
            for (t, bytes) in &self.kept {
                self.channel
                    .log_with_meta_to_sink(bytes, at(*t), Some(sink));
            }
        }
    }

    fn beat(&mut self, b: &Heartbeat, t_ns: u64) {
        let id = b.service_id();
        let now = Instant::now();
        let Some(s) = self.services.get_mut(&id) else {
            self.log(
                t_ns,
                LogLevel::Info,
                &id,
                format!("{id} up (pid {}, {})", b.pid, state_name(b.state)),
            );
            self.services.insert(
                id,
                Seen {
                    pid: b.pid,
                    state: b.state,
                    lost: b.lost,
                    heard: now,
                    silent: false,
                },
            );
            return;
        };
        let mut lines = Vec::new();
        if s.silent {
            lines.push((LogLevel::Info, format!("{id} heard again")));
        }
        if s.pid != b.pid {
            lines.push((
                LogLevel::Warning,
                format!("{id} restarted: pid {} → {}", s.pid, b.pid),
            ));
            s.lost = 0;
        }
        if s.state != b.state {
            let level = match b.state {
                service_state::DEGRADED => LogLevel::Warning,
                _ => LogLevel::Info,
            };
            lines.push((level, format!("{id} {}", state_name(b.state))));
        }
        if b.lost > s.lost {
            lines.push((
                LogLevel::Warning,
                format!("{id} lost {} samples ({} in all)", b.lost - s.lost, b.lost),
            ));
        }
        *s = Seen {
            pid: b.pid,
            state: b.state,
            lost: b.lost,
            heard: now,
            silent: false,
        };
        for (level, m) in lines {
            self.log(t_ns, level, &id, m);
        }
    }

    fn check_silent(&mut self, t_ns: u64) {
        let mut lines = Vec::new();
        for (id, s) in &mut self.services {
            if !s.silent && s.state != service_state::STOPPING && s.heard.elapsed() > SILENT_AFTER {
                s.silent = true;
                lines.push((
                    id.clone(),
                    format!("{id}: no heartbeat for {} s", SILENT_AFTER.as_secs()),
                ));
            }
            if s.state == service_state::STOPPING && s.heard.elapsed() > SILENT_AFTER {
                s.silent = true;
            }
        }
        for (id, m) in lines {
            self.log(t_ns, LogLevel::Error, &id, m);
        }
    }

    fn nav(&mut self, n: &NavSolution) {
        let old = self.nav_flags.replace(n.health);
        let old = old.unwrap_or(n.health & !nav_health::LDV_AIDING);
        let changed = old ^ n.health;
        if changed == 0 {
            return;
        }
        if changed & nav_health::LDV_AIDING != 0 {
            let (level, m) = if n.health & nav_health::LDV_AIDING != 0 {
                (LogLevel::Info, "LDV aiding")
            } else {
                (LogLevel::Warning, "LDV aiding lost")
            };
            self.log(n.t_ns, level, "navfilter", m.to_string());
        }
        for bit in (0..32).map(|k| 1u32 << k) {
            let Some(name) = flag_text(bit) else {
                continue;
            };
            if changed & bit != 0 {
                let (level, m) = if n.health & bit != 0 {
                    (LogLevel::Warning, format!("{name} set"))
                } else {
                    (LogLevel::Info, format!("{name} cleared"))
                };
                self.log(n.t_ns, level, "navfilter", m);
            }
        }
    }

    fn align(&mut self, a: &AlignmentSolution) {
        match a.phase {
            align_phase::COMPLETE => self.log(
                a.t_ns,
                LogLevel::Info,
                "align",
                format!(
                    "alignment complete: heading {:.2}° (σ {:.3}°), navigating",
                    a.heading_rad.to_degrees(),
                    a.att_std_rad[2].to_degrees()
                ),
            ),
            align_phase::FAILED => self.log(
                a.t_ns,
                LogLevel::Error,
                "align",
                "alignment failed (see the align service's log)".into(),
            ),
            _ => {}
        }
    }
}

/// `viz`.
pub fn run_viz(a: VizArgs) -> Result<(), Failure> {
    if !(a.rate_hz.is_finite() && a.rate_hz > 0.0 && a.rate_hz <= 10_000.0) {
        return Err(config(anyhow::anyhow!(
            "--rate-hz {}: a rate in (0, 10000] Hz",
            a.rate_hz
        )));
    }
    if a.trajectory_poses < 2 {
        return Err(config(anyhow::anyhow!(
            "--trajectory-poses {}: at least 2",
            a.trajectory_poses
        )));
    }
    let (bus, id) = a.bus.open("viz")?;
    let period = (1e9 / a.rate_hz).max(1.0) as u64;
    let period_ns = Some(period);
    // Subscribers first: the sensor streams' history then covers the server's start-up.
    let mut waiter = Waiter::new();
    let mut nav = Forward::<Nav>::new(&bus, period_ns, &mut waiter)?;
    let mut status = Forward::<FilterStatusTopic>::new(&bus, period_ns, &mut waiter)?;
    let mut ldv = Forward::<Ldv>::new(&bus, period_ns, &mut waiter)?;
    let mut imu = Forward::<Imu>::new(&bus, period_ns, &mut waiter)?;
    let mut align = Forward::<Align>::new(&bus, period_ns, &mut waiter)?;
    let mut beats = Forward::<HeartbeatTopic>::new(&bus, None, &mut waiter)?;
    let fix_ch = channel_of(&ldvnav_record::location_fix_spec())?;
    let pose_ch = channel_of(&ldvnav_record::pose_spec())?;
    let traj_ch = channel_of(&trajectory_spec())?;
    let joined = Arc::new(Mutex::new(Vec::new()));
    let mut health = Health {
        channel: channel_of(&ldvnav_record::log_spec())?,
        services: BTreeMap::new(),
        nav_flags: None,
        kept: VecDeque::new(),
        joined: joined.clone(),
    };
    let mut hb = HeartbeatPublisher::new(&bus, &id, DEFAULT_INTERVAL).map_err(bus_err)?;
    let mut server = Server {
        handle: None,
        retry_at: Instant::now(),
        reported: None,
    };
    let listener = Arc::new(OnSubscribe {
        topic: ldvnav_record::topics::LOG,
        joined,
    });
    server.try_start(&a, &bus.domain().name, &id, &listener);
    hb.set_state(server.state()).map_err(bus_err)?;

    let mut clock = SensorClock::default();
    let mut fix_every = Decimator::new(period);
    let mut traj_every = Decimator::new(TRAJECTORY_PERIOD_NS);
    let mut origin: Option<[f64; 3]> = None;
    let mut traj = Trajectory {
        poses: Vec::new(),
        spacing_m: TRAJECTORY_SPACING_M,
        max: a.trajectory_poses,
    };
    let mut forwarded = 0u64;
    let mut last_silence_check = Instant::now();
    while !bus.stop_requested() {
        let mut n = 0;
        // The alignment's hand-over position is the drive's origin of the east-north-up
        // frame: a viz (re)started mid-drive gets it from the topic's history, so the 3-D
        // view does not move with the viewer's start. A new hand-over (a new alignment)
        // starts a new frame and path.
        let mut new_origin = None;
        n += align.drain(&mut clock, |s, _| {
            health.align(s);
            if s.phase == align_phase::COMPLETE {
                new_origin = Some([s.lat_rad, s.lon_rad, s.height_m]);
            }
        })?;
        if let Some(o) = new_origin.filter(|o| o.iter().all(|v| v.is_finite()))
            && origin != Some(o)
        {
            origin = Some(o);
            traj.poses.clear();
            traj.spacing_m = TRAJECTORY_SPACING_M;
        }
        n += nav.drain(&mut clock, |s, _| {
            health.nav(s);
            if !fix_every.take(s.t_ns) {
                return;
            }
            if fix_ch.has_sinks()
                && let Some(fix) = LocationFix::from_nav(s)
                && let Ok(b) = serde_json::to_vec(&fix)
            {
                fix_ch.log_with_meta(&b, at(s.t_ns));
                forwarded += 1;
            }
            let o = *origin.get_or_insert([s.lat_rad, s.lon_rad, s.height_m]);
            if let Some(p) = PoseInFrame::from_nav(s, o) {
                if pose_ch.has_sinks()
                    && let Ok(b) = serde_json::to_vec(&p)
                {
                    pose_ch.log_with_meta(&b, at(s.t_ns));
                    forwarded += 1;
                }
                traj.push(p.pose);
                if traj_every.take(s.t_ns)
                    && traj_ch.has_sinks()
                    && let Ok(b) = serde_json::to_vec(&PosesInFrame {
                        timestamp: p.timestamp,
                        frame_id: POSE_FRAME,
                        poses: &traj.poses,
                    })
                {
                    traj_ch.log_with_meta(&b, at(s.t_ns));
                    forwarded += 1;
                }
            }
        })?;
        n += status.drain(&mut clock, |_, _| {})?;
        n += ldv.drain(&mut clock, |_, _| {})?;
        n += imu.drain(&mut clock, |_, _| {})?;
        let t_now = clock.now_ns;
        n += beats.drain(&mut clock, |b, _| health.beat(b, t_now))?;
        health.replay();
        if last_silence_check.elapsed() > Duration::from_millis(500) {
            last_silence_check = Instant::now();
            health.check_silent(clock.now_ns);
        }
        if server.handle.is_none() && Instant::now() >= server.retry_at {
            server.try_start(&a, &bus.domain().name, &id, &listener);
            hb.set_state(server.state()).map_err(bus_err)?;
        }
        hb.set_counters(forwarded, 0, 0);
        hb.tick().map_err(runtime)?;
        if n == 0 {
            waiter.wait(Duration::from_millis(50));
        }
    }
    hb.stopping();
    if let Some(s) = server.handle.take() {
        let clients = s.client_count();
        s.stop().wait_blocking();
        eprintln!("viz: stopped ({clients} viewer(s) connected at the end)");
    }
    Ok(())
}

/// How often a server that could not listen tries again [wall time].
const RETRY_LISTEN: Duration = Duration::from_secs(5);

/// The WebSocket server, started when its address can be had. The live view is not what the
/// set is for: a port already taken (another viz, a Foxglove bridge) leaves the service
/// running DEGRADED and trying again, rather than failing the set's start.
struct Server {
    handle: Option<WebSocketServerHandle>,
    retry_at: Instant,
    /// The last failure printed (each different one once).
    reported: Option<String>,
}

impl Server {
    fn try_start(&mut self, a: &VizArgs, domain: &str, id: &str, l: &Arc<OnSubscribe>) {
        let started = WebSocketServer::new()
            .name(format!("ldvnav {domain} ({id})"))
            .listener(l.clone())
            .bind(a.address.clone(), a.port)
            .message_backlog_size(a.backlog_messages.max(1))
            .start_blocking();
        match started {
            Ok(h) => {
                eprintln!(
                    "viz: serving domain {domain:?} on ws://{}:{} (Foxglove: Open connection → \
                     Foxglove WebSocket → this URL; layout docs/foxglove-layout.json)",
                    a.address,
                    h.port()
                );
                self.handle = Some(h);
                self.reported = None;
            }
            Err(e) => {
                let why = format!(
                    "viz: cannot listen on {}:{}: {e} (another viz or Foxglove bridge on that \
                     port? choose one with --port); trying again every {} s",
                    a.address,
                    a.port,
                    RETRY_LISTEN.as_secs()
                );
                if self.reported.as_ref() != Some(&why) {
                    eprintln!("{why}");
                    self.reported = Some(why);
                }
                self.retry_at = Instant::now() + RETRY_LISTEN;
            }
        }
    }

    fn state(&self) -> u32 {
        if self.handle.is_some() {
            service_state::READY
        } else {
            service_state::DEGRADED
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One sample per period on the period grid, whatever the input's phase; time going back
    /// starts over.
    #[test]
    fn decimator_keeps_one_per_period_on_the_grid() {
        let mut d = Decimator::new(50);
        let kept: Vec<u64> = (0..40).map(|i| 3 + i * 5).filter(|&t| d.take(t)).collect();
        assert_eq!(kept, vec![3, 53, 103, 153]);
        assert!(d.take(10), "time went back: the first sample passes");
        assert!(!d.take(20));
    }

    /// The trajectory never exceeds its bound and keeps the first pose and the spacing grows.
    #[test]
    fn trajectory_thins_to_its_bound() {
        let mut t = Trajectory {
            poses: Vec::new(),
            spacing_m: 1.0,
            max: 100,
        };
        for i in 0..10_000 {
            let mut p = Pose {
                position: ldvnav_record::Vector3 {
                    x: i as f64 * 0.5,
                    y: 0.0,
                    z: 0.0,
                },
                orientation: ldvnav_record::Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                },
            };
            p.position.y = 0.0;
            t.push(p);
            assert!(t.poses.len() <= 100);
        }
        assert_eq!(t.poses[0].position.x, 0.0);
        // 5 km of path in at most 100 poses: spaced at least 50 m.
        assert!(t.spacing_m >= 50.0, "{}", t.spacing_m);
        assert!(t.poses.last().unwrap().position.x > 4900.0 - 2.0 * t.spacing_m);
    }

    /// The trajectory's schema is the pose schema's, so the 3D panel reads both alike.
    #[test]
    fn trajectory_schema_reuses_the_pose_schema() {
        let s: serde_json::Value = serde_json::from_str(&trajectory_spec().schema_text).unwrap();
        assert_eq!(s["title"], POSES_SCHEMA);
        assert_eq!(
            s["properties"]["poses"]["items"]["title"], "foxglove.Pose",
            "{s}"
        );
    }
}
