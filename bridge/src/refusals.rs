//! Counting the peers Zenoh refused.
//!
//! Zenoh 1.10 has no API that reports a refused TLS handshake, a refused session or a peer
//! denied by its access control: they happen inside its link and transport layers, which only
//! log them. So the bridge installs its own `tracing` subscriber (the one
//! `zenoh::init_log_from_env_or` would have installed, plus a layer that sees only the few
//! log events below) and counts those events. What is counted, by which event:
//!
//! | count | Zenoh's event (target, level, message) |
//! | --- | --- |
//! | `tls_handshakes` | `zenoh_link_tls::unicast` WARN from the listener's accept loop: a TLS handshake that failed (no client certificate, another CA, expired, not TLS at all, handshake timeout) |
//! | `tls_connects` | `zenoh::net::runtime::orchestrator` DEBUG "Unable to connect to configured peer" with a certificate or TLS-alert error: this bridge's connection attempt was refused in the handshake, by it or by the far end |
//! | `wrong_identity` | `zenoh::net::routing::interceptor::access_control` INFO "did not match any configured ACL subject": a session whose peer certificate (valid, from the CA) has another common name than `--tls-peer-name`; every message to and from it is denied |
//! | `second_peer` | `zenoh_transport::unicast::manager` TRACE "Max transports reached": a session refused because one is attached |
//!
//! This depends on Zenoh's log messages, which can change with a Zenoh upgrade: the process
//! tests (`bridge/tests/two_hosts.rs`) fail if one of these counts stops counting.

use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use tracing::field::{Field, Visit};
use tracing::{Event, Level, Subscriber};
use tracing_subscriber::filter::{EnvFilter, Targets};
use tracing_subscriber::layer::{Context, Layer, SubscriberExt};
use tracing_subscriber::util::SubscriberInitExt;

use crate::summary::RefusalCounts;

/// What a counted event means.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    TlsHandshake,
    TlsConnect,
    WrongIdentity,
    SecondPeer,
}

const TLS_LINK: &str = "zenoh_link_tls::unicast";
const ORCHESTRATOR: &str = "zenoh::net::runtime::orchestrator";
const ACCESS_CONTROL: &str = "zenoh::net::routing::interceptor::access_control";
const UNICAST_MANAGER: &str = "zenoh_transport::unicast::manager";

/// The refusal an event of Zenoh's stands for, if any.
pub fn classify(target: &str, level: Level, message: &str) -> Option<Refusal> {
    match (target, level) {
        // the accept loop's warning; the link's other warnings are socket options
        (TLS_LINK, Level::WARN) if !message.starts_with("Unable to set") => Some(Refusal::TlsHandshake),
        (ORCHESTRATOR, Level::DEBUG) if message.starts_with("Unable to connect to configured peer") => {
            let m = message.to_ascii_lowercase();
            (m.contains("certificate") || m.contains("alert") || m.contains("handshake")).then_some(Refusal::TlsConnect)
        }
        (ACCESS_CONTROL, Level::INFO) if message.contains("did not match any configured ACL subject") => Some(Refusal::WrongIdentity),
        (UNICAST_MANAGER, Level::TRACE) if message.starts_with("Max transports reached") => Some(Refusal::SecondPeer),
        _ => None,
    }
}

/// The events [`classify`] looks at, and no others (so no other trace event is formatted).
fn counted_events() -> Targets {
    Targets::new()
        .with_target(TLS_LINK, Level::WARN)
        .with_target(ORCHESTRATOR, Level::DEBUG)
        .with_target(ACCESS_CONTROL, Level::INFO)
        .with_target(UNICAST_MANAGER, Level::TRACE)
}

/// Counts of this process, and the last refusal's text.
struct Log {
    counts: [AtomicU64; 4],
    last: Mutex<Option<String>>,
}

static LOG: Log = Log { counts: [AtomicU64::new(0), AtomicU64::new(0), AtomicU64::new(0), AtomicU64::new(0)], last: Mutex::new(None) };

/// Refusals printed to stderr per kind before only every 100th is (a peer retrying every
/// second must not flood the journal).
const PRINT_FIRST: u64 = 10;

/// Zenoh's message without what is for Zenoh's developers: the source location its errors
/// carry (` at /path/file.rs:123.`) and the accept loop's hint about file limits.
fn readable(message: &str) -> String {
    let mut m = message.split(". Hint:").next().unwrap_or(message).to_string();
    while let Some(i) = m.find(" at /") {
        let end = m[i..].find(".rs:").map(|j| i + j + 4).map(|j| j + m[j..].find(|c: char| !c.is_ascii_digit()).unwrap_or(m.len() - j));
        match end {
            // with the full stop Zenoh's error puts after its location
            Some(e) => m.replace_range(i..e + usize::from(m[e..].starts_with('.')), ""),
            None => break,
        }
    }
    m.trim().trim_end_matches('.').to_string()
}

/// The word after `after` in `m`.
fn word_after<'a>(m: &'a str, after: &str) -> &'a str {
    m.split_once(after).and_then(|(_, r)| r.split_whitespace().next()).unwrap_or("?").trim_end_matches('.')
}

