//! Heartbeats: liveness and the readiness signal. Every service publishes one at a fixed
//! wall-clock interval with its state; a supervisor waits for READY before starting the
//! services that depend on it, and restarts a service whose heartbeats stop.

use std::time::Duration;

use ldvnav_samples::{Heartbeat, service_state};

use crate::catalogue::HeartbeatTopic;
use crate::{Bus, BusError, Pub, monotonic_ns};

/// Default heartbeat interval.
pub const DEFAULT_INTERVAL: Duration = Duration::from_millis(100);

/// Publishes a service's heartbeats.
pub struct HeartbeatPublisher {
    publisher: Pub<HeartbeatTopic>,
    beat: Heartbeat,
    interval_ns: u64,
    last_ns: u64,
}

impl HeartbeatPublisher {
    /// A publisher for service `id` (STARTING until [`Self::set_state`]).
    pub fn new(bus: &Bus, id: &str, interval: Duration) -> Result<Self, BusError> {
        let mut beat = Heartbeat {
            pid: std::process::id(),
            state: service_state::STARTING,
            ..Default::default()
        };
        beat.set_service_id(id);
        Ok(Self {
            // Heartbeats are never worth blocking for.
            publisher: Pub::with_delivery(bus, crate::Delivery::Live)?,
            beat,
            interval_ns: interval.as_nanos() as u64,
            last_ns: 0,
        })
    }

    /// Changes the state and publishes at once (READY is the readiness signal).
    pub fn set_state(&mut self, state: u32) -> Result<(), BusError> {
        self.beat.state = state;
        self.publish_now()
    }

    /// The current state.
    pub fn state(&self) -> u32 {
        self.beat.state
    }

    /// Updates the counters carried by the next beat.
    pub fn set_counters(&mut self, samples_out: u64, rejected_in: u64, lost: u64) {
        self.beat.samples_out = samples_out;
        self.beat.rejected_in = rejected_in;
        self.beat.lost = lost;
    }

    /// Updates the IMU gaps the service met (count, total sensor time [s]) carried by the next
    /// beat.
    pub fn set_imu_gaps(&mut self, gaps: u64, gap_s: f64) {
        self.beat.imu_gaps = gaps;
        self.beat.imu_gap_s = gap_s;
    }

    /// Publishes if the interval has passed since the last beat.
    pub fn tick(&mut self) -> Result<(), BusError> {
        if monotonic_ns().saturating_sub(self.last_ns) >= self.interval_ns {
            self.publish_now()?;
        }
        Ok(())
    }

    /// Publishes now.
    pub fn publish_now(&mut self) -> Result<(), BusError> {
        self.last_ns = monotonic_ns();
        self.beat.wall_ns = self.last_ns;
        self.publisher.send(&self.beat)?;
        self.beat.seq += 1;
        Ok(())
    }

    /// Publishes STOPPING (a graceful exit).
    pub fn stopping(&mut self) {
        let _ = self.set_state(service_state::STOPPING);
    }
}
