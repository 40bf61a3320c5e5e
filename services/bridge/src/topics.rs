//! The streams a bridge can carry, by their topic: the iceoryx2 service name without its
//! `ldvnav/` prefix (`imu/increments`), which is also the recordings' MCAP topic without its
//! leading `/` and the last part of the Zenoh key `ldvnav/<vehicle>/<topic>`.

use ldvnav_bus::catalogue::{Align, FilterStatusTopic, Gps, HeartbeatTopic, Imu, Ldv, Nav, Topic};
use ldvnav_bus::{Bus, BusError, Held, Pub, Sub, Waiter};
use ldvnav_record::{PublisherId, Recorder, WriteError};

use crate::wire::{self, Attachment, Plain, WireError};

/// Every topic a bridge carries, in the order `--help` lists them.
pub const TOPICS: [&str; 7] = [
    "imu/increments",
    "ldv/doppler",
    "gps/fix",
    "align/solution",
    "nav/solution",
    "nav/filter_status",
    "health/heartbeat",
];

/// The topic of a catalogue service.
fn topic_of<T: Topic>() -> &'static str {
    T::NAME.strip_prefix("ldvnav/").unwrap_or(T::NAME)
}

/// Calls `$body` with `$T` bound to the catalogue topic named `$name`, or evaluates `$none`.
macro_rules! with_topic {
    ($name:expr, $T:ident => $body:expr, _ => $none:expr) => {{
        let n: &str = $name;
        if n == topic_of::<Imu>() {
            type $T = Imu;
            $body
        } else if n == topic_of::<Ldv>() {
            type $T = Ldv;
            $body
        } else if n == topic_of::<Gps>() {
            type $T = Gps;
            $body
        } else if n == topic_of::<Align>() {
            type $T = Align;
            $body
        } else if n == topic_of::<Nav>() {
            type $T = Nav;
            $body
        } else if n == topic_of::<FilterStatusTopic>() {
            type $T = FilterStatusTopic;
            $body
        } else if n == topic_of::<HeartbeatTopic>() {
            type $T = HeartbeatTopic;
            $body
        } else {
            $none
        }
    }};
}

/// The versioned payload type of a topic.
pub fn type_name(topic: &str) -> Option<&'static str> {
    with_topic!(topic, T => Some(<<T as Topic>::Payload as Plain>::TYPE_NAME), _ => None)
}

/// A sample taken from iceoryx2 for Zenoh.
pub struct Outgoing<'a> {
    /// The payload's bytes.
    pub bytes: &'a [u8],
    /// Its sequence number.
    pub seq: u64,
    /// Its producer's iceoryx2 publisher id.
    pub origin: u128,
}