fn describe(kind: Refusal, message: &str) -> String {
    let m = readable(message);
    let m = m.as_str();
    match kind {
        Refusal::TlsHandshake => format!("refused a TLS handshake: {m}"),
        Refusal::TlsConnect => format!("the TLS handshake with the far end failed: {m}"),
        Refusal::WrongIdentity => {
            let zid = m.split_whitespace().next().unwrap_or("?");
            format!("refused peer {zid}: its certificate is from the CA but not --tls-peer-name's; every message to and from it is denied")
        }
        Refusal::SecondPeer => format!("refused a second peer {}: one session at a time", word_after(m, "with peer: ")),
    }
}

fn record(kind: Refusal, message: &str) {
    let n = LOG.counts[kind as usize].fetch_add(1, Ordering::Relaxed) + 1;
    let text = describe(kind, message);
    if n <= PRINT_FIRST || n.is_multiple_of(100) {
        eprintln!("bridge: {text} ({n} so far)");
    }
    if let Ok(mut last) = LOG.last.lock() {
        *last = Some(text);
    }
}

/// The counts so far, and the last refusal's text.
pub fn snapshot() -> (RefusalCounts, Option<String>) {
    let c = |k: Refusal| LOG.counts[k as usize].load(Ordering::Relaxed);
    let counts = RefusalCounts {
        tls_handshakes: c(Refusal::TlsHandshake),
        tls_connects: c(Refusal::TlsConnect),
        wrong_identity: c(Refusal::WrongIdentity),
        second_peer: c(Refusal::SecondPeer),
    };
    (counts, LOG.last.lock().ok().and_then(|l| l.clone()))
}

struct Message(String);

impl Visit for Message {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            let _ = write!(self.0, "{value:?}");
        }
    }
}

struct Counter;

impl<S: Subscriber> Layer<S> for Counter {
    fn on_event(&self, event: &Event<'_>, _: Context<'_, S>) {
        let meta = event.metadata();
        let mut m = Message(String::new());
        event.record(&mut m);
        if let Some(kind) = classify(meta.target(), *meta.level(), &m.0) {
            record(kind, &m.0);
        }
    }
}

/// Installs the process's log subscriber: Zenoh's usual output (`RUST_LOG`, else `fallback`,
/// e.g. "error") and the refusal counter. Once per process.
pub fn install(fallback: &str) {
    let env = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(fallback));
    let fmt = tracing_subscriber::fmt::layer().with_thread_ids(true).with_thread_names(true).with_target(true).with_filter(env);
    let _ = tracing_subscriber::registry().with(fmt).with(Counter.with_filter(counted_events())).try_init();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_refusals_are_told_from_zenohs_other_events() {
        let cases = [
            (TLS_LINK, Level::WARN, "invalid peer certificate: UnknownIssuer. Hint: increase the system open file limit.", Some(Refusal::TlsHandshake)),
            (TLS_LINK, Level::WARN, "Unable to set NODEALY option on TLS link a => b: x", None),
            (TLS_LINK, Level::DEBUG, "Accepted TLS connection on ...", None),
            (
                ORCHESTRATOR,
                Level::DEBUG,
                "Unable to connect to configured peer tls/10.0.0.1:7447! Can not create a new TLS link bound to IpAddress(10.0.0.1): invalid peer certificate: UnknownIssuer. Retry in 1s.",
                Some(Refusal::TlsConnect),
            ),
            (ORCHESTRATOR, Level::DEBUG, "Unable to connect to configured peer tls/10.0.0.1:7447! Can not create a new TLS link bound to x: Connection refused (os error 111). Retry in 1s.", None),
            (ACCESS_CONTROL, Level::INFO, "abc did not match any configured ACL subject. Default permission `Deny` will be applied on all messages", Some(Refusal::WrongIdentity)),
            (UNICAST_MANAGER, Level::TRACE, "Max transports reached (1). Denying new transport with peer: abc", Some(Refusal::SecondPeer)),
            (UNICAST_MANAGER, Level::TRACE, "Accepting link... x", None),
        ];
        for (target, level, msg, want) in cases {
            assert_eq!(classify(target, level, msg), want, "{target} {level} {msg}");
        }
    }

    #[test]
    fn a_refusal_reads_without_zenohs_file_limit_hint() {
        let d = describe(Refusal::TlsHandshake, "peer sent no certificates. Hint: increase the system open file limit.");
        assert_eq!(d, "refused a TLS handshake: peer sent no certificates");
        let second = describe(Refusal::SecondPeer, "Max transports reached (1). Denying new transport with peer: 1f2e at /root/.cargo/x/manager.rs:629.");
        assert_eq!(second, "refused a second peer 1f2e: one session at a time");
        let connect = describe(
            Refusal::TlsConnect,
            "Unable to connect to configured peer tls/10.0.0.1:7447! Can not create a new TLS link bound to x: invalid peer certificate: UnknownIssuer at /root/.cargo/y/unicast.rs:378.. Retry in 1s.",
        );
        assert_eq!(connect, "the TLS handshake with the far end failed: Unable to connect to configured peer tls/10.0.0.1:7447! Can not create a new TLS link bound to x: invalid peer certificate: UnknownIssuer. Retry in 1s");
        assert!(describe(Refusal::WrongIdentity, "1f2e did not match any configured ACL subject.").contains("peer 1f2e"));
    }
}
