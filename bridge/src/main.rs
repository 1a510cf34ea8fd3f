//! `bridge`: forwards the sample contract between the local iceoryx2 prefix and Zenoh, so the
//! plant and the controller can run on two hosts (built with `--features zenoh`).
//!
//! ```text
//! host A: plant --prefix A  <-iceoryx2->  bridge --role plant-side --prefix A --listen tls/ADDR:7447 --tls-...
//!                                                        |  Zenoh over mutually authenticated TLS, peer to peer
//! host B: controller run --prefix B <-iceoryx2-> bridge --role controller-side --prefix B --connect tls/ADDR:7447 --tls-...
//! ```
//!
//! The link is TLS with mutual authentication ([`bridge::tls`]): each bridge presents its
//! certificate, accepts only a peer whose certificate chains to `--tls-ca` and has the common
//! name `--tls-peer-name`, and holds one session at a time; refused peers are counted
//! ([`bridge::refusals`]). Plain TCP only with `--insecure`. `bridge gen-certs` makes the
//! certificates ([`bridge::certs`]).
//!
//! Key expressions under `--key-base` (default `labmate/<--name>`):
//! `<base>/state` and `<base>/torque` carry frames ([`bridge::wire`]); liveliness tokens
//! `<base>/bridge/<role>/<zid>/<contract id>` (while the bridge runs) and
//! `<base>/peer/<plant|controller>/<zid>` (while the bridge's local process is alive) tell each
//! bridge whether the other side is reachable, speaks the same contract, and has its process.
//! A bridge holds its local endpoint (the stand-in for the remote process) only while the
//! remote process is announced, so a lost link, a killed bridge and a dead remote process all
//! look like a dead peer to the local process; when the announcement returns, so does the
//! endpoint, and the loop resumes.
//!
//! Exit codes: [`bridge::exit`]. `DIR/bridge_summary.json` is written at exit,
//! and rewritten every [`forward::CHECKPOINT_EVERY`] while running (`outcome: "running"`) by a writer thread,
//! so a killed bridge leaves its counts up to the last second.
//!
//! The binary's own modules: the command line (`cli`), its validation into [`settings::Settings`]
//! (`settings`), the forwarding loop (`forward`).

// eprintln!/eprint! that never panic on a closed or hung-up standard error (runtime docs)
#[macro_use]
extern crate runtime;

mod cli;
mod forward;
mod settings;

use bridge::local::{ControllerSide, PlantSide, Side};
use bridge::exit::Exit;
use bridge::summary;
use runtime::ipc::init_iceoryx2_logging;
use cli::{Cli, Command, GenCertsArgs};
use forward::run;
use settings::validate;

/// `bridge gen-certs`.
fn gen_certs(a: GenCertsArgs) -> Exit {
    let req = bridge::certs::Request { out: a.out, name: a.name, days: a.days, ca_days: a.ca_days, ca: a.ca_cert.zip(a.ca_key) };
    match bridge::certs::generate(&req) {
        Ok(files) => {
            for (p, mode) in &files {
                println!("bridge: wrote {} ({mode:04o})", p.display());
            }
            let d = req.out.display();
            for side in [Side::PlantSide, Side::ControllerSide] {
                let peer = bridge::certs::common_name(&req.name, side.other());
                println!(
                    "bridge: on the {} host: bridge --role {} --name {} --tls-ca {d}/ca.pem --tls-cert {d}/{}.pem --tls-key {d}/{}.key --tls-peer-name {peer} ...",
                    side.local_process(),
                    side.name(),
                    req.name,
                    side.name(),
                    side.name()
                );
            }
            if req.ca.is_none() {
                println!("bridge: keep {d}/ca.key off both hosts (it signs new certificates: rotation, deploy/two-host/README.md)");
            }
            Exit::Stopped
        }
        Err(e) => {
            eprintln!("bridge: gen-certs: {e}");
            Exit::BadArguments
        }
    }
}

fn main() {
    let mut cli: Cli = runtime::cli::parse_command_line();
    if let Some(Command::GenCerts(a)) = cli.command.take() {
        // what it printed (the files it wrote) could not be written: an I/O failure, unless
        // the reader went away (`runtime::println!`)
        let code = runtime::stdout::exit_code_with_output_written("bridge gen-certs", gen_certs(a).code() as u8);
        std::process::exit(code.into());
    }
    // Zenoh's log output as before, plus the count of refused peers (only Zenoh's log tells)
    bridge::refusals::install("error");
    init_iceoryx2_logging();
    let s = match validate(cli) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("bridge: {e}");
            std::process::exit(Exit::BadArguments.code());
        }
    };
    let out = s.out.clone();
    let (outcome, summary) = match s.side {
        Side::PlantSide => run::<PlantSide>(s),
        Side::ControllerSide => run::<ControllerSide>(s),
    };
    if let Some(sm) = &summary {
        if let Err(e) = summary::write(&out, sm) {
            eprintln!("bridge: writing the summary: {e}");
        }
        let l = &sm.latency;
        eprintln!(
            "bridge: {} ended ({}): sent {} {}, received {} {} (published {}, no endpoint {}), link ups/downs {}/{}, to zenoh p50/p99 {:.0}/{:.0} us, to local p50/p99 {:.0}/{:.0} us, link {}, refused: {} handshakes, {} connects, {} wrong identity, {} second peer",
            sm.role,
            sm.end,
            sm.frames.sent,
            sm.sends,
            sm.frames.received,
            sm.receives,
            sm.frames.published,
            sm.frames.dropped_no_endpoint,
            sm.link.remote_bridge_ups,
            sm.link.remote_bridge_downs,
            l.local_to_zenoh_us.p50,
            l.local_to_zenoh_us.p99,
            l.zenoh_to_local_us.p50,
            l.zenoh_to_local_us.p99,
            sm.security.transport,
            sm.security.refused.tls_handshakes,
            sm.security.refused.tls_connects,
            sm.security.refused.wrong_identity,
            sm.security.refused.second_peer
        );
    }
    if let Some(d) = &outcome.detail {
        let what = if outcome.exit_code == Exit::RefusedPeer.code() { "refusing the peer" } else { "error" };
        eprintln!("bridge: {what}: {d}");
    }
    std::process::exit(outcome.exit_code);
}
