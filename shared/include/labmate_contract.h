/*
 * labmate_contract.h: the plant <-> controller sample contract, version 1, for C and C++
 * drivers. Normative text: docs/contract.md. Checked against the Rust definitions
 * (shared/src/contract.rs) by shared/tests/c_header.rs, which compiles
 * shared/tests/contract_layout.c against this header: change both together, never one.
 *
 * Byte order is the host's (little-endian on every supported target); both processes share
 * one host's memory. Timestamps are CLOCK_MONOTONIC nanoseconds.
 */
#ifndef LABMATE_CONTRACT_H
#define LABMATE_CONTRACT_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define LABMATE_CONTRACT_VERSION 1u

/* iceoryx2 payload type names (TypeDetail.type_name); user header: type "()", size 0, align 1 */
#define LABMATE_STATE_TYPE_NAME "labmate::StateSample/v1"
#define LABMATE_TORQUE_TYPE_NAME "labmate::TorqueSample/v1"

/* service name = <prefix> + suffix */
#define LABMATE_STATE_SERVICE_SUFFIX "/labmate/state"
#define LABMATE_TORQUE_SERVICE_SUFFIX "/labmate/torque"
#define LABMATE_STATE_READY_SERVICE_SUFFIX "/labmate/state_ready"
#define LABMATE_TORQUE_READY_SERVICE_SUFFIX "/labmate/torque_ready"
/* iceoryx2 config global.prefix = "lm" + decimal byte length of <prefix> + "_" + <prefix> + "_" */
#define LABMATE_DEFAULT_PREFIX "labmate"
#define LABMATE_MAX_PREFIX_LEN 64u

/* QoS: every participant opens the services with exactly these settings */
#define LABMATE_STATE_HISTORY 1u
#define LABMATE_TORQUE_HISTORY 0u
#define LABMATE_SUBSCRIBER_BUFFER 4u
#define LABMATE_SUBSCRIBER_MAX_BORROWED 2u
#define LABMATE_MAX_PUBLISHERS 1u
#define LABMATE_MAX_SUBSCRIBERS 4u
#define LABMATE_SAFE_OVERFLOW 1
#define LABMATE_MAX_EVENT_PORTS 4u /* max_notifiers and max_listeners */
#define LABMATE_PUBSUB_MAX_NODES 20u /* max_nodes of the publish-subscribe services */
#define LABMATE_EVENT_MAX_NODES 36u /* max_nodes of the event services (no deadline) */
#define LABMATE_EV_DATA 1u
#define LABMATE_EV_PEER_JOINED 2u /* notifier_created_event */
#define LABMATE_EV_PEER_LEFT 3u   /* notifier_dropped_event */
#define LABMATE_EV_PEER_DEAD 4u   /* notifier_dead_event */

/* StateSample.flags */
#define LABMATE_STATE_HOLD_APPLIED (1u << 0)
#define LABMATE_STATE_SAFE_STATE (1u << 1)
#define LABMATE_STATE_FINAL (1u << 2)
#define LABMATE_STATE_OVERRUN (1u << 3)
#define LABMATE_STATE_LOCKSTEP (1u << 4)
#define LABMATE_STATE_ABORTED (1u << 5)
#define LABMATE_STATE_FLAGS_KNOWN 0x3fu

/* TorqueSample.flags */
#define LABMATE_TORQUE_FINAL (1u << 0)
#define LABMATE_TORQUE_SATURATED (1u << 1)
#define LABMATE_TORQUE_RESYNC (1u << 2)
#define LABMATE_TORQUE_SAFE_COMMAND (1u << 3)
#define LABMATE_TORQUE_FLAGS_KNOWN 0xfu

/* TorqueSample.verdict: cause in the low byte, plus the FALLBACK bit */
#define LABMATE_VERDICT_ON_TIME 0u
#define LABMATE_VERDICT_BUDGET_EXCEEDED 1u
#define LABMATE_VERDICT_SOLVER_FAILURE 2u
#define LABMATE_VERDICT_INFEASIBLE 3u
#define LABMATE_VERDICT_NO_GAIN 4u
#define LABMATE_VERDICT_VERIFICATION_FAILED 5u
#define LABMATE_VERDICT_BAD_STATE 6u
#define LABMATE_VERDICT_MAX_CAUSE 6u
#define LABMATE_VERDICT_FALLBACK (1u << 8)
#define LABMATE_VERDICT_CAUSE_MASK 0xffu

/* One plant measurement, published once per sample period. 80 bytes, alignment 8. */
typedef struct labmate_state_sample {
    uint64_t seq;              /* sample index k, 0 at the start of a plant run */
    uint64_t plant_run_id;     /* this plant run, never 0 */
    double plant_time_s;       /* s since the start of the run: k T (more than T/2 off: rejected) */
    uint64_t send_mono_ns;     /* CLOCK_MONOTONIC at publish, ns (never 0, never after arrival) */
    double z[5];               /* x m, y m, phi rad, v m/s, omega rad/s */
    uint32_t flags;            /* LABMATE_STATE_* */
    uint32_t contract_version; /* LABMATE_CONTRACT_VERSION */
} labmate_state_sample;

