//! Typed publisher and subscriber over one pub/sub service and its companion event service.

use std::marker::PhantomData;
use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use crate::catalogue::Topic;
use crate::{Bus, BusError, Delivery};

/// Event id of "new data" (the notifier's default).
const EVENT_DATA: usize = 0;
/// Event ids the event service emits itself when a producer's notifier is created, dropped, or
/// found dead (its process died): how a consumer learns that a producer appeared or left.
const EVENT_PRODUCER_JOINED: usize = 1;
const EVENT_PRODUCER_LEFT: usize = 2;
const EVENT_PRODUCER_DIED: usize = 3;

type PsFactory<T> = PubSubFactory<ipc::Service, <T as Topic>::Payload, ()>;

fn service_name<T: Topic>() -> Result<ServiceName, BusError> {
    ServiceName::new(T::NAME).map_err(|e| BusError::Name {
        what: "service",
        name: T::NAME.to_string(),
        source: Box::new(e),
    })
}

fn port_err<T: Topic, E: std::error::Error + Send + Sync + 'static>(
    what: &'static str,
) -> impl Fn(E) -> BusError {
    move |e| BusError::Port {
        service: T::NAME.to_string(),
        what,
        source: Box::new(e),
    }
}

/// Opens (or creates) the pub/sub service and its event service with the catalogue's QoS.
fn open<T: Topic>(
    bus: &Bus,
) -> Result<
    (
        PsFactory<T>,
        iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
    ),
    BusError,
> {
    let name = service_name::<T>()?;
    let q = T::QOS;
    fn svc_err<T: Topic, E: std::error::Error + Send + Sync + 'static>(
        what: &'static str,
    ) -> impl Fn(E) -> BusError {
        move |e| BusError::Service {
            service: T::NAME.to_string(),
            what,
            source: Box::new(e),
        }
    }
    let ps = bus
        .node()
        .service_builder(&name)
        .publish_subscribe::<T::Payload>()
        .history_size(q.history)
        .subscriber_max_buffer_size(q.buffer)
        // Overflow is decided per publisher ([`Delivery`]): never block live, never lose in
        // replay. With safe overflow on, iceoryx2 would silently drop the oldest instead.
        .enable_safe_overflow(false)
        .max_publishers(q.max_publishers)
        .max_subscribers(q.max_subscribers)
        .open_or_create()
        .map_err(svc_err::<T, _>("pub/sub service"))?;
    let ev = bus
        .node()
        .service_builder(&name)
        .event()
        .max_notifiers(q.max_publishers)
        .max_listeners(q.max_subscribers)
        // Four event ids are all we use; a listener's `try_wait` scans the whole id range
        // (the default is thousands), which made draining notifications a quarter of the
        // replay's CPU.
        .event_id_max_value(EVENT_PRODUCER_DIED)
        .notifier_created_event(EventId::new(EVENT_PRODUCER_JOINED))
        .notifier_dropped_event(EventId::new(EVENT_PRODUCER_LEFT))
        .notifier_dead_event(EventId::new(EVENT_PRODUCER_DIED))
        .open_or_create()
        .map_err(svc_err::<T, _>("event service"))?;
    Ok((ps, ev))
}

/// A service (and its event service) kept open without any port: a long-lived process that
/// holds every service of the set keeps them in existence while producers come and go, so a
/// consumer attaching between two producers never finds the service missing.
pub struct Held<T: Topic> {
    _ps: PsFactory<T>,
    _ev: iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
}

impl<T: Topic> Held<T> {
    /// Opens (or creates) the service with the catalogue's QoS and keeps it open.
    pub fn new(bus: &Bus) -> Result<Self, BusError> {
        let (_ps, _ev) = open::<T>(bus)?;
        Ok(Self { _ps, _ev })
    }

    /// Subscribers connected now: a producer that must not appear before its consumers
    /// listen (a lossless stream whose samples come from another host) counts them without
    /// a publisher of its own.
    pub fn subscribers(&self) -> usize {
        use iceoryx2::prelude::PortFactory as _;
        self._ps.dynamic_config().number_of_subscribers()
    }
}

/// A typed publisher that wakes its subscribers after each sample.
pub struct Pub<T: Topic> {
    publisher: Publisher<ipc::Service, T::Payload, ()>,
    notifier: Notifier<ipc::Service>,
    factory: PsFactory<T>,
    delivery: Delivery,
    /// Samples that reached fewer subscribers than were connected (live: a full buffer).
    dropped: u64,
    sent: u64,
    /// Samples sent since the last notification.
    unnotified: u32,
}

