//! Every service of the ldvnav set, with its payload type and QoS. Processes open services only
//! through [`Topic`] implementations here, so every `open_or_create` asks for the same QoS.
//!
//! Names mirror the MCAP topics of `ldvnav-record` (`ldvnav/imu/increments` ↔
//! `/imu/increments`), so a recorder maps one to the other without a table of its own. The
//! sensor streams' names come from the stream table (`ldvnav_samples::STREAMS`), which the
//! consumers' merge reads too.

use ldvnav_samples::{
    AlignmentSolution, BenchPayload, FilterStatus, GpsFix, Heartbeat, ImuIncrement, LdvDoppler,
    NavSolution, StreamKind, TruthState,
};

/// QoS of one publish/subscribe service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Samples the publisher keeps for late subscribers (0: none).
    pub history: usize,
    /// Each subscriber's buffer [samples].
    pub buffer: usize,
    /// Publishers at once: the producer, its replacement during a `swap` (both briefly alive),
    /// a fault producer, and slots for dead ones until cleanup.
    pub max_publishers: usize,
    /// Subscribers at once (consumers, recorders, monitors).
    pub max_subscribers: usize,
    /// Samples per published slice of a batching publisher in a lossless set
    /// ([`crate::Pub::batching`]; 1: never batched). Every service carries slices (live sets
    /// publish slices of one), so a batching and a per-sample publisher share one service. A
    /// lossless subscriber's buffer is `buffer / lossless_batch` slices: the same number of
    /// samples in flight as per-sample delivery has (the navigation filter's hold before its
    /// hand-over is sized for that lag).
    pub lossless_batch: usize,
}

/// A service: name, payload type, QoS.
pub trait Topic {
    /// The payload.
    type Payload: std::fmt::Debug + Copy + Default + iceoryx2::prelude::ZeroCopySend + 'static;
    /// iceoryx2 service name (also the event service's name).
    const NAME: &'static str;
    /// QoS.
    const QOS: Qos;
}

/// Sensor streams: 8192 samples = 41 s of IMU at 200 Hz or 8 s at 1 kHz. A live consumer that
/// falls behind (a scheduling hiccup, a recorder's disk flush, a loaded machine) catches up
/// instead of losing samples — a lost IMU increment is lost Δv and Δθ, a real navigation
/// error — and the producer is still never blocked. 2048 (10 s at 200 Hz) was too shallow for
/// a set replayed faster than real time: at 20× it is half a second of wall time, and a CI
/// run at load 6 stalled the navigation filter longer than that (959 IMU increments lost,
/// 25 m instead of 2.7 m). The cost is shared memory only: 8192 × 8 subscribers × 80 B =
/// 5 MiB per IMU publisher. Half of it is history: a consumer that (re)starts while its
/// producer runs gets the last 4096 samples (20 s at 200 Hz), so a restarted navigation filter
/// resumes from its snapshot with no hole in its input even when its process takes seconds of
/// sensor time to start (at a test's 20× on a loaded machine, 5 s of history is a quarter of a
/// second of wall time: a slower start left a hole the filter had to bridge), and a restarted
/// recorder fills its downtime — and the other half takes the live samples that arrive while
/// it is still opening its other inputs (a history as deep as the buffer left no room: they
/// were dropped).
const SENSOR: Qos = Qos {
    history: 4096,
    buffer: 8192,
    max_publishers: 4,
    max_subscribers: 8,
    lossless_batch: REPLAY_BATCH,
};

/// Samples per slice of a lossless replay (see [`Qos::lossless_batch`]): a loan, a send and a
/// receive each cost about a microsecond whatever the slice's length, which per sample was
/// most of a replay's transport; 64 IMU increments are 5 KiB, 0.3 s of sensor time at 200 Hz.
pub const REPLAY_BATCH: usize = 64;

