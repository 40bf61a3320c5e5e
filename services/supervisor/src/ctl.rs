//! The control interface: iceoryx2 request-response between the supervisor (server) and
//! `ldvnav ctl` (client). Payloads are `CtlRequest` / `CtlResponse` (shared/samples); the
//! service name and QoS come from `catalogue::control`.

use std::time::{Duration, Instant};

use ldvnav_bus::catalogue::control;
use ldvnav_bus::iceoryx2::active_request::ActiveRequest;
use ldvnav_bus::iceoryx2::port::client::Client;
use ldvnav_bus::iceoryx2::port::server::Server;
use ldvnav_bus::iceoryx2::prelude::PortFactory as _;
use ldvnav_bus::iceoryx2::prelude::*;
use ldvnav_bus::iceoryx2::service::port_factory::request_response::PortFactory;
use ldvnav_bus::iceoryx2::service::port_factory::server::ServerCreateError;
use ldvnav_bus::{Bus, BusError};
use ldvnav_samples::{CtlRequest, CtlResponse, ctl_result};
use thiserror::Error;

type Factory = PortFactory<ipc::Service, CtlRequest, (), CtlResponse, ()>;
/// A request the supervisor has received and answers (now, or when a restart completes).
pub type Pending = ActiveRequest<ipc::Service, CtlRequest, (), CtlResponse, ()>;

/// Why a control exchange failed.
#[derive(Debug, Error)]
pub enum CtlError {
    /// No supervisor serves this domain.
    #[error("no supervisor is running in domain {0:?} (start one with `ldvnav up`)")]
    NoSupervisor(String),
    /// Another supervisor already serves this domain.
    #[error("another supervisor already runs in domain {0:?}")]
    AlreadyRunning(String),
    /// Transport failure.
    #[error("control service {}", control::NAME)]
    Transport {
        /// iceoryx2's reason.
        #[source]
        source: ldvnav_bus::Cause,
    },
    /// The supervisor did not answer in time.
    #[error("no answer from the supervisor within {0:?}")]
    Timeout(Duration),
    /// The supervisor refused or the operation failed.
    #[error("{0}")]
    Refused(String),
    /// Bus setup.
    #[error(transparent)]
    Bus(#[from] BusError),
}

fn transport(e: impl std::error::Error + Send + Sync + 'static) -> CtlError {
    CtlError::Transport {
        source: Box::new(e),
    }
}

fn builder(
    bus: &Bus,
) -> Result<
    ldvnav_bus::iceoryx2::service::builder::request_response::Builder<
        CtlRequest,
        (),
        CtlResponse,
        (),
        ipc::Service,
    >,
    CtlError,
> {
    let name = ServiceName::new(control::NAME).map_err(transport)?;
    Ok(bus
        .node()
        .service_builder(&name)
        .request_response::<CtlRequest, CtlResponse>()
        .max_servers(control::MAX_SERVERS)
        .max_clients(control::MAX_CLIENTS)
        .max_response_buffer_size(control::MAX_RESPONSES)
        .max_active_requests_per_client(control::MAX_ACTIVE_REQUESTS))
}

/// The supervisor's end.
pub struct CtlServer {
    server: Server<ipc::Service, CtlRequest, (), CtlResponse, ()>,
    _factory: Factory,
}

impl CtlServer {
    /// Creates the server; fails if another supervisor serves the domain.
    pub fn new(bus: &Bus) -> Result<Self, CtlError> {
        let factory = builder(bus)?.open_or_create().map_err(transport)?;
        let server = factory.server_builder().create().map_err(|e| match e {
            ServerCreateError::ExceedsMaxSupportedServers => {
                CtlError::AlreadyRunning(bus.domain().name.clone())
            }
            e => transport(e),
        })?;
        Ok(Self {
            server,
            _factory: factory,
        })
    }

    /// The next request, if any.
    pub fn receive(&self) -> Result<Option<Pending>, CtlError> {
        self.server.receive().map_err(transport)
    }
}

/// Sends one response; a client that went away is not an error of the supervisor.
pub fn respond(req: &Pending, r: CtlResponse) {
    let _ = req.send_copy(r);
}

/// `ldvnav ctl`'s end.
pub struct CtlClient {
    bus: Bus,
    client: Client<ipc::Service, CtlRequest, (), CtlResponse, ()>,
    factory: Factory,
}

impl CtlClient {
    /// Connects to the supervisor of `bus`'s domain.
    pub fn new(bus: Bus) -> Result<Self, CtlError> {
        let factory = builder(&bus)?
            .open()
            .map_err(|_| CtlError::NoSupervisor(bus.domain().name.clone()))?;
        if factory.dynamic_config().number_of_servers() == 0 {
            return Err(CtlError::NoSupervisor(bus.domain().name.clone()));
        }
        let client = factory.client_builder().create().map_err(transport)?;
        Ok(Self {
            bus,
            client,
            factory,
        })
    }

    /// Sends `req` and collects the answer (all rows of a STATUS). An ERROR answer becomes
    /// [`CtlError::Refused`].
    pub fn call(&self, req: CtlRequest, timeout: Duration) -> Result<Vec<CtlResponse>, CtlError> {
        let pending = self.client.send_copy(req).map_err(transport)?;
        let t0 = Instant::now();
        let mut rows: Vec<CtlResponse> = Vec::new();
        loop {
            while let Some(r) = pending.receive().map_err(transport)? {
                let r = *r.payload();
                if r.result == ctl_result::ERROR {
                    return Err(CtlError::Refused(r.message()));
                }
                let count = r.count as usize;
                rows.push(r);
                if rows.len() >= count {
                    rows.sort_by_key(|r| r.index);
                    return Ok(rows);
                }
            }
            if self.factory.dynamic_config().number_of_servers() == 0 {
                return Err(CtlError::NoSupervisor(self.bus.domain().name.clone()));
            }
            if t0.elapsed() > timeout {
                return Err(CtlError::Timeout(timeout));
            }
            // A ctl call is interactive: 1 ms polling is invisible and costs nothing.
            if !self.bus.wait(Duration::from_millis(1)) {
                return Err(CtlError::Refused("interrupted".into()));
            }
        }
    }
}
