//! Opening the four services with exactly the contract's settings, and checking them.

use core::fmt::Debug;
use std::time::Duration;

use iceoryx2::node::NodeCreationFailure;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{
    event as event_factory, publish_subscribe as pubsub_factory,
};

use shared::contract::{ServiceNames, StateSample, TorqueSample};
use crate::iox_domain;

/// The iceoryx2 service flavour used for all ports (inter-process, single-threaded ports).
use super::*;

/// Payload types this layer moves.
pub(super) trait Payload: Debug + Copy + ZeroCopySend + 'static {
    /// Stamp the publish time.
    fn stamp(&mut self, mono_ns: u64);
}

impl Payload for StateSample {
    fn stamp(&mut self, mono_ns: u64) {
        self.send_mono_ns = mono_ns;
    }
}

impl Payload for TorqueSample {
    fn stamp(&mut self, mono_ns: u64) {
        self.send_mono_ns = mono_ns;
    }
}

/// The run's names and iceoryx2 configuration, with the root prepared and the prefix's
/// shared memory checked (every endpoint starts with this).
pub(super) fn prepare_domain(cfg: &IpcConfig) -> Result<(ServiceNames, iceoryx2::config::Config), IpcError> {
    init_iceoryx2_logging();
    let names = cfg.names()?;
    let config = cfg.iceoryx2_config()?;
    iox_domain::prepare_root(&cfg.root).map_err(IpcError::Domain)?;
    iox_domain::check_management_segment(&names.prefix, &names.iceoryx2_prefix).map_err(IpcError::Domain)?;
    // before the node exists: iceoryx2's creation-time clean-up would look for a dead node
    // without details in the default domain (and warn about a missing config file)
    iox_domain::repair_dead_nodes_without_details(&config);
    Ok((names, config))
}

/// The endpoint's node `labmate-<role>`, without iceoryx2's signal handling. Retried while
/// the management segment is left half-made by a killed process (see `iox_domain`), for at
/// most [`NODE_SETUP_LIMIT`], and given up at once on SIGINT / SIGTERM.
pub(super) fn create_node(config: &iceoryx2::config::Config, names: &ServiceNames, role: &str) -> Result<Node<Svc>, IpcError> {
    let node_name = format!("labmate-{role}");
    let name = NodeName::new(&node_name).map_err(|e| setup_err("make node name", &node_name, e))?;
    let started = std::time::Instant::now();
    let mut attempt = 0;
    let node = loop {
        let created = iox_domain::while_sweeping_empty_segments(&names.iceoryx2_prefix, HUNG_AFTER, || {
            NodeBuilder::new()
                .name(&name)
                .config(config)
                // the binaries own signal handling; iceoryx2 must not turn SIGINT into wait results
                .signal_handling_mode(SignalHandlingMode::Disabled)
                .create::<Svc>()
        });
        match created {
            Ok(node) => break node,
            // any failure once a stop was requested: iceoryx2 reports a system call that the
            // signal interrupted as its own error (no retry under SA_RESTART)
            Err(_) if crate::signals::stop_requested() => return Err(IpcError::Interrupted),
            Err(NodeCreationFailure::UnableToGenerateUniqueNodeId) if attempt < SETUP_RETRIES && started.elapsed() < NODE_SETUP_LIMIT => {
                attempt += 1;
                if iox_domain::remove_stale_management_segments(config, &names.iceoryx2_prefix, HUNG_AFTER) == 0 {
                    std::thread::sleep(SETUP_RETRY_PAUSE);
                }
            }
            Err(e @ NodeCreationFailure::UnableToGenerateUniqueNodeId) => {
                let (why, advice) = if iox_domain::has_live_node(config) {
                    ("while a process of it is alive", "if no process of this prefix runs, remove it")
                } else {
                    ("or removed, and no process of the prefix is alive", "remove it")
                };
                return Err(IpcError::Setup {
                    step: "create node",
                    name: node_name,
                    detail: format!(
                        "{e:?} for {:.1} s ({attempt} attempts): the prefix's management segment cannot be opened {why}: {}; {advice}",
                        started.elapsed().as_secs_f64(),
                        iox_domain::describe_management_segments(&names.iceoryx2_prefix)
                    ),
                });
            }
            Err(e) => return Err(setup_err("create node", &node_name, e)),
        }
    };
    // iceoryx2 makes the management segment 0666: only this user may write its counter
    iox_domain::restrict_management_segment(&names.iceoryx2_prefix);
    Ok(node)
}

