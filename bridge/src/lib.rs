//! Across machines: the sample contract of `shared::contract` forwarded between a local
//! iceoryx2 prefix and Zenoh, so the plant (or a real rig) and the controller can run on two
//! hosts with the `plant` and `controller` binaries unchanged.
//!
//! This library holds what does not need Zenoh and is always built and tested: the frame
//! format ([`wire`]), the local side (endpoint held on behalf of the remote process, local
//! presence, multiplexed waiting: [`local`]) and the summary written at exit ([`summary`]).
//! The `bridge` binary (cargo feature `zenoh`) adds the network half, and with it the link's
//! security: the TLS material and its checks ([`tls`]), certificate generation ([`certs`]) and
//! the count of refused peers ([`refusals`]).
// eprintln!/eprint! that never panic on a closed or hung-up standard error (runtime docs);
// only the network half writes to standard error
#[cfg(feature = "zenoh")]
#[macro_use]
extern crate runtime;

#[cfg(feature = "zenoh")]
pub mod certs;
pub mod exit;
pub mod local;
#[cfg(feature = "zenoh")]
pub mod refusals;
pub mod summary;
#[cfg(feature = "zenoh")]
pub mod tls;
pub mod wire;
