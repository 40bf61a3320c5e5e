//! Typed publisher and subscriber over one pub/sub service and its companion event service.

use std::cell::RefCell;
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

/// Every service carries slices of its payload: a lossless replay's batching publisher and a
/// live one (slices of one) are the same service ([`crate::catalogue::Qos::lossless_batch`]).
type PsFactory<T> = PubSubFactory<ipc::Service, [<T as Topic>::Payload], ()>;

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
        .publish_subscribe::<[T::Payload]>()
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

/// A typed publisher that wakes its subscribers after each sample (live) or each slice
/// (lossless).
pub struct Pub<T: Topic> {
    publisher: Publisher<ipc::Service, [T::Payload], ()>,
    notifier: Notifier<ipc::Service>,
    factory: PsFactory<T>,
    delivery: Delivery,
    /// Samples that reached fewer subscribers than were connected (live: a full buffer).
    dropped: u64,
    sent: u64,
    /// Samples sent since the last notification.
    unnotified: u32,
    /// Samples waiting to go out as one slice (a batching publisher, [`Pub::batching`]).
    batch: Vec<T::Payload>,
    /// Samples per slice: 1 unless batching.
    batch_max: usize,
    /// Subscribers the last published slice reached.
    reached: usize,
    /// Lossless: samples between two notifications.
    notify_every: u32,
}

/// In lossless delivery, subscribers are woken once per this many samples instead of per
/// sample: a notification is a system call, and at replay speed it dominated the cost. The
/// rest of a batch is announced by [`Pub::notify_pending`] (services call it when they go
/// idle), by the producer leaving, or found by the consumer's wait timeout. Never less often
/// than a lossless subscriber's buffer fills ([`Pub::notify_every`]): a consumer must not
/// sleep on a full buffer it was not told about while the producer waits for it.
const LOSSLESS_NOTIFY_EVERY: u32 = 32;

/// First and longest sleep of a lossless publisher waiting for a full subscriber buffer [µs].
const BACKPRESSURE_SLEEP_MIN_US: u64 = 50;
const BACKPRESSURE_SLEEP_MAX_US: u64 = 1_000;

/// How long a lossless publisher keeps re-sending a slice that missed a subscriber which has
/// not attached to it yet ([`Pub::publish`]); a subscriber that stays away longer (its process
/// hung) loses that slice, counted in [`Pub::dropped`], rather than stopping the producer.
const LOSSLESS_ATTACH_TIMEOUT: Duration = Duration::from_secs(10);

/// A lossless publisher whose subscriber's buffer is full sleeps, 50 µs doubling up to 1 ms,
/// and retries. iceoryx2's own wait yields 10 000 times before it sleeps: a producer ahead of
/// its consumer (a replay's, always) spun on `sched_yield` and took a fifth of a 2-core
/// machine from the consumer it waited for. A full sensor buffer is 8192 samples, milliseconds
/// of a consumer's work, so a 1 ms sleep leaves it never empty.
fn backpressure_wait(
    info: &iceoryx2::port::BackpressureInfo,
) -> iceoryx2::port::BackpressureAction {
    backoff_sleep(info.retries);
    iceoryx2::port::BackpressureAction::Retry
}

/// The lossless publisher's wait before its `retries`-th retry (50 µs doubling up to 1 ms);
/// what it slept. EINTR (a signal) ends the sleep early: the send retries at once.
fn backoff_sleep(retries: u64) -> Duration {
    let d = Duration::from_micros(
        (BACKPRESSURE_SLEEP_MIN_US << retries.min(8)).min(BACKPRESSURE_SLEEP_MAX_US),
    );
    let _ = rustix::thread::nanosleep(&crate::timespec(d));
    d
}

/// Subscriber buffer [slices] of a lossless consumer of `T` ([`crate::catalogue::Qos`]).
fn lossless_buffer<T: Topic>() -> usize {
    (T::QOS.buffer / T::QOS.lossless_batch.max(1)).max(1)
}

impl<T: Topic> Pub<T> {
    /// A publisher with the bus's delivery policy, one sample per publish.
    pub fn new(bus: &Bus) -> Result<Self, BusError> {
        Self::with_delivery(bus, bus.delivery())
    }

    /// A publisher with an explicit policy (alignment hand-overs are never dropped).
    pub fn with_delivery(bus: &Bus, delivery: Delivery) -> Result<Self, BusError> {
        Self::create(bus, delivery, 1)
    }

