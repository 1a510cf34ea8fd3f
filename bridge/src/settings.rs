//! The validated settings of a bridge run: the link's security, the endpoints, Zenoh's
//! configuration.

use std::path::PathBuf;
use std::time::Duration;


use bridge::local::Side;
use bridge::summary::Security;
use bridge::tls::{self, TlsMaterial};
use shared::contract::CONTRACT_VERSION;
use runtime::ipc::IpcConfig;
use runtime::rt::RtArgs;
use crate::cli::{Cli, PretendTls, RoleArg};

/// An option (or a file it names) that cannot be used; the message names the option. The
/// bridge exits with [`bridge::exit::Exit::BadArguments`] and starts nothing.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub(crate) struct BadOption(String);

impl From<String> for BadOption {
    fn from(message: String) -> Self {
        BadOption(message)
    }
}

impl From<runtime::rt::RtError> for BadOption {
    fn from(e: runtime::rt::RtError) -> Self {
        BadOption(e.to_string())
    }
}

impl From<&str> for BadOption {
    fn from(message: &str) -> Self {
        BadOption(message.to_string())
    }
}

/// Validated settings.
pub(crate) struct Settings {
    pub(crate) side: Side,
    pub(crate) ipc: IpcConfig,
    pub(crate) key_base: String,
    pub(crate) listen: Vec<String>,
    pub(crate) connect: Vec<String>,
    pub(crate) lease_ms: u64,
    pub(crate) reconnect_max_ms: u64,
    pub(crate) presence_interval: Duration,
    pub(crate) out: PathBuf,
    pub(crate) max_runtime_ns: Option<u64>,
    /// `--zenoh-config`: its path and its text, read once (bounded) and parsed by `validate`.
    pub(crate) zenoh_config: Option<(PathBuf, String)>,
    pub(crate) rt: RtArgs,
    pub(crate) contract_version: u32,
    pub(crate) security: LinkSecurity,
}

/// The link's protection, as validated.
pub(crate) enum LinkSecurity {
    Tls { material: TlsMaterial, no_client_certificate: bool },
    Insecure,
}

impl LinkSecurity {
    pub(crate) fn summary(&self) -> Security {
        match self {
            LinkSecurity::Insecure => Security { transport: "tcp-insecure", insecure: true, ..Security::default() },
            LinkSecurity::Tls { material: m, .. } => Security {
                transport: "tls",
                insecure: false,
                own_common_name: m.own.common_name.clone(),
                own_sha256: Some(m.own.sha256.clone()),
                own_not_after: Some(tls::utc(m.own.not_after_unix)),
                peer_name: Some(m.peer_name.clone()),
                ..Security::default()
            },
        }
    }

    /// For the banner.
    pub(crate) fn describe(&self) -> String {
        match self {
            LinkSecurity::Insecure => "link INSECURE plain TCP (--insecure: no encryption, no authentication)".into(),
            LinkSecurity::Tls { material: m, .. } => format!(
                "link TLS (mutual authentication) as {:?} (sha256 {}, valid until {}), accepting only {:?}",
                m.own.common_name.as_deref().unwrap_or(""),
                m.own.sha256,
                tls::utc(m.own.not_after_unix),
                m.peer_name
            ),
        }
    }
}

/// The transports this build has, as endpoint schemes.
pub(crate) const TLS_SCHEME: &str = "tls/";
pub(crate) const TCP_SCHEME: &str = "tcp/";

