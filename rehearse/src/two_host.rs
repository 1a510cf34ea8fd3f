//! `rehearse --two-host`: the plant and the controller as two hosts joined by the Zenoh bridge
//! (README, *Across machines*). Host A runs `plant` and a plant-side `bridge` on prefix
//! `<prefix>a`, host B a controller-side `bridge` and `controller run` on prefix `<prefix>b`:
//! nothing crosses by shared memory, every sample goes through Zenoh. The hosts are two
//! network namespaces joined by a veth pair (`netns`: root and `ip` needed, the link can be
//! cut) or two loopback endpoints (`loopback`).
//!
//! The bridges are joined by mutually authenticated TLS, as in a deployment, with a throw-away
//! CA and two certificates made for the run in `DIR/tls` (`bridge gen-certs`); with
//! `--two-host-insecure` by plain TCP (`bridge --insecure`).

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::Command;

use clap::ValueEnum;
use serde_json::{json, Value};
use runtime::netns::{Host, VethPair, ADDR_A, ADDR_B};

use crate::merge::{get, read_json};
use crate::{bad, Fail};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum TwoHost {
    /// Network namespaces where possible (root and `ip`), else loopback.
    Auto,
    /// Two network namespaces joined by a veth pair (needs root).
    Netns,
    /// Two Zenoh endpoints on 127.0.0.1.
    Loopback,
}

/// The bridges' roles, as `rehearse` names their processes and output directories.
pub const PLANT_SIDE: &str = "bridge-plant-side";
pub const CONTROLLER_SIDE: &str = "bridge-controller-side";

/// Where the two halves run.
pub struct Hosts {
    /// `netns` or `loopback`.
    pub layout: &'static str,
    /// `tls` or `tcp-insecure`.
    pub transport: &'static str,
    pub veth: Option<VethPair>,
    /// Zenoh endpoint the plant-side bridge listens on and the controller side connects to.
    pub endpoint: String,
    /// Why `auto` fell back to loopback.
    pub fallback: Option<String>,
}

fn free_loopback_port() -> Result<u16, Fail> {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .map_err(|e| Fail::Failed(format!("--two-host loopback: no free TCP port on 127.0.0.1: {e}")))
}

impl Hosts {
    pub fn new(kind: TwoHost, security: &Security) -> Result<Hosts, Fail> {
        let (scheme, transport) = match security {
            Security::Tls { .. } => ("tls", "tls"),
            Security::Insecure => ("tcp", "tcp-insecure"),
        };
        let netns = || VethPair::create("lmrh").map(|v| Hosts { layout: "netns", transport, veth: Some(v), endpoint: format!("{scheme}/{ADDR_A}:7447"), fallback: None });
        let loopback = |fallback: Option<String>| -> Result<Hosts, Fail> {
            Ok(Hosts { layout: "loopback", transport, veth: None, endpoint: format!("{scheme}/127.0.0.1:{}", free_loopback_port()?), fallback })
        };
        match kind {
            TwoHost::Netns => netns().map_err(|e| bad(format!("--two-host netns: {e} (--two-host loopback runs without namespaces)"))),
            TwoHost::Loopback => loopback(None),
            TwoHost::Auto => match netns() {
                Ok(h) => Ok(h),
                Err(e) => loopback(Some(e)),
            },
        }
    }

    /// Command prefix that runs a program on `host` (empty on loopback).
    pub fn wrapper(&self, host: Host) -> Vec<String> {
        self.veth.as_ref().map_or_else(Vec::new, |v| v.exec_prefix(host))
    }

    pub fn describe(&self) -> String {
        let link = if self.transport == "tls" { "mutually authenticated TLS" } else { "INSECURE plain TCP" };
        match &self.veth {
            Some(v) => format!("network namespaces {} (A, {ADDR_A}) and {} (B, {ADDR_B}) joined by a veth, Zenoh {} ({link})", v.a, v.b, self.endpoint),
            None => format!(
                "two loopback endpoints, Zenoh {} ({link}){}",
                self.endpoint,
                self.fallback.as_ref().map_or(String::new(), |w| format!(" (no namespaces: {w})"))
            ),
        }
    }
}

/// How the two bridges are joined.
pub enum Security {
    /// TLS with the certificates `bridge gen-certs` made in `dir` for loop `name`.
    Tls { dir: PathBuf, name: String },
    /// `--two-host-insecure`: plain TCP.
    Insecure,
}

/// The side's name in `bridge --role` and in gen-certs' file names.
fn side_of(role: &str) -> &'static str {
    if role == PLANT_SIDE {
        "plant-side"
    } else {
        "controller-side"
    }
}

