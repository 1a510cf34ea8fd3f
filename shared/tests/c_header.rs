//! The C header `shared/include/labmate_contract.h` against the Rust definitions: a C program
//! (`contract_layout.c`) compiled with the system's `cc` prints every size, offset and constant
//! of the header; each must equal the Rust value, and both sides must list the same keys (a
//! field or constant added on one side only fails too).

use std::collections::BTreeMap;
use std::mem::{align_of, offset_of, size_of, size_of_val};
use std::path::Path;
use std::process::Command;

use shared::contract::{qos, service_suffix, state_flags, torque_flags, verdict, StateSample, TorqueSample, *};

/// The Rust side of every line `contract_layout.c` prints.
fn rust_table() -> BTreeMap<String, String> {
    let mut t = BTreeMap::new();
    let mut num = |k: &str, v: u64| {
        t.insert(k.to_string(), v.to_string());
    };
    let s = StateSample::new(1, 0, 0.0, [0.0; 5], 0);
    macro_rules! field {
        ($num:ident, $T:ident, $v:ident, $($f:ident),+) => {$(
            $num(concat!(stringify!($T), ".", stringify!($f), ".offset"), offset_of!($T, $f) as u64);
            $num(concat!(stringify!($T), ".", stringify!($f), ".size"), size_of_val(&$v.$f) as u64);
        )+};
    }
    num("StateSample.size", size_of::<StateSample>() as u64);
    num("StateSample.align", align_of::<StateSample>() as u64);
    field!(num, StateSample, s, seq, plant_run_id, plant_time_s, send_mono_ns, z, flags, contract_version);
    let q = TorqueSample::answering(&s, 1, [0.0; 2], 0);
    num("TorqueSample.size", size_of::<TorqueSample>() as u64);
    num("TorqueSample.align", align_of::<TorqueSample>() as u64);
    field!(num, TorqueSample, q, answers_seq, plant_run_id, controller_run_id, u, gamma, solve_ns, step_ns, recv_mono_ns, send_mono_ns, verdict, flags, contract_version, _reserved);

    let constants: [(&str, u64); 38] = [
        ("LABMATE_CONTRACT_VERSION", CONTRACT_VERSION as u64),
        ("LABMATE_MAX_PREFIX_LEN", MAX_PREFIX_LEN as u64),
        ("LABMATE_STATE_HISTORY", qos::STATE_HISTORY as u64),
        ("LABMATE_TORQUE_HISTORY", qos::TORQUE_HISTORY as u64),
        ("LABMATE_SUBSCRIBER_BUFFER", qos::SUBSCRIBER_BUFFER as u64),
        ("LABMATE_SUBSCRIBER_MAX_BORROWED", qos::SUBSCRIBER_MAX_BORROWED as u64),
        ("LABMATE_MAX_PUBLISHERS", qos::MAX_PUBLISHERS as u64),
        ("LABMATE_MAX_SUBSCRIBERS", qos::MAX_SUBSCRIBERS as u64),
        ("LABMATE_SAFE_OVERFLOW", qos::SAFE_OVERFLOW as u64),
        ("LABMATE_MAX_EVENT_PORTS", qos::MAX_EVENT_PORTS as u64),
        ("LABMATE_PUBSUB_MAX_NODES", qos::PUBSUB_MAX_NODES as u64),
        ("LABMATE_EVENT_MAX_NODES", qos::EVENT_MAX_NODES as u64),
        ("LABMATE_EV_DATA", qos::EV_DATA as u64),
        ("LABMATE_EV_PEER_JOINED", qos::EV_PEER_JOINED as u64),
        ("LABMATE_EV_PEER_LEFT", qos::EV_PEER_LEFT as u64),
        ("LABMATE_EV_PEER_DEAD", qos::EV_PEER_DEAD as u64),
        ("LABMATE_STATE_HOLD_APPLIED", state_flags::HOLD_APPLIED as u64),
        ("LABMATE_STATE_SAFE_STATE", state_flags::SAFE_STATE as u64),
        ("LABMATE_STATE_FINAL", state_flags::FINAL as u64),
        ("LABMATE_STATE_OVERRUN", state_flags::OVERRUN as u64),
        ("LABMATE_STATE_LOCKSTEP", state_flags::LOCKSTEP as u64),
        ("LABMATE_STATE_ABORTED", state_flags::ABORTED as u64),
        ("LABMATE_STATE_FLAGS_KNOWN", state_flags::KNOWN as u64),
        ("LABMATE_TORQUE_FINAL", torque_flags::FINAL as u64),
        ("LABMATE_TORQUE_SATURATED", torque_flags::SATURATED as u64),
        ("LABMATE_TORQUE_RESYNC", torque_flags::RESYNC as u64),
        ("LABMATE_TORQUE_SAFE_COMMAND", torque_flags::SAFE_COMMAND as u64),
        ("LABMATE_TORQUE_FLAGS_KNOWN", torque_flags::KNOWN as u64),
        ("LABMATE_VERDICT_ON_TIME", verdict::ON_TIME as u64),
        ("LABMATE_VERDICT_BUDGET_EXCEEDED", verdict::BUDGET_EXCEEDED as u64),
        ("LABMATE_VERDICT_SOLVER_FAILURE", verdict::SOLVER_FAILURE as u64),
        ("LABMATE_VERDICT_INFEASIBLE", verdict::INFEASIBLE as u64),
        ("LABMATE_VERDICT_NO_GAIN", verdict::NO_GAIN as u64),
        ("LABMATE_VERDICT_VERIFICATION_FAILED", verdict::VERIFICATION_FAILED as u64),
        ("LABMATE_VERDICT_BAD_STATE", verdict::BAD_STATE as u64),
        ("LABMATE_VERDICT_MAX_CAUSE", verdict::MAX_CAUSE as u64),
        ("LABMATE_VERDICT_FALLBACK", verdict::FALLBACK as u64),
        ("LABMATE_VERDICT_CAUSE_MASK", verdict::CAUSE_MASK as u64),
    ];
    for (k, v) in constants {
        num(k, v);
    }
    for (k, v) in [
        ("LABMATE_STATE_TYPE_NAME", STATE_TYPE_NAME),
        ("LABMATE_TORQUE_TYPE_NAME", TORQUE_TYPE_NAME),
        ("LABMATE_STATE_SERVICE_SUFFIX", service_suffix::STATE),
        ("LABMATE_TORQUE_SERVICE_SUFFIX", service_suffix::TORQUE),
        ("LABMATE_STATE_READY_SERVICE_SUFFIX", service_suffix::STATE_READY),
        ("LABMATE_TORQUE_READY_SERVICE_SUFFIX", service_suffix::TORQUE_READY),
        ("LABMATE_DEFAULT_PREFIX", DEFAULT_PREFIX),
    ] {
        t.insert(k.to_string(), format!("{v:?}"));
    }
    t
}