    /// A publisher with the bus's policy that, in a lossless set, sends its samples in slices
    /// of the topic's `lossless_batch` ([`crate::catalogue::Qos::lossless_batch`]): one loan,
    /// one send and one notification per slice instead of per sample. A sample waits in the
    /// batch until the slice is full or [`Pub::notify_pending`] (or dropping the publisher)
    /// sends it, so only a producer that calls that whenever it pauses may batch. Live, it is
    /// [`Pub::new`]: one sample per publish, the per-sample latency.
    pub fn batching(bus: &Bus) -> Result<Self, BusError> {
        let batch = match bus.delivery() {
            Delivery::Live => 1,
            Delivery::Lossless => T::QOS.lossless_batch.max(1),
        };
        Self::create(bus, bus.delivery(), batch)
    }

    fn create(bus: &Bus, delivery: Delivery, batch_max: usize) -> Result<Self, BusError> {
        let (factory, ev) = open::<T>(bus)?;
        let strategy = match delivery {
            Delivery::Live => BackpressureStrategy::DiscardData,
            Delivery::Lossless => BackpressureStrategy::RetryUntilDelivered,
        };
        let mut builder = factory
            .publisher_builder()
            .backpressure_strategy(strategy)
            .initial_max_slice_len(batch_max);
        if delivery == Delivery::Lossless {
            builder = builder.set_backpressure_handler(backpressure_wait);
        }
        if batch_max > 1 {
            // iceoryx2 preallocates (and zeroes) a chunk for every slot of every possible
            // subscriber buffer at the service's full depth, each now `batch_max` samples long:
            // 0.6 GB for the solutions. A batching publisher's subscribers are lossless ones,
            // whose buffers hold `buffer / lossless_batch` slices, so the chunks their full
            // depth would take beyond that are never needed.
            let q = T::QOS;
            let unused = q.max_subscribers * (q.buffer - lossless_buffer::<T>());
            builder = builder.override_sample_preallocation(move |n| n.saturating_sub(unused));
        }
        let publisher = builder.create().map_err(port_err::<T, _>("publisher"))?;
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
            batch: Vec::with_capacity(batch_max),
            batch_max,
            reached: 0,
            notify_every: Self::notify_every(batch_max),
        })
    }

    /// Samples between two lossless notifications: [`LOSSLESS_NOTIFY_EVERY`], or fewer when a
    /// lossless subscriber's buffer holds fewer (slices of one into a shrunk buffer).
    fn notify_every(batch_max: usize) -> u32 {
        let depth = lossless_buffer::<T>() * batch_max;
        (LOSSLESS_NOTIFY_EVERY as usize).min(depth).max(1) as u32
    }

    /// Publishes one sample and wakes the subscribers (live; lossless, every
    /// [`LOSSLESS_NOTIFY_EVERY`] samples). Returns how many subscribers the last published
    /// slice reached: for a batching publisher, the slice this sample completed, or the
    /// previous one while the sample waits in its batch.
    pub fn send(&mut self, value: &T::Payload) -> Result<usize, BusError> {
        self.sent += 1;
        if self.batch_max > 1 {
            self.batch.push(*value);
            if self.batch.len() >= self.batch_max {
                self.send_batch()?;
            }
            return Ok(self.reached);
        }
        self.publish(std::slice::from_ref(value))?;
        if self.delivery == Delivery::Live {
            if self.reached < self.subscribers() {
                self.dropped += 1;
            }
            self.notify_now()?;
        }
        Ok(self.reached)
    }

    /// One slice out; lossless, the subscribers are woken once enough samples went out.
    ///
    /// Lossless, a slice that reached fewer subscribers than are connected is sent again:
    /// iceoryx2 attaches a subscriber to a new publisher only when the subscriber next looks,
    /// and until then a full buffer to it drops the sample without blocking the sender, even
    /// with `RetryUntilDelivered`. A subscriber that already has the slice sees it twice; the
    /// consumer's input drops such a repeat ([`crate::input`], `duplicates`).
    fn publish(&mut self, values: &[T::Payload]) -> Result<(), BusError> {
        let mut retries = 0u64;
        let mut waited = Duration::ZERO;
        loop {
            let sample = self
                .publisher
                .loan_slice_uninit(values.len())
                .map_err(port_err::<T, _>("loan"))?;
            self.reached = sample
                .write_from_slice(values)
                .send()
                .map_err(port_err::<T, _>("send"))?;
            self.unnotified += values.len() as u32;
            if self.delivery != Delivery::Lossless || self.reached >= self.subscribers() {
                break;
            }
            // Wake the subscriber that has not looked yet, then give it time to.
            self.notify_now()?;
            if waited >= LOSSLESS_ATTACH_TIMEOUT {
                self.dropped += 1;
                tracing::warn!(
                    "{}: a subscriber did not attach within {:?}: a slice of {} sample(s) did \
                     not reach it",
                    T::NAME,
                    LOSSLESS_ATTACH_TIMEOUT,
                    values.len()
                );
                break;
            }
            waited += backoff_sleep(retries);
            retries += 1;
        }
        if self.delivery == Delivery::Lossless && self.unnotified >= self.notify_every {
            self.notify_now()?;
        }
        Ok(())
    }

    /// Sends the waiting batch as one slice.
    fn send_batch(&mut self) -> Result<(), BusError> {
        if self.batch.is_empty() {
            return Ok(());
        }
        let batch = std::mem::take(&mut self.batch);
        let r = self.publish(&batch);
        self.batch = batch;
        self.batch.clear();
        r
    }

    /// Sends the waiting batch and wakes the subscribers if samples went out since the last
    /// notification.
    pub fn notify_pending(&mut self) -> Result<(), BusError> {
        self.send_batch()?;
        self.notify_now()
    }

    fn notify_now(&mut self) -> Result<(), BusError> {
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

    /// Live samples that missed at least one subscriber (full buffer); lossless, slices that
    /// missed a subscriber which never attached ([`LOSSLESS_ATTACH_TIMEOUT`]).
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
}