/// The link's security from the `--tls-*` options and `--insecure`: TLS needs all four,
/// `--insecure` none.
pub(crate) fn link_security(cli: &Cli) -> Result<LinkSecurity, BadOption> {
    let given = [("--tls-ca", cli.tls_ca.is_some()), ("--tls-cert", cli.tls_cert.is_some()), ("--tls-key", cli.tls_key.is_some()), ("--tls-peer-name", cli.tls_peer_name.is_some())];
    if cli.insecure {
        let extra: Vec<&str> = given.iter().filter(|g| g.1).map(|g| g.0).collect();
        if !extra.is_empty() || cli.pretend_tls.is_some() {
            return Err(BadOption::from(format!("--insecure: plain TCP uses no certificates: drop {} or --insecure", if extra.is_empty() { "--pretend-tls".to_string() } else { extra.join(", ") })));
        }
        return Ok(LinkSecurity::Insecure);
    }
    let missing: Vec<&str> = given.iter().filter(|g| !g.1).map(|g| g.0).collect();
    if !missing.is_empty() {
        return Err(BadOption::from(format!(
            "{}: missing. The link is TLS with mutual authentication and needs --tls-ca, --tls-cert, --tls-key and --tls-peer-name (make them with `bridge gen-certs`, see deploy/two-host/README.md), or --insecure for plain TCP without encryption or authentication",
            missing.join(", ")
        )));
    }
    if cli.pretend_tls == Some(PretendTls::NoCertificate) && !cli.listen.is_empty() {
        // Zenoh's enable_mtls is one key for both directions: off, a listener would accept
        // clients without a certificate (the pinned name would still deny them every message)
        return Err(BadOption::from("--pretend-tls no-certificate: only for a bridge that connects, never one that listens"));
    }
    let paths = tls::TlsPaths {
        ca: cli.tls_ca.clone().unwrap_or_default(),
        cert: cli.tls_cert.clone().unwrap_or_default(),
        key: cli.tls_key.clone().unwrap_or_default(),
        peer_name: cli.tls_peer_name.clone().unwrap_or_default(),
    };
    let uses = tls::Uses { listen: !cli.listen.is_empty(), connect: !cli.connect.is_empty() };
    let checks = if cli.pretend_tls.is_some() { tls::OwnChecks::SkipChainAndValidity } else { tls::OwnChecks::Full };
    let material = tls::load(&paths, uses, checks, std::time::SystemTime::now()).map_err(|e| e.to_string())?;
    Ok(LinkSecurity::Tls { material, no_client_certificate: cli.pretend_tls == Some(PretendTls::NoCertificate) })
}

pub(crate) fn validate(cli: Cli) -> Result<Settings, BadOption> {
    let ipc = IpcConfig::new(&cli.prefix).and_then(|c| c.with_root(cli.iceoryx2_root.as_deref())).map_err(|e| e.to_string())?;
    let key_base = match &cli.key_base {
        Some(k) => k.trim_end_matches('/').to_string(),
        None => {
            if cli.name.is_empty() || cli.name.contains('/') {
                return Err(BadOption::from(format!("--name: {:?} must be one non-empty key chunk (no '/')", cli.name)));
            }
            format!("labmate/{}", cli.name)
        }
    };
    if key_base.is_empty() || key_base.contains('*') || key_base.contains('$') || key_base.contains('#') || key_base.contains('?') {
        return Err(BadOption::from(format!("--key-base: {key_base:?} must be a non-empty key expression without wildcards or '$', '#', '?'")));
    }
    zenoh::key_expr::KeyExpr::try_from(format!("{key_base}/state")).map_err(|e| format!("--key-base: {key_base:?} is not a valid key expression: {e}"))?;
    let (scheme, other) = if cli.insecure { (TCP_SCHEME, TLS_SCHEME) } else { (TLS_SCHEME, TCP_SCHEME) };
    for (opt, list) in [("--listen", &cli.listen), ("--connect", &cli.connect)] {
        for e in list.iter() {
            e.parse::<zenoh::config::EndPoint>().map_err(|err| format!("{opt}: {e:?} is not a Zenoh endpoint (e.g. tls/192.0.2.1:7447): {err}"))?;
            let Some(addr) = e.strip_prefix(scheme) else {
                return Err(BadOption::from(match e.strip_prefix(other) {
                    Some(rest) if cli.insecure => format!("{opt}: {e:?}: --insecure is plain TCP: write tcp/{rest}"),
                    Some(rest) => format!("{opt}: {e:?}: plain TCP needs --insecure; the link is TLS: write tls/{rest}"),
                    None => format!("{opt}: {e:?}: this build has the TLS and TCP transports only (tls/ADDR:PORT; tcp/ADDR:PORT with --insecure)"),
                }));
            };
            // Zenoh lets an endpoint's parameters override the link's configuration
            // (`#enable_mtls=false` turned mutual authentication off): none are accepted
            if addr.contains(['?', '#']) {
                return Err(BadOption::from(format!("{opt}: {e:?}: endpoint parameters ('?' or '#') are not accepted: the link's settings are the bridge's ({scheme}ADDR:PORT)")));
            }
            let port_ok = addr.rsplit_once(':').is_some_and(|(host, port)| !host.is_empty() && port.parse::<u16>().is_ok_and(|p| p > 0));
            if !port_ok {
                return Err(BadOption::from(format!("{opt}: {e:?}: expected {scheme}ADDR:PORT with a port in 1..=65535")));
            }
        }
    }
    if cli.listen.is_empty() && cli.connect.is_empty() {
        return Err(BadOption::from("--listen / --connect: give at least one (one bridge listens, the other connects); multicast scouting is off"));
    }
    if !(100..=600_000).contains(&cli.lease_ms) {
        return Err(BadOption::from(format!("--lease-ms: {} must be in 100..=600000", cli.lease_ms)));
    }
    if !(50..=600_000).contains(&cli.reconnect_max_ms) {
        return Err(BadOption::from(format!("--reconnect-max-ms: {} must be in 50..=600000", cli.reconnect_max_ms)));
    }
    if !(1..=10_000).contains(&cli.presence_interval_ms) {
        return Err(BadOption::from(format!("--presence-interval-ms: {} must be in 1..=10000", cli.presence_interval_ms)));
    }
    if !cli.max_runtime_s.is_finite() || cli.max_runtime_s < 0.0 {
        return Err(BadOption::from(format!("--max-runtime-s: {} must be >= 0", cli.max_runtime_s)));
    }
    cli.rt.validate()?;
    // last: the checks that read files
    let zenoh_config = match &cli.zenoh_config {
        Some(p) => Some((p.clone(), read_zenoh_config(p)?)),
        None => None,
    };
    let security = link_security(&cli)?;
    Ok(Settings {
        side: match cli.role {
            Some(RoleArg::PlantSide) => Side::PlantSide,
            Some(RoleArg::ControllerSide) | None => Side::ControllerSide,
        },
        ipc,
        key_base,
        listen: cli.listen,
        connect: cli.connect,
        lease_ms: cli.lease_ms,
        reconnect_max_ms: cli.reconnect_max_ms,
        presence_interval: Duration::from_millis(cli.presence_interval_ms),
        out: cli.out,
        max_runtime_ns: (cli.max_runtime_s > 0.0).then_some((cli.max_runtime_s * 1e9) as u64),
        zenoh_config,
        rt: cli.rt,
        contract_version: cli.pretend_contract_version.unwrap_or(CONTRACT_VERSION),
        security,
    })
}

