//! `bridge_summary.json`: what one bridge forwarded, how the link behaved, and its own
//! forwarding latencies (all measured on this host's `CLOCK_MONOTONIC`; nothing here compares
//! the two hosts' clocks).

use std::path::{Path, PathBuf};

use serde::Serialize;
use shared::timing::LatencyStats;

/// Frames and samples, by direction. `out` = read locally and sent, `in` = received and
/// published locally.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct FrameCounts {
    /// Local samples sent to the network (`state` on the plant side, `torque` on the
    /// controller side).
    pub sent: u64,
    /// Puts that Zenoh refused (the sample is lost; the local process sees a late answer).
    pub put_errors: u64,
    /// Frames received from the network that passed the header check.
    pub received: u64,
    /// Of those, published on the local prefix.
    pub published: u64,
    /// Received while no local endpoint was held (remote peer not announced yet or gone).
    pub dropped_no_endpoint: u64,
    /// Frames missing by the sender's frame counter (lost or dropped under congestion).
    pub gaps: u64,
    /// Frames refused by the header check (the first one ends the bridge: refused peer).
    pub refused: u64,
    /// Local samples the endpoint skipped because a newer one was pending.
    pub local_superseded: u64,
}

/// Presence and link events.
#[derive(Debug, Clone, Default, Serialize)]
pub struct LinkCounts {
    /// The remote bridge appeared (first connection and every reconnection).
    pub remote_bridge_ups: u64,
    /// The remote bridge disappeared: its process ended or the link was lost (lease expired).
    pub remote_bridge_downs: u64,
    /// The remote process was announced present / withdrawn.
    pub remote_peer_ups: u64,
    pub remote_peer_downs: u64,
    /// The local process appeared / disappeared (node registry of the prefix).
    pub local_peer_ups: u64,
    pub local_peer_downs: u64,
    /// Endpoints created / dropped on the local prefix on behalf of the remote process.
    pub endpoint_creates: u64,
    pub endpoint_drops: u64,
    /// For each loss of the remote bridge while frames were flowing: time from the last frame
    /// received to the loss being reported, ms (how long a cut link went unnoticed).
    pub loss_detect_ms: Vec<f64>,
    /// Other bridges of our own role seen on the same key base (a misconfiguration).
    pub same_role_conflicts: u64,
}

/// The silence before a loss of the remote bridge is reported: the time from the last frame
/// of that connection. A loss with no frame since the previous loss or since start (a
/// reconnection that was replaced before frames flowed again) measures no detection time: the
/// silence then includes the earlier outage.
#[derive(Debug, Clone, Copy, Default)]
pub struct LossClock {
    last_frame_ns: Option<u64>,
}

impl LossClock {
    /// A frame from the remote bridge arrived at `rx_ns`.
    pub fn frame(&mut self, rx_ns: u64) {
        self.last_frame_ns = Some(rx_ns);
    }

    /// The remote bridge was reported lost at `now_ns`: ms since the last frame of this
    /// connection, if one came. The next loss counts from the next frame.
    pub fn lost(&mut self, now_ns: u64) -> Option<f64> {
        self.last_frame_ns.take().map(|t| now_ns.saturating_sub(t) as f64 / 1e6)
    }
}

/// The bridge's own latencies, microseconds.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Latencies {
    /// Local process's publish stamp -> the bridge took the sample (the iceoryx2 hop).
    pub ingress_us: LatencyStats,
    /// The bridge took a local sample -> its Zenoh put returned.
    pub local_to_zenoh_us: LatencyStats,
    /// A frame arrived from Zenoh -> published on the local prefix.
    pub zenoh_to_local_us: LatencyStats,
    /// Plant side: state put to Zenoh -> the torque answering it arrived from Zenoh. The part
    /// of the plant's round trip beyond this host (network both ways, the remote bridge, the
    /// controller).
    pub remote_round_trip_us: Option<LatencyStats>,
    /// Controller side: state published locally -> the torque answering it taken locally
    /// (the controller's turnaround incl. both iceoryx2 hops).
    pub local_turnaround_us: Option<LatencyStats>,
}