/// The iceoryx2 side of an outgoing topic: a subscriber.
pub trait OutPort {
    /// Adds the subscriber's wake-up to `w`.
    fn add_to(&self, w: &mut Waiter);
    /// Hands up to `max` waiting samples to `f`; returns how many.
    fn drain(&mut self, max: usize, f: &mut dyn FnMut(Outgoing<'_>)) -> Result<usize, BusError>;
    /// Producers of the topic in the domain now.
    fn producers(&self) -> usize;
    /// True while a sample waits.
    fn has_samples(&self) -> bool;
}

struct SubPort<T: Topic>(Sub<T>);

impl<T: Topic> OutPort for SubPort<T>
where
    T::Payload: Plain + SeqOf,
{
    fn add_to(&self, w: &mut Waiter) {
        w.add(&self.0);
    }

    fn drain(&mut self, max: usize, f: &mut dyn FnMut(Outgoing<'_>)) -> Result<usize, BusError> {
        // The wake-ups are taken even when nothing may be taken (a lossless link without
        // credit): left pending, they would keep the loop's wait from ever sleeping.
        let _ = self.0.take_events();
        let mut n = 0;
        while n < max {
            // The producers' wake-ups are taken every 32 samples: a batch whose sends wait on a
            // full link (Zenoh's drop policy waits up to 1 ms per sample) takes a while, and the
            // wake-ups that came meanwhile are for samples this batch still takes.
            if n > 0 && n % 32 == 0 {
                let _ = self.0.take_events();
            }
            let Some(r) = self.0.try_recv()? else { break };
            f(Outgoing {
                bytes: wire::to_bytes(&r.value),
                seq: r.value.seq_of(),
                origin: r.origin,
            });
            n += 1;
        }
        Ok(n)
    }

    fn producers(&self) -> usize {
        self.0.publishers()
    }

    fn has_samples(&self) -> bool {
        self.0.has_samples()
    }
}

/// The producer sequence number of a payload (the `seq` field every payload has).
pub trait SeqOf {
    /// `seq`.
    fn seq_of(&self) -> u64;
}

macro_rules! seq_of {
    ($($t:ty),*) => {$(impl SeqOf for $t { fn seq_of(&self) -> u64 { self.seq } })*};
}
seq_of!(
    ldvnav_samples::ImuIncrement,
    ldvnav_samples::LdvDoppler,
    ldvnav_samples::GpsFix,
    ldvnav_samples::AlignmentSolution,
    ldvnav_samples::NavSolution,
    ldvnav_samples::FilterStatus,
    ldvnav_samples::Heartbeat
);

/// A subscriber of `topic` in the bus's domain.
pub fn out_port(bus: &Bus, topic: &str) -> Option<Result<Box<dyn OutPort>, BusError>> {
    with_topic!(topic, T => Some(Sub::<T>::new(bus).map(|s| Box::new(SubPort(s)) as Box<dyn OutPort>)), _ => None)
}

/// The iceoryx2 side of an incoming topic: a publisher. A sample is checked first
/// ([`InPort::accept`]: type, version, size), accounted by the caller, then published
/// ([`InPort::publish`]).
pub trait InPort {
    /// Decodes and keeps one received sample; its attachment, or why it is refused.
    fn accept(
        &mut self,
        payload: &[u8],
        attachment: Option<&[u8]>,
    ) -> Result<Attachment, WireError>;
    /// Publishes the sample [`InPort::accept`] kept last (making the publisher again if it
    /// was [released](InPort::release)).
    fn publish(&mut self, bus: &Bus) -> Result<(), BusError>;
    /// Drops the publisher: the domain's consumers see the producer leave (the end of a
    /// lossless stream).
    fn release(&mut self);
    /// Consumers subscribed to the topic in the domain now.
    fn subscribers(&self) -> usize;
}

/// The publisher (made when the first sample comes, when lazy), the accepted sample, and
/// the topic's service held open to count its consumers.
struct PubPort<T: Topic>(Option<Pub<T>>, Option<T::Payload>, Held<T>);

impl<T: Topic> InPort for PubPort<T>
where
    T::Payload: Plain,
{
    fn accept(
        &mut self,
        payload: &[u8],
        attachment: Option<&[u8]>,
    ) -> Result<Attachment, WireError> {
        let (v, a) = wire::decode::<T::Payload>(payload, attachment)?;
        self.1 = Some(v);
        Ok(a)
    }

    fn publish(&mut self, bus: &Bus) -> Result<(), BusError> {
        let Some(v) = self.1.take() else {
            return Ok(());
        };
        if self.0.is_none() {
            self.0 = Some(Pub::new(bus)?);
        }
        match self.0.as_mut() {
            Some(p) => p.send(&v).map(|_| ()),
            None => Ok(()),
        }
    }

    fn release(&mut self) {
        self.0 = None;
    }

    fn subscribers(&self) -> usize {
        self.2.subscribers()
    }
}

/// A publisher of `topic` in the bus's domain; `lazy`: made only when the first sample is
/// published (a lossless consumer takes a publisher that appears and then sends nothing for
/// seconds for a stream that has gone silent).
pub fn in_port(bus: &Bus, topic: &str, lazy: bool) -> Option<Result<Box<dyn InPort>, BusError>> {
    fn make<T: Topic + 'static>(bus: &Bus, lazy: bool) -> Result<Box<dyn InPort>, BusError>
    where
        T::Payload: Plain,
    {
        let held = Held::<T>::new(bus)?;
        let publisher = if lazy {
            None
        } else {
            Some(Pub::<T>::new(bus)?)
        };
        Ok(Box::new(PubPort(publisher, None, held)))
    }
    with_topic!(topic, T => Some(make::<T>(bus, lazy)), _ => None)
}

/// Decodes a sample of `topic` and records it (the fleet recorder). `Ok(None)`: not a topic
/// of the bridge (another application's key under `ldvnav/`), ignored.
pub fn record(
    rec: &mut Recorder,
    topic: &str,
    payload: &[u8],
    attachment: Option<&[u8]>,
    receive_wall_ns: u64,
) -> Option<Result<Result<Attachment, WireError>, WriteError>> {
    with_topic!(topic, T => Some(match wire::decode::<<T as Topic>::Payload>(payload, attachment) {
        Ok((v, a)) => rec.record(PublisherId(a.source), &v, receive_wall_ns).map(|()| Ok(a)),
        Err(e) => Ok(Err(e)),
    }), _ => None)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every listed topic has its payload, and it is the stream table's for the sensors.
    #[test]
    fn topics_resolve() {
        for t in TOPICS {
            assert!(type_name(t).is_some(), "{t}");
        }
        for s in ldvnav_samples::STREAMS {
            assert_eq!(type_name(&s.topic[1..]), Some(s.payload), "{}", s.name);
        }
        assert_eq!(type_name("nav/nothing"), None);
    }
}