macro_rules! topic {
    ($(#[$m:meta])* $name:ident, $payload:ty, $svc:expr, $qos:expr) => {
        $(#[$m])*
        #[derive(Debug, Clone, Copy)]
        pub struct $name;
        impl Topic for $name {
            type Payload = $payload;
            const NAME: &'static str = $svc;
            const QOS: Qos = $qos;
        }
    };
}

topic!(
    /// Raw IMU increments.
    Imu, ImuIncrement, StreamKind::Imu.info().service, SENSOR);
topic!(
    /// Raw LDV Doppler frequencies.
    Ldv, LdvDoppler, StreamKind::Ldv.info().service, SENSOR);
topic!(
    /// GNSS fixes: the aiding of modes `gnss-ins` and `ldv-gnss`, the reference of evaluation
    /// and calibration drives. 64 fixes are a minute at 1 Hz, the same seconds of history as
    /// the other sensor streams hold and more.
    Gps, GpsFix, StreamKind::Gps.info().service,
    Qos { history: 64, buffer: 64, lossless_batch: 8, ..SENSOR });
topic!(
    /// Simulator truth (only the simulator publishes it).
    Truth, TruthState, "ldvnav/truth/state", SENSOR);
topic!(
    /// Alignment solutions: when a window completes, its track (10 Hz: 3000 samples for a
    /// 300 s window) then the hand-over; the buffer holds the whole burst, and the one-sample
    /// history lets a navigation filter that starts late still get the hand-over.
    Align, AlignmentSolution, "ldvnav/align/solution",
    Qos { history: 1, buffer: 4096, max_publishers: 2, max_subscribers: 8,
        lossless_batch: REPLAY_BATCH });
topic!(
    /// Navigation solution at the IMU rate; history 1 so a restarted filter or a late
    /// monitor sees the last solution at once.
    Nav, NavSolution, "ldvnav/nav/solution",
    Qos { history: 1, buffer: 4096, max_publishers: 2, max_subscribers: 8,
        lossless_batch: REPLAY_BATCH });
topic!(
    /// Filter diagnostics at the LDV rate.
    FilterStatusTopic, FilterStatus, "ldvnav/nav/filter_status",
    Qos { history: 0, buffer: 2048, max_publishers: 2, max_subscribers: 8,
        lossless_batch: REPLAY_BATCH });
topic!(
    /// Heartbeats of every service (readiness and liveness).
    /// Never batched: a beat held back would read as a hung service.
    HeartbeatTopic, Heartbeat, "ldvnav/health/heartbeat",
    Qos { history: 0, buffer: 256, max_publishers: 24, max_subscribers: 8, lossless_batch: 1 });

topic!(
    /// The transport benchmark's one hop (`ldvnav bench`), never used by the set.
    BenchHop, BenchPayload, "ldvnav/bench/hop", SENSOR);

/// The supervisor's control service (request-response; `ldvnav ctl` is its client). Not a
/// [`Topic`]: iceoryx2 request-response has its own QoS, listed here so server and clients
/// open it alike.
pub mod control {
    /// iceoryx2 service name.
    pub const NAME: &str = "ldvnav/supervisor/control";
    /// Request payload.
    pub type Request = ldvnav_samples::CtlRequest;
    /// Response payload.
    pub type Response = ldvnav_samples::CtlResponse;
    /// One supervisor per domain: a second one fails to create its server instead of
    /// answering half the requests.
    pub const MAX_SERVERS: usize = 1;
    /// `ldvnav ctl` invocations at once.
    pub const MAX_CLIENTS: usize = 8;
    /// Responses buffered per request: one STATUS row per service, so also the largest set.
    pub const MAX_RESPONSES: usize = 32;
    /// Requests a client may have in flight.
    pub const MAX_ACTIVE_REQUESTS: usize = 4;
}

#[cfg(test)]
mod tests {
    use super::*;

    /// History must fit in the buffer, or a late subscriber's history request fails to open.
    #[test]
    fn qos_is_consistent() {
        fn check<T: Topic>() {
            assert!(T::QOS.history <= T::QOS.buffer, "{}", T::NAME);
            assert!(T::QOS.max_publishers >= 2, "{}: swap needs two", T::NAME);
            // A lossless subscriber's buffer is a whole number of slices, at least one.
            let b = T::QOS.lossless_batch;
            assert!(b >= 1 && T::QOS.buffer % b == 0, "{}", T::NAME);
        }
        check::<Imu>();
        check::<Ldv>();
        check::<Gps>();
        check::<Truth>();
        check::<Align>();
        check::<Nav>();
        check::<FilterStatusTopic>();
        check::<HeartbeatTopic>();
    }
}