/// Peers refused, by reason (see `bridge::refusals` for how each is observed).
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq, Eq)]
pub struct RefusalCounts {
    /// TLS handshakes this bridge's listener refused: no client certificate, one from another
    /// CA, expired, not TLS, or a handshake timeout.
    pub tls_handshakes: u64,
    /// Connection attempts of this bridge that failed in the TLS handshake (the far end's
    /// certificate was refused, or it refused ours); one per retry.
    pub tls_connects: u64,
    /// Sessions with a peer whose certificate is from the CA but whose common name is not
    /// `--tls-peer-name`: every message to and from it was denied.
    pub wrong_identity: u64,
    /// Sessions refused because one was attached (one peer at a time).
    pub second_peer: u64,
}

/// How the link was secured, and what it refused.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Security {
    /// `tls` (mutually authenticated) or `tcp-insecure` (`--insecure`: no encryption, no
    /// authentication).
    pub transport: &'static str,
    pub insecure: bool,
    /// This bridge's certificate: subject common name, SHA-256 fingerprint, end of validity.
    pub own_common_name: Option<String>,
    pub own_sha256: Option<String>,
    pub own_not_after: Option<String>,
    /// The common name the peer's certificate must have.
    pub peer_name: Option<String>,
    pub refused: RefusalCounts,
    /// The last refusal, as printed.
    pub last_refusal: Option<String>,
}

/// The whole summary.
#[derive(Debug, Clone, Serialize)]
pub struct BridgeSummary {
    pub role: &'static str,
    pub prefix: String,
    pub key_base: String,
    pub zenoh_id: String,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    pub lease_ms: u64,
    pub contract_id: String,
    /// `stopped` (SIGINT/SIGTERM/SIGHUP), `max_runtime`, `refused_peer`, `failed`; `running` in a
    /// checkpoint written during the run (what a killed bridge leaves behind). The key is
    /// `outcome`: `end` is a jq keyword.
    #[serde(rename = "outcome")]
    pub end: String,
    #[serde(rename = "outcome_detail")]
    pub end_detail: Option<String>,
    /// The process's exit code; -1 in a checkpoint.
    pub exit_code: i32,
    pub runtime_s: f64,
    /// Payload sent / received (`state` or `torque`).
    pub sends: &'static str,
    pub receives: &'static str,
    pub frames: FrameCounts,
    pub link: LinkCounts,
    pub latency: Latencies,
    pub security: Security,
}

/// Where the summary of a bridge with output directory `dir` goes.
pub fn path(dir: &Path) -> PathBuf {
    dir.join("bridge_summary.json")
}

/// The summary as written to the file.
pub fn render(s: &BridgeSummary) -> String {
    shared::records::json_text(s).expect("the summary is plain data")
}

/// Writes `dir/bridge_summary.json` atomically (temporary file, then rename).
pub fn write(dir: &Path, s: &BridgeSummary) -> Result<(), runtime::files::ReplaceError> {
    std::fs::create_dir_all(dir).map_err(|source| runtime::files::ReplaceError { path: dir.to_path_buf(), source })?;
    runtime::files::replace_file(&path(dir), &render(s))
}

#[cfg(test)]
mod tests {
    use super::LossClock;

    #[test]
    fn a_loss_measures_the_silence_since_the_last_frame_of_its_own_connection() {
        let mut c = LossClock::default();
        assert_eq!(c.lost(5_000_000_000), None, "no frame yet: nothing to measure");
        c.frame(1_000_000_000);
        c.frame(2_000_000_000);
        assert_eq!(c.lost(3_002_000_000), Some(1002.0));
        // a reconnection replaced before any frame: its loss is not a detection time
        assert_eq!(c.lost(6_224_000_000), None);
        c.frame(7_000_000_000);
        assert_eq!(c.lost(7_040_000_000), Some(40.0));
    }
}