/// In lossless delivery, subscribers are woken once per this many samples instead of per
/// sample: a notification is a system call, and at replay speed it dominated the cost. The
/// rest of a batch is announced by [`Pub::notify_pending`] (services call it when they go
/// idle), by the producer leaving, or found by the consumer's wait timeout.
const LOSSLESS_NOTIFY_EVERY: u32 = 32;

impl<T: Topic> Pub<T> {
    /// A publisher with the bus's delivery policy.
    pub fn new(bus: &Bus) -> Result<Self, BusError> {
        Self::with_delivery(bus, bus.delivery())
    }

    /// A publisher with an explicit policy (alignment hand-overs are never dropped).
    pub fn with_delivery(bus: &Bus, delivery: Delivery) -> Result<Self, BusError> {
        let (factory, ev) = open::<T>(bus)?;
        let strategy = match delivery {
            Delivery::Live => BackpressureStrategy::DiscardData,
            Delivery::Lossless => BackpressureStrategy::RetryUntilDelivered,
        };
        let publisher = factory
            .publisher_builder()
            .backpressure_strategy(strategy)
            .create()
            .map_err(port_err::<T, _>("publisher"))?;
        let notifier = ev
            .notifier_builder()
            .default_event_id(EventId::new(EVENT_DATA))
            .create()
            .map_err(port_err::<T, _>("notifier"))?;
        Ok(Self {
            publisher,
            notifier,
            factory,
            delivery,
            dropped: 0,
            sent: 0,
            unnotified: 0,
        })
    }

    /// Publishes one sample and wakes the subscribers. Returns how many received it.
    pub fn send(&mut self, value: &T::Payload) -> Result<usize, BusError> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(port_err::<T, _>("loan"))?;
        let n = sample
            .write_payload(*value)
            .send()
            .map_err(port_err::<T, _>("send"))?;
        self.sent += 1;
        self.unnotified += 1;
        match self.delivery {
            Delivery::Live => {
                if n < self.subscribers() {
                    self.dropped += 1;
                }
                self.notify_pending()?;
            }
            Delivery::Lossless if self.unnotified >= LOSSLESS_NOTIFY_EVERY => {
                self.notify_pending()?;
            }
            Delivery::Lossless => {}
        }
        Ok(n)
    }

    /// Wakes the subscribers if samples were sent since the last notification.
    pub fn notify_pending(&mut self) -> Result<(), BusError> {
        if self.unnotified > 0 {
            self.unnotified = 0;
            self.notifier.notify().map_err(port_err::<T, _>("notify"))?;
        }
        Ok(())
    }

    /// Subscribers connected now.
    pub fn subscribers(&self) -> usize {
        use iceoryx2::prelude::PortFactory as _;
        self.factory.dynamic_config().number_of_subscribers()
    }

    /// Blocks until at least `n` subscribers are connected or `stop()` says to give up; used
    /// by lossless replay so that no sample is published before its consumers listen.
    pub fn wait_for_subscribers(&self, bus: &Bus, n: usize, timeout: Duration) -> bool {
        let t0 = std::time::Instant::now();
        while self.subscribers() < n {
            if t0.elapsed() > timeout || !bus.wait(Duration::from_millis(2)) {
                return false;
            }
        }
        true
    }

    /// Samples published.
    pub fn sent(&self) -> u64 {
        self.sent
    }

    /// Live samples that missed at least one subscriber (full buffer).
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
}

/// One received sample: the payload (copied out of shared memory: at most a few hundred bytes)
/// and the id of the publisher that sent it.
#[derive(Debug, Clone, Copy)]
pub struct Received<P> {
    /// Publisher id: sequence numbers restart per publisher, so gaps are keyed on it.
    pub origin: u128,
    /// The payload.
    pub value: P,
}

/// What a subscriber's event service reported since the last look.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Events {
    /// Data notifications.
    pub data: u64,
    /// Producers that appeared.
    pub joined: u64,
    /// Producers that left cleanly.
    pub left: u64,
    /// Producers that died (found by dead-node cleanup).
    pub died: u64,
}

/// A typed subscriber with a listener for blocking wake-up.
pub struct Sub<T: Topic> {
    subscriber: Subscriber<ipc::Service, T::Payload, ()>,
    listener: Listener<ipc::Service>,
    factory: PsFactory<T>,
    _t: PhantomData<T>,
}