impl<T: Topic> Drop for Pub<T> {
    /// A batch still waiting goes out before the publisher leaves: its subscribers take the
    /// publisher's departure for the end of its stream once they have drained it.
    fn drop(&mut self) {
        if let Err(e) = self.notify_pending() {
            tracing::warn!("{}: the last batch could not be sent: {e:#}", T::NAME);
        }
    }
}

/// One received sample: the payload (copied out of shared memory: at most a few hundred bytes)
/// and the id of the publisher that sent it. A slice of several samples (a lossless batch) is
/// received as that many samples, in order.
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
    subscriber: Subscriber<ipc::Service, [T::Payload], ()>,
    listener: Listener<ipc::Service>,
    factory: PsFactory<T>,
    /// The slice being handed out, read in place in shared memory, and the index of its next
    /// sample: held until its last sample is taken, then returned to its publisher.
    current: RefCell<Option<(Slice<T>, usize)>>,
    _t: PhantomData<T>,
}

type Slice<T> = iceoryx2::sample::Sample<ipc::Service, [<T as Topic>::Payload], ()>;

impl<T: Topic> Sub<T> {
    /// A subscriber with the catalogue's buffer (and its whole history, where it has one);
    /// in a lossless set the buffer holds as many samples in slices of the topic's batch
    /// ([`crate::catalogue::Qos::lossless_batch`]), and the history is what fits in it.
    pub fn new(bus: &Bus) -> Result<Self, BusError> {
        let (factory, ev) = open::<T>(bus)?;
        let buffer = match bus.delivery() {
            Delivery::Live => T::QOS.buffer,
            Delivery::Lossless => lossless_buffer::<T>(),
        };
        let subscriber = factory
            .subscriber_builder()
            .buffer_size(buffer)
            .history_request(T::QOS.history.min(buffer))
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
            current: RefCell::new(None),
            _t: PhantomData,
        })
    }

    /// The next sample, if any (never blocks).
    pub fn try_recv(&self) -> Result<Option<Received<T::Payload>>, BusError> {
        let mut current = self.current.borrow_mut();
        loop {
            if let Some((slice, next)) = current.as_mut()
                && let Some(value) = slice.payload().get(*next)
            {
                *next += 1;
                let r = Received {
                    origin: slice.header().publisher_id().value(),
                    value: *value,
                };
                if *next == slice.payload().len() {
                    // The last of it: the chunk goes back to the publisher at once.
                    *current = None;
                }
                return Ok(Some(r));
            }
            // An empty slice (never sent by ldvnav, but valid) is skipped.
            match self.subscriber.receive() {
                Ok(Some(s)) => *current = Some((s, 0)),
                Ok(None) => {
                    *current = None;
                    return Ok(None);
                }
                Err(e) => return Err(port_err::<T, _>("receive")(e)),
            }
        }
    }

    /// True when a sample is waiting (cheap: for polling wake-up schemes).
    pub fn has_samples(&self) -> bool {
        self.current.borrow().is_some() || self.subscriber.has_samples().unwrap_or(false)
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