impl Security {
    /// For TLS, a throw-away CA and the two bridges' certificates in `dir` (which must not
    /// exist), made by the bridge binary itself.
    pub fn prepare(bridge: &Path, dir: &Path, name: &str, insecure: bool) -> Result<Security, Fail> {
        if insecure {
            return Ok(Security::Insecure);
        }
        let out = Command::new(bridge)
            .args(["gen-certs", "--name", name, "--days", "2", "--ca-days", "2", "--out"])
            .arg(dir)
            .output()
            .map_err(|e| Fail::Failed(format!("running {} gen-certs: {e}", bridge.display())))?;
        if !out.status.success() {
            return Err(Fail::Failed(format!("bridge gen-certs --out {} failed ({}): {}", dir.display(), out.status, String::from_utf8_lossy(&out.stderr).trim())));
        }
        Ok(Security::Tls { dir: dir.to_path_buf(), name: name.to_string() })
    }

    /// The bridge options of `role`: its certificate and key, the CA, and the other side's
    /// common name; or `--insecure`.
    pub fn args(&self, role: &str) -> Vec<String> {
        match self {
            Security::Insecure => vec!["--insecure".into()],
            Security::Tls { dir, name } => {
                let side = side_of(role);
                let other = if side == "plant-side" { "controller-side" } else { "plant-side" };
                let p = |f: &str| dir.join(f).display().to_string();
                vec![
                    "--tls-ca".into(),
                    p("ca.pem"),
                    "--tls-cert".into(),
                    p(&format!("{side}.pem")),
                    "--tls-key".into(),
                    p(&format!("{side}.key")),
                    "--tls-peer-name".into(),
                    format!("labmate-{name}-{other}"),
                ]
            }
        }
    }
}

/// Arguments of one bridge.
pub fn bridge_args(role: &str, prefix: &str, root: Option<&str>, name: &str, endpoint: &str, lease_ms: u64, out: &Path, security: &Security) -> Vec<String> {
    let dir = if role == PLANT_SIDE { "--listen" } else { "--connect" };
    let mut a: Vec<String> = vec!["--role".into(), side_of(role).into(), "--prefix".into(), prefix.into(), "--name".into(), name.into()];
    if let Some(r) = root {
        a.extend(["--iceoryx2-root".into(), r.into()]);
    }
    a.extend([dir.into(), endpoint.into(), "--lease-ms".into(), lease_ms.to_string(), "--out".into(), out.display().to_string()]);
    a.extend(security.args(role));
    a
}

/// One bridge process: its output directory, and whether the launcher killed it (then it
/// left no summary, and that is expected).
pub struct BridgeRun<'a> {
    pub dir: &'a Path,
    pub killed: bool,
}

