//! The command line of `bridge`.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};

use shared::contract::DEFAULT_PREFIX;
use runtime::rt::RtArgs;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum RoleArg {
    /// On the plant's host: local state -> Zenoh, Zenoh torque -> local (stands in for the controller).
    PlantSide,
    /// On the controller's host: Zenoh state -> local (stands in for the plant), local torque -> Zenoh.
    ControllerSide,
}

/// Testing only: how a rogue peer of the tests presents itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum PretendTls {
    /// Connect over TLS without presenting a certificate.
    NoCertificate,
    /// Present the given certificate even if it is expired or from another CA.
    AnyCertificate,
}

#[derive(Debug, Parser)]
#[command(
    name = "bridge",
    version,
    about = "Forward the labmate sample contract between a local iceoryx2 prefix and Zenoh (peer to peer, mutually authenticated TLS)",
    after_help = runtime::cli::EXIT_CODES,
    args_conflicts_with_subcommands = true,
    subcommand_negates_reqs = true
)]
pub(crate) struct Cli {
    #[command(subcommand)]
    pub(crate) command: Option<Command>,
    /// Which half of the two-host layout this is.
    #[arg(long, value_enum, required = true)]
    pub(crate) role: Option<RoleArg>,
    /// Local iceoryx2 prefix (the one the local plant or controller uses).
    #[arg(long, default_value = DEFAULT_PREFIX)]
    pub(crate) prefix: String,
    /// Local iceoryx2 root directory (the one the local plant or controller uses; default
    /// /tmp/iceoryx2-u<uid>).
    #[arg(long, value_name = "DIR")]
    pub(crate) iceoryx2_root: Option<PathBuf>,
    /// Name of the loop on the network: keys live under `labmate/<NAME>`.
    #[arg(long, default_value = "default")]
    pub(crate) name: String,
    /// Key expression prefix instead of `labmate/<NAME>` (no wildcards).
    #[arg(long)]
    pub(crate) key_base: Option<String>,
    /// Zenoh endpoint to listen on, e.g. `tls/192.0.2.1:7447` (`tcp/...` with --insecure;
    /// repeatable).
    #[arg(long)]
    pub(crate) listen: Vec<String>,
    /// Zenoh endpoint of the other bridge, e.g. `tls/192.0.2.1:7447` (`tcp/...` with
    /// --insecure; repeatable; retried until it answers, and again after the link is lost).
    #[arg(long)]
    pub(crate) connect: Vec<String>,
    /// PEM file of the CA (one or more certificates) the other bridge's certificate must chain
    /// to; `bridge gen-certs` makes one per loop.
    #[arg(long, value_name = "FILE")]
    pub(crate) tls_ca: Option<PathBuf>,
    /// PEM file of this bridge's certificate (and chain), signed by a CA of --tls-ca.
    #[arg(long, value_name = "FILE")]
    pub(crate) tls_cert: Option<PathBuf>,
    /// PEM file of this bridge's private key; must not be readable by group or others (0600).
    #[arg(long, value_name = "FILE")]
    pub(crate) tls_key: Option<PathBuf>,
    /// The subject common name the other bridge's certificate must have: the one peer this
    /// bridge accepts (gen-certs names them labmate-<name>-plant-side / -controller-side).
    #[arg(long, value_name = "CN")]
    pub(crate) tls_peer_name: Option<String>,
    /// Plain TCP instead of TLS: no encryption and no authentication; anything that reaches the
    /// port can be the peer, read every sample and send torques. Endpoints are `tcp/...`.
    #[arg(long)]
    pub(crate) insecure: bool,
    /// Zenoh link lease, ms: a silent link is declared lost after this long (keep-alives go
    /// out every lease/4). Bounds how long a cut cable goes unnoticed.
    #[arg(long, default_value_t = 1000)]
    pub(crate) lease_ms: u64,
    /// Longest pause between reconnection attempts to `--connect` endpoints, ms.
    #[arg(long, default_value_t = 1000)]
    pub(crate) reconnect_max_ms: u64,
    /// How often the local process's presence is checked, ms.
    #[arg(long, default_value_t = 20)]
    pub(crate) presence_interval_ms: u64,
    /// Output directory of `bridge_summary.json`.
    #[arg(long, default_value = "out/bridge")]
    pub(crate) out: PathBuf,
    /// Stop by itself after this many seconds (0: run until SIGINT/SIGTERM/SIGHUP).
    #[arg(long, default_value_t = 0.0)]
    pub(crate) max_runtime_s: f64,
    /// A Zenoh JSON5 configuration file (.json5 or .json, at most 1 MiB) applied first (the
    /// options above override its keys).
    #[arg(long)]
    pub(crate) zenoh_config: Option<PathBuf>,
    #[command(flatten)]
    pub(crate) rt: RtArgs,
    /// Testing only: announce and send this contract version instead of the built one.
    #[arg(long, hide = true)]
    pub(crate) pretend_contract_version: Option<u32>,
    /// Testing only: act as a rogue TLS peer (see [`PretendTls`]).
    #[arg(long, hide = true, value_enum)]
    pub(crate) pretend_tls: Option<PretendTls>,
}

#[derive(Debug, Subcommand)]
pub(crate) enum Command {
    /// Make a CA for one loop and the two bridges' certificates and keys (ECDSA P-256):
    /// DIR/ca.pem, ca.key, plant-side.pem, plant-side.key, controller-side.pem,
    /// controller-side.key. Never overwrites; keys are written 0600.
    #[command(after_help = runtime::cli::EXIT_CODES)]
    GenCerts(GenCertsArgs),
}

#[derive(Debug, Args)]
pub(crate) struct GenCertsArgs {
    /// Directory to write into (created 0700 if missing; none of the files may exist).
    #[arg(long, value_name = "DIR")]
    pub(crate) out: PathBuf,
    /// The loop's name (the bridges' --name): the certificates are
    /// labmate-<NAME>-plant-side and labmate-<NAME>-controller-side.
    #[arg(long, default_value = "default")]
    pub(crate) name: String,
    /// Validity of the two bridge certificates, days.
    #[arg(long, default_value_t = 365)]
    pub(crate) days: u32,
    /// Validity of a new CA, days.
    #[arg(long, default_value_t = 3650)]
    pub(crate) ca_days: u32,
    /// Sign with this existing CA certificate (rotation) instead of making a new CA; needs
    /// --ca-key.
    #[arg(long, value_name = "FILE", requires = "ca_key")]
    pub(crate) ca_cert: Option<PathBuf>,
    /// The existing CA's private key (0600).
    #[arg(long, value_name = "FILE", requires = "ca_cert")]
    pub(crate) ca_key: Option<PathBuf>,
}