impl<T: Topic> Sub<T> {
    /// A subscriber with the catalogue's buffer (and its whole history, where it has one).
    pub fn new(bus: &Bus) -> Result<Self, BusError> {
        let (factory, ev) = open::<T>(bus)?;
        let subscriber = factory
            .subscriber_builder()
            .buffer_size(T::QOS.buffer)
            .history_request(T::QOS.history)
            .create()
            .map_err(port_err::<T, _>("subscriber"))?;
        let listener = ev
            .listener_builder()
            .create()
            .map_err(port_err::<T, _>("listener"))?;
        Ok(Self {
            subscriber,
            listener,
            factory,
            _t: PhantomData,
        })
    }

    /// The next sample, if any (never blocks).
    pub fn try_recv(&self) -> Result<Option<Received<T::Payload>>, BusError> {
        match self.subscriber.receive() {
            Ok(Some(s)) => Ok(Some(Received {
                origin: s.header().publisher_id().value(),
                value: *s.payload(),
            })),
            Ok(None) => Ok(None),
            Err(e) => Err(port_err::<T, _>("receive")(e)),
        }
    }

    /// True when a sample is waiting (cheap: for polling wake-up schemes).
    pub fn has_samples(&self) -> bool {
        self.subscriber.has_samples().unwrap_or(false)
    }

    /// Consumes the pending event notifications (so the listener's descriptor stops being
    /// readable) and reports producers joining, leaving or dying.
    pub fn take_events(&self) -> Events {
        let mut ev = Events::default();
        let _ = self.listener.try_wait(|a| match a.id.as_value() {
            EVENT_PRODUCER_JOINED => ev.joined += a.count,
            EVENT_PRODUCER_LEFT => ev.left += a.count,
            EVENT_PRODUCER_DIED => ev.died += a.count,
            _ => ev.data += a.count,
        });
        ev
    }

    /// Publishers connected now.
    pub fn publishers(&self) -> usize {
        use iceoryx2::prelude::PortFactory as _;
        self.factory.dynamic_config().number_of_publishers()
    }

    /// The listener's file descriptor, for [`Waiter`], as a `'static` borrow: the descriptor
    /// lives as long as `self.listener`, and a [`Waiter`] only polls it (never reads or closes
    /// it) while the service holds both in its own structs; that is the contract of
    /// [`Waiter::add`].
    #[allow(unsafe_code)]
    fn fd(&self) -> rustix::fd::BorrowedFd<'static> {
        // SAFETY: iceoryx2's `native_handle` is `unsafe` because the caller must not close or
        // read the descriptor: it is only polled. `borrow_raw` needs the descriptor open for
        // the borrow's life: it is while the listener lives (the contract above).
        unsafe {
            rustix::fd::BorrowedFd::borrow_raw(self.listener.file_descriptor().native_handle())
        }
    }
}

/// Why [`Waiter::wait`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WaitOutcome {
    /// At least one subscriber's listener fired.
    Woken,
    /// The timeout passed.
    Timeout,
    /// SIGINT/SIGTERM (or another signal) interrupted the wait.
    Interrupted,
}

/// Blocks until any of several subscribers is woken, with a timeout. A `poll(2)` over the
/// listeners' descriptors: unlike a WaitSet it holds no borrows, so a service keeps its
/// subscribers in plain structs.
#[derive(Debug, Default)]
pub struct Waiter {
    fds: Vec<rustix::event::PollFd<'static>>,
}

impl Waiter {
    /// An empty waiter.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a subscriber to wait on. The waiter must not outlive the subscriber (it polls the
    /// subscriber's listener descriptor without borrowing the subscriber).
    pub fn add<T: Topic>(&mut self, sub: &Sub<T>) {
        self.fds.push(rustix::event::PollFd::from_borrowed_fd(
            sub.fd(),
            rustix::event::PollFlags::IN,
        ));
    }

    /// Waits until a listener is readable or `timeout` passes (µs resolution: `ppoll`).
    pub fn wait(&mut self, timeout: Duration) -> WaitOutcome {
        match rustix::event::poll(&mut self.fds, Some(&crate::timespec(timeout))) {
            Ok(0) => WaitOutcome::Timeout,
            Ok(_) => WaitOutcome::Woken,
            // EINTR: a signal's handler ran (a stop request is checked by the caller).
            Err(_) => WaitOutcome::Interrupted,
        }
    }
}