/* The controller's answer to one state sample. 96 bytes, alignment 8. */
typedef struct labmate_torque_sample {
    uint64_t answers_seq;       /* seq of the answered state */
    uint64_t plant_run_id;      /* plant_run_id of the answered state (echoed) */
    uint64_t controller_run_id; /* this controller run, never 0 */
    double u[2];                /* u1 = tau1 + tau2, u2 = tau1 - tau2, N m */
    double gamma;               /* performance bound of the step; NaN without a solution */
    uint64_t solve_ns;          /* solver wall time, ns */
    uint64_t step_ns;           /* controller step time, ns */
    uint64_t recv_mono_ns;      /* CLOCK_MONOTONIC when the state was received, ns */
    uint64_t send_mono_ns;      /* CLOCK_MONOTONIC at publish, ns */
    uint32_t verdict;           /* LABMATE_VERDICT_* */
    uint32_t flags;             /* LABMATE_TORQUE_* */
    uint32_t contract_version;  /* LABMATE_CONTRACT_VERSION */
    uint32_t _reserved;         /* 0 */
} labmate_torque_sample;

#if defined(__cplusplus)
#define LABMATE_STATIC_ASSERT static_assert
#define LABMATE_ALIGNOF alignof
#else
#define LABMATE_STATIC_ASSERT _Static_assert
#define LABMATE_ALIGNOF _Alignof
#endif

LABMATE_STATIC_ASSERT(sizeof(labmate_state_sample) == 80, "StateSample size");
LABMATE_STATIC_ASSERT(LABMATE_ALIGNOF(labmate_state_sample) == 8, "StateSample alignment");
LABMATE_STATIC_ASSERT(offsetof(labmate_state_sample, seq) == 0, "StateSample.seq");
LABMATE_STATIC_ASSERT(offsetof(labmate_state_sample, plant_run_id) == 8, "StateSample.plant_run_id");
LABMATE_STATIC_ASSERT(offsetof(labmate_state_sample, plant_time_s) == 16, "StateSample.plant_time_s");
LABMATE_STATIC_ASSERT(offsetof(labmate_state_sample, send_mono_ns) == 24, "StateSample.send_mono_ns");
LABMATE_STATIC_ASSERT(offsetof(labmate_state_sample, z) == 32, "StateSample.z");
LABMATE_STATIC_ASSERT(offsetof(labmate_state_sample, flags) == 72, "StateSample.flags");
LABMATE_STATIC_ASSERT(offsetof(labmate_state_sample, contract_version) == 76, "StateSample.contract_version");

LABMATE_STATIC_ASSERT(sizeof(labmate_torque_sample) == 96, "TorqueSample size");
LABMATE_STATIC_ASSERT(LABMATE_ALIGNOF(labmate_torque_sample) == 8, "TorqueSample alignment");
LABMATE_STATIC_ASSERT(offsetof(labmate_torque_sample, answers_seq) == 0, "TorqueSample.answers_seq");
LABMATE_STATIC_ASSERT(offsetof(labmate_torque_sample, plant_run_id) == 8, "TorqueSample.plant_run_id");
LABMATE_STATIC_ASSERT(offsetof(labmate_torque_sample, controller_run_id) == 16, "TorqueSample.controller_run_id");
LABMATE_STATIC_ASSERT(offsetof(labmate_torque_sample, u) == 24, "TorqueSample.u");
LABMATE_STATIC_ASSERT(offsetof(labmate_torque_sample, gamma) == 40, "TorqueSample.gamma");
LABMATE_STATIC_ASSERT(offsetof(labmate_torque_sample, solve_ns) == 48, "TorqueSample.solve_ns");
LABMATE_STATIC_ASSERT(offsetof(labmate_torque_sample, step_ns) == 56, "TorqueSample.step_ns");
LABMATE_STATIC_ASSERT(offsetof(labmate_torque_sample, recv_mono_ns) == 64, "TorqueSample.recv_mono_ns");
LABMATE_STATIC_ASSERT(offsetof(labmate_torque_sample, send_mono_ns) == 72, "TorqueSample.send_mono_ns");
LABMATE_STATIC_ASSERT(offsetof(labmate_torque_sample, verdict) == 80, "TorqueSample.verdict");
LABMATE_STATIC_ASSERT(offsetof(labmate_torque_sample, flags) == 84, "TorqueSample.flags");
LABMATE_STATIC_ASSERT(offsetof(labmate_torque_sample, contract_version) == 88, "TorqueSample.contract_version");
LABMATE_STATIC_ASSERT(offsetof(labmate_torque_sample, _reserved) == 92, "TorqueSample._reserved");

#ifdef __cplusplus
}
#endif

#endif /* LABMATE_CONTRACT_H */