/// Compiles and runs `contract_layout.c` against the header; its lines as a table.
fn c_table() -> BTreeMap<String, String> {
    let here = Path::new(env!("CARGO_MANIFEST_DIR"));
    let exe = std::env::temp_dir().join(format!("labmate_contract_layout_{}", std::process::id()));
    let out = Command::new("cc")
        .args(["-std=c11", "-Wall", "-Wextra", "-Werror", "-pedantic", "-I"])
        .arg(here.join("include"))
        .arg(here.join("tests/contract_layout.c"))
        .arg("-o")
        .arg(&exe)
        .output()
        .expect("running the system's cc");
    assert!(out.status.success(), "cc failed (a _Static_assert of the header?):\n{}", String::from_utf8_lossy(&out.stderr));
    let run = Command::new(&exe).output().expect("running the layout program");
    let _ = std::fs::remove_file(&exe);
    assert!(run.status.success());
    let text = String::from_utf8(run.stdout).expect("ASCII output");
    let mut t = BTreeMap::new();
    for line in text.lines() {
        let (k, v) = line.split_once(' ').unwrap_or_else(|| panic!("malformed line {line:?}"));
        assert!(t.insert(k.to_string(), v.to_string()).is_none(), "{k} printed twice");
    }
    t
}

#[test]
fn the_c_header_equals_the_rust_contract() {
    let (rust, c) = (rust_table(), c_table());
    let only_rust: Vec<_> = rust.keys().filter(|k| !c.contains_key(*k)).collect();
    let only_c: Vec<_> = c.keys().filter(|k| !rust.contains_key(*k)).collect();
    assert!(only_rust.is_empty() && only_c.is_empty(), "keys only in Rust: {only_rust:?}; only in the header: {only_c:?}");
    let differ: Vec<_> = rust.iter().filter(|(k, v)| c[*k] != **v).map(|(k, v)| format!("{k}: Rust {v}, C {}", c[k])).collect();
    assert!(differ.is_empty(), "the header differs from the Rust contract:\n{}", differ.join("\n"));
    // the payloads are covered field by field: no field of either struct is left out
    assert_eq!(rust.keys().filter(|k| k.starts_with("StateSample.") && k.ends_with(".offset")).count(), 7);
    assert_eq!(rust.keys().filter(|k| k.starts_with("TorqueSample.") && k.ends_with(".offset")).count(), 13);
}
