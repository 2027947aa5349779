//! The iceoryx2 service both ends open the same way: request/response with byte-slice payloads
//! and the `wire` headers. (A blocked server is woken by the `doorbell`, not an iceoryx2 event.)

use crate::error::ServiceError;
use crate::wire::{RequestHeader, ResponseHeader};
use iceoryx2::prelude::*;
use iceoryx2::service::builder::request_response::RequestResponseOpenError;
use iceoryx2::service::port_factory::request_response::PortFactory as RpcFactory;

// The thread-safe flavour: ports are Send, so a client can wait with the Python GIL released.
pub type Svc = ipc_threadsafe::Service;
pub type Rpc = RpcFactory<Svc, [u8], RequestHeader, [u8], ResponseHeader>;

/// First size of the payload slices; they grow in powers of two when a bigger message comes.
pub const INITIAL_SLICE: usize = 4096;

/// Payloads start 8-byte aligned, so the f32 sections (`wire::section`) are read in place.
fn payload_alignment() -> Alignment {
    Alignment::new(8).expect("8 is a power of two")
}

pub fn node(name: &str) -> Result<Node<Svc>, ServiceError> {
    // iceoryx2 warns on every start that no config file exists; bas configures it in code.
    set_log_level(LogLevel::Error);
    let node_name =
        NodeName::new(name).map_err(ServiceError::ipc(format!("node name `{name}`")))?;
    NodeBuilder::new()
        .name(&node_name)
        // The process handles its own signals (graceful shutdown, SIGHUP reload).
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(ServiceError::ipc(format!("creating node `{name}`")))
}

fn service_name(name: &str) -> Result<ServiceName, ServiceError> {
    ServiceName::new(name).map_err(ServiceError::ipc(format!("service name `{name}`")))
}

/// The server creates the service with its limits, or reopens the one a previous server left
/// open (clients still connected keep an iceoryx2 service alive). A reopened service keeps the
/// limits it was created with, so one created with another `max_clients` is refused by name:
/// serving it would admit a number of clients other than the one configured and reported.
pub fn serve_rpc(node: &Node<Svc>, name: &str, max_clients: usize) -> Result<Rpc, ServiceError> {
    let want = max_clients.max(1);
    let builder = || -> Result<_, ServiceError> {
        Ok(node
            .service_builder(&service_name(name)?)
            .request_response::<[u8], [u8]>()
            .request_user_header::<RequestHeader>()
            .response_user_header::<ResponseHeader>()
            .request_payload_alignment(payload_alignment())
            .response_payload_alignment(payload_alignment()))
    };
    match builder()?.open() {
        Ok(rpc) => {
            let have = rpc.static_config().max_clients();
            if have != want {
                let connected = rpc.dynamic_config().number_of_clients();
                return Err(ServiceError::Config(format!(
                    "service `{name}` is still open with max_clients {have} ({connected} client(s) of the previous server still connected), so --max-clients {want} cannot be enforced: serve it with --max-clients {have}, or stop those clients first (they reconnect to the new server)"
                )));
            }
            Ok(rpc)
        }
        Err(RequestResponseOpenError::DoesNotExist) => builder()?
            .max_servers(1)
            .max_clients(want)
            .max_nodes(want + 4)
            // A request, and a `prepare` hint whose pending answer the client holds until it.
            .max_active_requests_per_client(2)
            .max_loaned_requests(1)
            .max_response_buffer_size(1)
            .max_borrowed_responses_per_pending_response(1)
            .enable_fire_and_forget_requests(false)
            .create()
            .map_err(ServiceError::ipc(format!("creating service `{name}`"))),
        Err(e) => Err(ServiceError::ipc(format!("opening service `{name}`"))(e)),
    }
}

/// Clients only open: the server owns the limits.
pub fn open_rpc(node: &Node<Svc>, name: &str) -> Result<Rpc, ServiceError> {
    node.service_builder(&service_name(name)?)
        .request_response::<[u8], [u8]>()
        .request_user_header::<RequestHeader>()
        .response_user_header::<ResponseHeader>()
        .request_payload_alignment(payload_alignment())
        .response_payload_alignment(payload_alignment())
        .open()
        .map_err(|e| {
            ServiceError::Unavailable(format!("service `{name}` is not being served ({e:?})"))
        })
}

/// Removes what crashed processes left behind (their nodes and ports).
pub fn cleanup_dead_nodes(node: &Node<Svc>) -> usize {
    let mut removed = 0;
    let _ = Node::<Svc>::list(node.config(), |state| {
        if let NodeState::Dead(dead) = state
            && dead.try_remove_stale_resources().is_ok()
        {
            removed += 1;
        }
        CallbackProgression::Continue
    });
    removed
}
