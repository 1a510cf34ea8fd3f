/* Prints every size, offset and constant of labmate_contract.h as "key value" lines, for the
 * tests that compare the header with the Rust definitions (shared/tests/c_header.rs) and with
 * the Python package (tests/python/test_contract.py). */
#include <stdio.h>
#include "labmate_contract.h"

#define FIELD(T, NAME, f)                                                                    \
    printf(NAME "." #f ".offset %zu\n", offsetof(T, f));                                     \
    printf(NAME "." #f ".size %zu\n", sizeof(((T *)0)->f))
#define NUM(C) printf(#C " %llu\n", (unsigned long long)(C))
#define STR(C) printf(#C " \"%s\"\n", C)

int main(void) {
    printf("StateSample.size %zu\n", sizeof(labmate_state_sample));
    printf("StateSample.align %zu\n", (size_t)LABMATE_ALIGNOF(labmate_state_sample));
    FIELD(labmate_state_sample, "StateSample", seq);
    FIELD(labmate_state_sample, "StateSample", plant_run_id);
    FIELD(labmate_state_sample, "StateSample", plant_time_s);
    FIELD(labmate_state_sample, "StateSample", send_mono_ns);
    FIELD(labmate_state_sample, "StateSample", z);
    FIELD(labmate_state_sample, "StateSample", flags);
    FIELD(labmate_state_sample, "StateSample", contract_version);

    printf("TorqueSample.size %zu\n", sizeof(labmate_torque_sample));
    printf("TorqueSample.align %zu\n", (size_t)LABMATE_ALIGNOF(labmate_torque_sample));
    FIELD(labmate_torque_sample, "TorqueSample", answers_seq);
    FIELD(labmate_torque_sample, "TorqueSample", plant_run_id);
    FIELD(labmate_torque_sample, "TorqueSample", controller_run_id);
    FIELD(labmate_torque_sample, "TorqueSample", u);
    FIELD(labmate_torque_sample, "TorqueSample", gamma);
    FIELD(labmate_torque_sample, "TorqueSample", solve_ns);
    FIELD(labmate_torque_sample, "TorqueSample", step_ns);
    FIELD(labmate_torque_sample, "TorqueSample", recv_mono_ns);
    FIELD(labmate_torque_sample, "TorqueSample", send_mono_ns);
    FIELD(labmate_torque_sample, "TorqueSample", verdict);
    FIELD(labmate_torque_sample, "TorqueSample", flags);
    FIELD(labmate_torque_sample, "TorqueSample", contract_version);
    FIELD(labmate_torque_sample, "TorqueSample", _reserved);

    NUM(LABMATE_CONTRACT_VERSION);
    STR(LABMATE_STATE_TYPE_NAME);
    STR(LABMATE_TORQUE_TYPE_NAME);
    STR(LABMATE_STATE_SERVICE_SUFFIX);
    STR(LABMATE_TORQUE_SERVICE_SUFFIX);
    STR(LABMATE_STATE_READY_SERVICE_SUFFIX);
    STR(LABMATE_TORQUE_READY_SERVICE_SUFFIX);
    STR(LABMATE_DEFAULT_PREFIX);
    NUM(LABMATE_MAX_PREFIX_LEN);

    NUM(LABMATE_STATE_HISTORY);
    NUM(LABMATE_TORQUE_HISTORY);
    NUM(LABMATE_SUBSCRIBER_BUFFER);
    NUM(LABMATE_SUBSCRIBER_MAX_BORROWED);
    NUM(LABMATE_MAX_PUBLISHERS);
    NUM(LABMATE_MAX_SUBSCRIBERS);
    NUM(LABMATE_SAFE_OVERFLOW);
    NUM(LABMATE_MAX_EVENT_PORTS);
    NUM(LABMATE_PUBSUB_MAX_NODES);
    NUM(LABMATE_EVENT_MAX_NODES);
    NUM(LABMATE_EV_DATA);
    NUM(LABMATE_EV_PEER_JOINED);
    NUM(LABMATE_EV_PEER_LEFT);
    NUM(LABMATE_EV_PEER_DEAD);

    NUM(LABMATE_STATE_HOLD_APPLIED);
    NUM(LABMATE_STATE_SAFE_STATE);
    NUM(LABMATE_STATE_FINAL);
    NUM(LABMATE_STATE_OVERRUN);
    NUM(LABMATE_STATE_LOCKSTEP);
    NUM(LABMATE_STATE_ABORTED);
    NUM(LABMATE_STATE_FLAGS_KNOWN);

    NUM(LABMATE_TORQUE_FINAL);
    NUM(LABMATE_TORQUE_SATURATED);
    NUM(LABMATE_TORQUE_RESYNC);
    NUM(LABMATE_TORQUE_SAFE_COMMAND);
    NUM(LABMATE_TORQUE_FLAGS_KNOWN);

    NUM(LABMATE_VERDICT_ON_TIME);
    NUM(LABMATE_VERDICT_BUDGET_EXCEEDED);
    NUM(LABMATE_VERDICT_SOLVER_FAILURE);
    NUM(LABMATE_VERDICT_INFEASIBLE);
    NUM(LABMATE_VERDICT_NO_GAIN);
    NUM(LABMATE_VERDICT_VERIFICATION_FAILED);
    NUM(LABMATE_VERDICT_BAD_STATE);
    NUM(LABMATE_VERDICT_MAX_CAUSE);
    NUM(LABMATE_VERDICT_FALLBACK);
    NUM(LABMATE_VERDICT_CAUSE_MASK);
    return 0;
}