/// Reads `--zenoh-config` like every other input file (a regular file of at most 1 MiB, a
/// FIFO or device refused at once) and parses it, so that a bad file is refused before
/// anything starts. JSON5 only (`.json5`, `.json` or no extension).
fn read_zenoh_config(path: &std::path::Path) -> Result<String, BadOption> {
    let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase());
    if !matches!(ext.as_deref(), None | Some("json5") | Some("json")) {
        return Err(BadOption::from(format!("--zenoh-config {}: give a JSON5 file (.json5 or .json)", path.display())));
    }
    let text = runtime::files::read_bounded("--zenoh-config", path, runtime::files::MAX_CONFIG_BYTES).map_err(|e| e.to_string())?;
    parse_zenoh_config(path, &text)?;
    Ok(text)
}

fn parse_zenoh_config(path: &std::path::Path, text: &str) -> Result<zenoh::Config, BadOption> {
    zenoh::Config::from_json5(text).map_err(|e| {
        // Zenoh's parse errors can quote the input: a line of it, not the whole file
        let mut why = e.to_string();
        if why.len() > 300 {
            let mut end = 300;
            while !why.is_char_boundary(end) {
                end -= 1;
            }
            why.truncate(end);
            why.push_str("...");
        }
        BadOption::from(format!("--zenoh-config {}: {why}", path.display()))
    })
}

pub(crate) fn json_list(v: &[String]) -> String {
    serde_json::to_string(v).expect("strings serialise")
}

pub(crate) fn zenoh_config(s: &Settings) -> Result<zenoh::Config, BadOption> {
    let mut c = match &s.zenoh_config {
        Some((p, text)) => parse_zenoh_config(p, text)?,
        None => zenoh::Config::default(),
    };
    let init = (s.reconnect_max_ms / 4).clamp(50, 500);
    let settings: [(&str, String); 9] = [
        ("mode", "\"peer\"".into()),
        ("scouting/multicast/enabled", "false".into()),
        ("scouting/gossip/enabled", "false".into()),
        ("listen/endpoints", json_list(&s.listen)),
        ("connect/endpoints", json_list(&s.connect)),
        ("connect/retry", format!("{{\"period_init_ms\": {init}, \"period_max_ms\": {}, \"period_increase_factor\": 2}}", s.reconnect_max_ms)),
        ("transport/link/tx/lease", s.lease_ms.to_string()),
        ("transport/link/tx/keep_alive", "4".into()),
        ("open/return_conditions/connect_scouted", "false".into()),
    ];
    let link = match &s.security {
        LinkSecurity::Tls { material, no_client_certificate } => tls::Link::Tls { material, key_base: &s.key_base, no_client_certificate: *no_client_certificate },
        LinkSecurity::Insecure => tls::Link::Insecure,
    };
    for (k, v) in settings.into_iter().chain(tls::zenoh_settings(&link)) {
        // the values of the TLS keys are the certificates and the key: never in a message
        c.insert_json5(k, &v).map_err(|e| format!("zenoh configuration {k}: {e}"))?;
    }
    Ok(c)
}