pub(super) fn service_name(name: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(name).map_err(|e| IpcError::Setup {
        step: "make service name",
        name: name.to_string(),
        detail: format!("{e:?}"),
    })
}

/// iceoryx2 reports these while another process is removing or creating the same service;
/// retrying shortly succeeds.
pub(super) const SETUP_RETRIES: u32 = 100;
/// A service definition still being created after this long was left by a killed creator
/// (iceoryx2 itself gives up after its creation timeout, 1 s).
pub(super) const HUNG_AFTER: Duration = Duration::from_secs(1);
pub(super) const SETUP_RETRY_PAUSE: Duration = Duration::from_millis(10);
/// Node creation gives up after this long: a management segment that stays unopenable
/// (iceoryx2 waits its 1 s creation timeout per attempt) while a node of the prefix lives
/// cannot be repaired from here. Generous: a crowd of processes starting together on a
/// loaded machine takes well under a second.
pub(super) const NODE_SETUP_LIMIT: Duration = Duration::from_secs(10);
/// Attempts on a hung service definition (enough for one to age past [`HUNG_AFTER`]).
const HUNG_RETRIES: u32 = 8;

/// What an open-or-create error calls for.
enum OpenFailure {
    /// Another process is creating or removing the service: retry shortly.
    Transient,
    /// iceoryx2 waited its creation timeout: the creator is gone (see `iox_domain`).
    Hung,
    /// The service exists with other settings than the contract's.
    Incompatible,
    /// ...and iceoryx2 named the setting: (setting, what the contract requires).
    Setting(&'static str, String),
    Other,
}

/// Runs `open` until it succeeds, retrying what `classify` calls transient (and a hung
/// definition once it is removed), at most [`SETUP_RETRIES`] times.
fn open_retrying<T, E: std::fmt::Debug>(
    node: &Node<Svc>,
    name: &str,
    step: &'static str,
    mut open: impl FnMut() -> Result<T, E>,
    classify: impl Fn(&E) -> OpenFailure,
) -> Result<T, IpcError> {
    let mut attempt = 0;
    loop {
        let e = match open() {
            Ok(f) => return Ok(f),
            Err(e) => e,
        };
        // e.g. `PublishSubscribeCreateError(Interrupt)`: the stop signal interrupted one of
        // iceoryx2's system calls; no retry, whatever the error says
        if crate::signals::stop_requested() {
            return Err(IpcError::Interrupted);
        }
        match classify(&e) {
            OpenFailure::Transient if attempt < SETUP_RETRIES => std::thread::sleep(SETUP_RETRY_PAUSE),
            // a definition younger than HUNG_AFTER may still be finished by its creator: wait
            // until it is old enough to be removed (each such attempt costs iceoryx2's own
            // creation timeout, hence the smaller bound)
            OpenFailure::Hung if attempt < HUNG_RETRIES => {
                if iox_domain::remove_hung_service_definitions(node.config(), HUNG_AFTER) == 0 {
                    std::thread::sleep(HUNG_AFTER / 4);
                }
            }
            OpenFailure::Incompatible => {
                return Err(IpcError::Incompatible { service: name.to_string(), detail: format!("{e:?}") })
            }
            OpenFailure::Setting(setting, required) => {
                return Err(IpcError::Settings { service: name.to_string(), setting, found: format!("another value (iceoryx2: {e:?})"), required })
            }
            _ => return Err(setup_err(step, name, e)),
        }
        attempt += 1;
    }
}

pub(super) fn open_pubsub<T: Payload>(
    node: &Node<Svc>,
    name: &str,
    history: usize,
) -> Result<pubsub_factory::PortFactory<Svc, T, ()>, IpcError> {
    use iceoryx2::service::builder::publish_subscribe::{
        PublishSubscribeOpenError as OpenErr, PublishSubscribeOpenOrCreateError as E,
    };
    let sname = service_name(name)?;
    let open = || {
        node.service_builder(&sname)
            .publish_subscribe::<T>()
            .history_size(history)
            .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
            .subscriber_max_borrowed_samples(SUBSCRIBER_MAX_BORROWED)
            .enable_safe_overflow(SAFE_OVERFLOW)
            .max_publishers(MAX_PUBLISHERS)
            .max_subscribers(MAX_SUBSCRIBERS)
            .max_nodes(PUBSUB_MAX_NODES)
            .open_or_create()
    };
    let classify = |e: &E| match e {
        E::SystemInFlux | E::PublishSubscribeOpenError(OpenErr::IsMarkedForDestruction) => OpenFailure::Transient,
        E::PublishSubscribeOpenError(OpenErr::HangsInCreation) => OpenFailure::Hung,
        E::PublishSubscribeOpenError(
            OpenErr::IncompatibleTypes
            | OpenErr::IncompatibleMessagingPattern
            | OpenErr::IncompatibleAttributes
            | OpenErr::IncompatibleOverflowBehavior
            | OpenErr::DoesNotSupportRequestedMinBufferSize
            | OpenErr::DoesNotSupportRequestedMinHistorySize
            | OpenErr::DoesNotSupportRequestedMinSubscriberBorrowedSamples
            | OpenErr::DoesNotSupportRequestedAmountOfPublishers
            | OpenErr::DoesNotSupportRequestedAmountOfSubscribers,
        ) => OpenFailure::Incompatible,
        E::PublishSubscribeOpenError(OpenErr::DoesNotSupportRequestedAmountOfNodes) => OpenFailure::Setting("max_nodes", PUBSUB_MAX_NODES.to_string()),
        _ => OpenFailure::Other,
    };
    let f = open_retrying(node, name, "open or create publish-subscribe service", open, classify)?;
    check_pubsub_settings(f, name, history)
}

pub(super) fn open_event(node: &Node<Svc>, name: &str) -> Result<event_factory::PortFactory<Svc>, IpcError> {
    use iceoryx2::service::builder::event::{EventOpenError as OpenErr, EventOpenOrCreateError as E};
    let sname = service_name(name)?;
    let open = || {
        node.service_builder(&sname)
            .event()
            .max_notifiers(MAX_EVENT_PORTS)
            .max_listeners(MAX_EVENT_PORTS)
            .notifier_created_event(EventId::new(EV_PEER_JOINED))
            .notifier_dropped_event(EventId::new(EV_PEER_LEFT))
            .notifier_dead_event(EventId::new(EV_PEER_DEAD))
            .max_nodes(EVENT_MAX_NODES)
            .open_or_create()
    };
    let classify = |e: &E| match e {
        E::SystemInFlux | E::EventOpenError(OpenErr::IsMarkedForDestruction) => OpenFailure::Transient,
        E::EventOpenError(OpenErr::HangsInCreation) => OpenFailure::Hung,
        E::EventOpenError(OpenErr::IncompatibleMessagingPattern | OpenErr::IncompatibleAttributes) => OpenFailure::Incompatible,
        E::EventOpenError(OpenErr::DoesNotSupportRequestedAmountOfNodes) => OpenFailure::Setting("max_nodes", EVENT_MAX_NODES.to_string()),
        E::EventOpenError(OpenErr::DoesNotSupportRequestedAmountOfNotifiers) => OpenFailure::Setting("max_notifiers", MAX_EVENT_PORTS.to_string()),
        E::EventOpenError(OpenErr::DoesNotSupportRequestedAmountOfListeners) => OpenFailure::Setting("max_listeners", MAX_EVENT_PORTS.to_string()),
        E::EventOpenError(OpenErr::DoesNotSupportRequestedMaxEventId) => OpenFailure::Setting("event_id_max_value", format!(">= {EV_PEER_DEAD}")),
        E::EventOpenError(OpenErr::IncompatibleDeadline) => OpenFailure::Setting("deadline", "none".into()),
        E::EventOpenError(OpenErr::IncompatibleNotifierCreatedEvent) => OpenFailure::Setting("notifier_created_event", EV_PEER_JOINED.to_string()),
        E::EventOpenError(OpenErr::IncompatibleNotifierDroppedEvent) => OpenFailure::Setting("notifier_dropped_event", EV_PEER_LEFT.to_string()),
        E::EventOpenError(OpenErr::IncompatibleNotifierDeadEvent) => OpenFailure::Setting("notifier_dead_event", EV_PEER_DEAD.to_string()),
        _ => OpenFailure::Other,
    };
    let f = open_retrying(node, name, "open or create event service", open, classify)?;
    check_event_settings(f, name)
}

/// `open_or_create` accepts an existing service whose limits are *larger* than requested, so a
/// participant that created the services first with, say, `max_publishers(4)` would let a
/// second plant or controller in. Every setting of the contract is compared exactly.
pub(super) fn check_pubsub_settings<T: Payload>(
    f: pubsub_factory::PortFactory<Svc, T, ()>,
    name: &str,
    history: usize,
) -> Result<pubsub_factory::PortFactory<Svc, T, ()>, IpcError> {
    let c = f.static_config();
    let checks: [(&'static str, usize, usize); 6] = [
        ("max_nodes", c.max_nodes(), PUBSUB_MAX_NODES),
        ("max_publishers", c.max_publishers(), MAX_PUBLISHERS),
        ("max_subscribers", c.max_subscribers(), MAX_SUBSCRIBERS),
        ("history_size", c.history_size(), history),
        ("subscriber_max_buffer_size", c.subscriber_max_buffer_size(), SUBSCRIBER_BUFFER),
        ("subscriber_max_borrowed_samples", c.subscriber_max_borrowed_samples(), SUBSCRIBER_MAX_BORROWED),
    ];
    for (setting, found, required) in checks {
        if found != required {
            return Err(IpcError::Settings { service: name.into(), setting, found: found.to_string(), required: required.to_string() });
        }
    }
    if c.has_safe_overflow() != SAFE_OVERFLOW {
        return Err(IpcError::Settings { service: name.into(), setting: "safe_overflow", found: c.has_safe_overflow().to_string(), required: SAFE_OVERFLOW.to_string() });
    }
    Ok(f)
}

/// As [`check_pubsub_settings`], for an event service: port limits, the three event ids
/// iceoryx2 emits on the peer's behalf (the waits rely on them), and no deadline (a notifier
/// of a service with a deadline fails its notify once the deadline has passed, so a squatter's
/// deadline would turn a stalled peer, a handled fault, into an IPC failure).
pub(super) fn check_event_settings(f: event_factory::PortFactory<Svc>, name: &str) -> Result<event_factory::PortFactory<Svc>, IpcError> {
    let c = f.static_config();
    let id = |e: Option<EventId>| e.map_or("none".to_string(), |e| e.as_value().to_string());
    let checks: [(&'static str, String, String); 7] = [
        ("max_nodes", c.max_nodes().to_string(), EVENT_MAX_NODES.to_string()),
        ("deadline", c.deadline().map_or("none".to_string(), |d| format!("{d:?}")), "none".to_string()),
        ("max_notifiers", c.max_notifiers().to_string(), MAX_EVENT_PORTS.to_string()),
        ("max_listeners", c.max_listeners().to_string(), MAX_EVENT_PORTS.to_string()),
        ("notifier_created_event", id(c.notifier_created_event()), EV_PEER_JOINED.to_string()),
        ("notifier_dropped_event", id(c.notifier_dropped_event()), EV_PEER_LEFT.to_string()),
        ("notifier_dead_event", id(c.notifier_dead_event()), EV_PEER_DEAD.to_string()),
    ];
    for (setting, found, required) in checks {
        if found != required {
            return Err(IpcError::Settings { service: name.into(), setting, found, required });
        }
    }
    if c.event_id_max_value() < EV_PEER_DEAD {
        return Err(IpcError::Settings {
            service: name.into(),
            setting: "event_id_max_value",
            found: c.event_id_max_value().to_string(),
            required: format!(">= {EV_PEER_DEAD}"),
        });
    }
    Ok(f)
}

/// A failed set-up step; `Interrupted` when a stop was requested meanwhile (iceoryx2 turns a
/// system call the signal interrupted into an error of the step), so the caller exits 128 + n.
pub(super) fn setup_err(step: &'static str, name: &str, e: impl Debug) -> IpcError {
    if crate::signals::stop_requested() {
        return IpcError::Interrupted;
    }
    IpcError::Setup {
        step,
        name: name.to_string(),
        detail: format!("{e:?}"),
    }
}