/// The bridge figures of one side: every bridge process's summary (a restarted bridge has two).
fn side(runs: &[BridgeRun<'_>]) -> Vec<Value> {
    runs.iter().map(|r| read_json(&r.dir.join("bridge_summary.json")).unwrap_or(Value::Null)).collect()
}

/// The bridge process of a side that carried most of the run (its latencies go to timing.json).
fn main_instance(sums: &[Value]) -> Value {
    sums.iter().max_by_key(|s| s.pointer("/frames/sent").and_then(Value::as_u64).unwrap_or(0)).cloned().unwrap_or(Value::Null)
}

/// The names of the bridge latencies in timing.json and the report: (side, key, label).
pub const BRIDGE_TIMING: [(&str, &str, &str); 7] = [
    ("plant_side", "ingress_us", "A plant->bridge"),
    ("plant_side", "local_to_zenoh_us", "A bridge put"),
    ("plant_side", "remote_round_trip_us", "A beyond host A"),
    ("plant_side", "zenoh_to_local_us", "A zenoh->plant"),
    ("controller_side", "zenoh_to_local_us", "B zenoh->ctl"),
    ("controller_side", "local_turnaround_us", "B controller"),
    ("controller_side", "local_to_zenoh_us", "B bridge put"),
];

/// The `two_host` object of summary.json and the `bridge` object of timing.json.
pub fn merge(hosts: &Hosts, lease_ms: u64, plant_side: &[BridgeRun<'_>], controller_side: &[BridgeRun<'_>], problems: &mut Vec<String>) -> (Value, Value) {
    let (a, b) = (side(plant_side), side(controller_side));
    for (runs, sums) in [(plant_side, &a), (controller_side, &b)] {
        for (r, s) in runs.iter().zip(sums.iter()) {
            if s.is_null() && !r.killed {
                problems.push(format!("{} is missing or not JSON", r.dir.join("bridge_summary.json").display()));
            }
        }
    }
    let (ma, mb) = (main_instance(&a), main_instance(&b));
    let lat = |m: &Value| get(m, "latency");
    let timing = json!({
        "plant_side": lat(&ma),
        "controller_side": lat(&mb),
    });
    let link = |sums: &[Value]| -> Value {
        let total_at = |p: &str| sums.iter().filter_map(|s| s.pointer(p).and_then(Value::as_u64)).sum::<u64>();
        let total = |k: &str| total_at(&format!("/link/{k}"));
        let loss: Vec<Value> = sums.iter().flat_map(|s| s.pointer("/link/loss_detect_ms").and_then(Value::as_array).cloned().unwrap_or_default()).collect();
        json!({
            "remote_bridge_ups": total("remote_bridge_ups"),
            "remote_bridge_downs": total("remote_bridge_downs"),
            "endpoint_creates": total("endpoint_creates"),
            "endpoint_drops": total("endpoint_drops"),
            "loss_detect_ms": loss,
            "frames_sent": sums.iter().filter_map(|s| s.pointer("/frames/sent").and_then(Value::as_u64)).sum::<u64>(),
            "frames_received": sums.iter().filter_map(|s| s.pointer("/frames/received").and_then(Value::as_u64)).sum::<u64>(),
            "frame_gaps": sums.iter().filter_map(|s| s.pointer("/frames/gaps").and_then(Value::as_u64)).sum::<u64>(),
            "refused": {
                "tls_handshakes": total_at("/security/refused/tls_handshakes"),
                "tls_connects": total_at("/security/refused/tls_connects"),
                "wrong_identity": total_at("/security/refused/wrong_identity"),
                "second_peer": total_at("/security/refused/second_peer"),
            },
            "outcomes": sums.iter().map(|s| get(s, "outcome")).collect::<Vec<_>>(),
        })
    };
    let summary = json!({
        "layout": hosts.layout,
        "transport": hosts.transport,
        "endpoint": hosts.endpoint,
        "namespaces": hosts.veth.as_ref().map(|v| json!([v.a, v.b])),
        "fallback": hosts.fallback,
        "lease_ms": lease_ms,
        "plant_side": link(&a),
        "controller_side": link(&b),
        "bridge_summaries": {"plant_side": a, "controller_side": b},
    });
    (summary, timing)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_two_sides_listen_and_connect_on_one_endpoint() {
        let out = Path::new("/tmp/x");
        let tls = Security::Tls { dir: "/tmp/x/tls".into(), name: "n".into() };
        let a = bridge_args(PLANT_SIDE, "pa", None, "n", "tls/127.0.0.1:1", 700, out, &tls);
        let b = bridge_args(CONTROLLER_SIDE, "pb", Some("/run/x"), "n", "tls/127.0.0.1:1", 700, out, &tls);
        let pos = |v: &[String], k: &str| v.iter().position(|x| x == k).map(|i| v[i + 1].clone());
        assert_eq!(pos(&a, "--role").as_deref(), Some("plant-side"));
        assert_eq!(pos(&a, "--listen").as_deref(), Some("tls/127.0.0.1:1"));
        assert_eq!(pos(&b, "--role").as_deref(), Some("controller-side"));
        assert_eq!(pos(&b, "--connect").as_deref(), Some("tls/127.0.0.1:1"));
        // each presents its own certificate and pins the other's name
        assert_eq!(pos(&a, "--tls-cert").as_deref(), Some("/tmp/x/tls/plant-side.pem"));
        assert_eq!(pos(&a, "--tls-peer-name").as_deref(), Some("labmate-n-controller-side"));
        assert_eq!(pos(&b, "--tls-key").as_deref(), Some("/tmp/x/tls/controller-side.key"));
        assert_eq!(pos(&b, "--tls-peer-name").as_deref(), Some("labmate-n-plant-side"));
        let plain = bridge_args(PLANT_SIDE, "pa", None, "n", "tcp/127.0.0.1:1", 700, out, &Security::Insecure);
        assert!(plain.contains(&"--insecure".to_string()) && !plain.iter().any(|x| x.starts_with("--tls")));
        assert_eq!(pos(&b, "--lease-ms").as_deref(), Some("700"));
        assert_eq!(pos(&a, "--name"), pos(&b, "--name"));
        assert_ne!(pos(&a, "--prefix"), pos(&b, "--prefix"));
        // the processes' iceoryx2 root goes to their bridge
        assert_eq!((pos(&a, "--iceoryx2-root"), pos(&b, "--iceoryx2-root").as_deref()), (None, Some("/run/x")));
    }

    #[test]
    fn the_busiest_bridge_instance_gives_the_latencies() {
        let s = [json!({"frames": {"sent": 10}, "latency": {"x": 1}}), json!({"frames": {"sent": 90}, "latency": {"x": 2}})];
        assert_eq!(main_instance(&s)["latency"]["x"], 2);
        assert!(main_instance(&[]).is_null());
    }
}
