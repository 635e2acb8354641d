#!/usr/bin/env bash
# The vcan test suite: builds on the host, then runs every step in ONE boot of the vcan VM
# (tests/vcan-vm/run-in-vm.sh), or directly on the host when its kernel has CAN.
#
#   tests/vcan-vm/run-suite.sh [--vm | --direct] [--timeout S] [--step-timeout S] [--only NAME]...
#
#   --vm            always use the VM (default: the VM unless the host kernel has CAN)
#   --direct        never use the VM: the host must have CAN (then deploy/setup-vcan.sh is
#                   run, which needs root)
#   --timeout S     the whole VM run (default 900)
#   --step-timeout S  each step (default: the step's own, 180 unless add_step gives one)
#   --only NAME     run only this step (repeatable)
#   --list          list the steps
#
# Prints a summary line per step and finally "N passed, M failed"; exits 1 when any step
# failed or could not run (a VM that does not boot fails every step: nothing passes unseen).
# Environment: CARGO_TARGET_DIR and CARGO (as for cargo), VALHIL_CACHE and VALHIL_VM_* (see
# run-in-vm.sh).
#
# Adding a step: write a run function (runs in the guest as root, cwd = repository root,
# vcan0 and vcan1 up, nothing else running), optionally a build function (runs on the host
# before the VM boots; it exports VALHIL_SUITE_* variables for the run function, since the
# VM gets VALHIL_* variables), and register both with add_step in register_steps below. Steps
# start things only once what they need is ready (wait_for a condition, never a fixed sleep).
set -uo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
REPO=$(cd "$HERE/../.." && pwd)
SELF="$HERE/run-suite.sh"
CARGO=${CARGO:-cargo}

STEP_NAMES=()
declare -A STEP_RUN=() STEP_BUILD=() STEP_TIMEOUT=()
DEFAULT_STEP_TIMEOUT=180

# add_step NAME RUN_FUNCTION [BUILD_FUNCTION [TIMEOUT_S]]
add_step() {
    STEP_NAMES+=("$1")
    STEP_RUN[$1]=$2
    STEP_BUILD[$1]=${3:-}
    STEP_TIMEOUT[$1]=${4:-$DEFAULT_STEP_TIMEOUT}
}

note() { printf 'vcan-suite: %s\n' "$*" >&2; }

# Waits (bounded, polling) until a command succeeds: wait_for SECONDS CMD [ARGS...]
wait_for() {
    local deadline=$((SECONDS + $1))
    shift
    until "$@"; do
        [ "$SECONDS" -lt "$deadline" ] || return 1
        sleep 0.1
    done
}

# ---- step: the SocketCAN driver tests (drivers/tests/vcan.rs) ---------------------------------
# The vcan test binaries are built with the workspace selected (`--workspace`, one test target,
# the feature on the drivers alone), so that the dependencies resolve the features they have in
# the test command's `cargo test --workspace` and its build is reused: `-p valhil-drivers` alone
# resolved them differently and rebuilt part of the tree (4 min of a cold run on 2 cores).
build_driver_vcan_tests() {
    local exe
    command -v python3 >/dev/null 2>&1 || {
        note "missing: python3 (apt-get install python3), used to read cargo's JSON output"
        return 1
    }
    exe=$("$CARGO" test --workspace --features valhil-drivers/vcan-tests --test vcan --no-run \
        --message-format=json-render-diagnostics |
        python3 -c '
import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") \
            and m["target"]["name"] == "vcan" and "test" in m["target"]["kind"]:
        print(m["executable"])
') || return 1
    if [ -z "$exe" ] || ! [ -x "$exe" ]; then
        note "cargo built no vcan test executable"
        return 1
    fi
    export VALHIL_SUITE_VCAN_TEST="$exe"
}

run_driver_vcan_tests() {
    local out
    out=$(mktemp)
    # cargo runs test binaries from the package directory; do the same.
    (cd "$REPO/drivers" && "$VALHIL_SUITE_VCAN_TEST" --test-threads=1) 2>&1 | tee "$out"
    local rc=${PIPESTATUS[0]}
    # Never pass vacuously: the binary has no tests without the vcan-tests feature.
    if [ "$rc" = 0 ] && ! grep -Eq '^test result: ok\. [1-9][0-9]* passed' "$out"; then
        note "the vcan test binary ran no tests"
        rc=1
    fi
    rm -f "$out"
    return "$rc"
}

# ---- step: candump sees cansend traffic on vcan0 -----------------------------------------------
run_candump_smoke() {
    local out pid rc
    out=$(mktemp)
    candump -L -n 3 -T 20000 vcan0 >"$out" &
    pid=$!
    # candump is listening once its raw socket shows up in the kernel's receive list.
    # shellcheck disable=SC2317 # called through wait_for
    listening() {
        kill -0 "$pid" 2>/dev/null || return 0 # exited: stop waiting, reported below
        grep -q '^ *vcan0 ' /proc/net/can/rcvlist_all
    }
    if ! wait_for 20 listening || ! kill -0 "$pid" 2>/dev/null; then
        note "candump did not start listening on vcan0"
        kill "$pid" 2>/dev/null
        return 1
    fi
    local frame
    for frame in 123#DEADBEEF 1ABCDEF0#0102030405060708 7FF#R; do
        if ! cansend vcan0 "$frame"; then
            kill "$pid" 2>/dev/null
            return 1
        fi
    done
    wait "$pid"
    rc=$?
    echo "candump -n 3 vcan0 saw:"
    sed 's/^/    /' "$out"
    if [ "$rc" != 0 ]; then
        note "candump exited with status $rc (it stops with an error after 20 s without frames)"
        return 1
    fi
    local want
    for want in 'vcan0 123#DEADBEEF' 'vcan0 1ABCDEF0#0102030405060708' 'vcan0 7FF#R'; do
        grep -q "$want\$" "$out" || {
            note "candump did not see '$want'"
            return 1
        }
    done
    rm -f "$out"
}

# ---- step: DroneCAN ESC round trip over vcan0 (drivers/tests/vcan_esc.rs) ---------------------
build_esc_roundtrip() {
    local exe
    exe=$("$CARGO" test --workspace --features valhil-drivers/vcan-tests --test vcan_esc --no-run \
        --message-format=json-render-diagnostics |
        python3 -c '
import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") \
            and m["target"]["name"] == "vcan_esc" and "test" in m["target"]["kind"]:
        print(m["executable"])
') || return 1
    [ -n "$exe" ] && [ -x "$exe" ] || {
        note "cargo built no vcan_esc test executable"
        return 1
    }
    export VALHIL_SUITE_ESC_TEST="$exe"
}

run_esc_roundtrip() {
    local out rc
    out=$(mktemp)
    (cd "$REPO/drivers" && "$VALHIL_SUITE_ESC_TEST" --test-threads=1) 2>&1 | tee "$out"
    rc=${PIPESTATUS[0]}
    if [ "$rc" = 0 ] && ! grep -Eq '^test result: ok\. [1-9][0-9]* passed' "$out"; then
        note "the vcan_esc test binary ran no tests"
        rc=1
    fi
    rm -f "$out"
    return "$rc"
}

# ---- step: DroneCAN node services over vcan0 (drivers/tests/node_services_pydronecan.rs) ------
# pydronecan's own Node asks the emulated ESCs for GetNodeInfo and reads, sets and erases their
# parameters, every frame crossing vcan0 (VALHIL_SERVICES_BUS) instead of a shm bus.
build_services_vcan0() {
    local exe
    exe=$("$CARGO" test --workspace --features valhil-drivers/vcan-tests --test node_services_pydronecan --no-run \
        --message-format=json-render-diagnostics |
        python3 -c '
import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") \
            and m["target"]["name"] == "node_services_pydronecan" and "test" in m["target"]["kind"]:
        print(m["executable"])
') || return 1
    [ -n "$exe" ] && [ -x "$exe" ] || {
        note "cargo built no node_services_pydronecan test executable"
        return 1
    }
    export VALHIL_SUITE_SERVICES_TEST="$exe"
}

run_services_vcan0() {
    local out rc
    if [ -z "${VALHIL_PYTHON:-}" ] || ! "$VALHIL_PYTHON" -c 'import dronecan' 2>/dev/null; then
        note "VALHIL_PYTHON (${VALHIL_PYTHON:-unset}) lacks dronecan: pip install dronecan==1.0.27"
        return 1
    fi
    out=$(mktemp)
    (cd "$REPO/drivers" && VALHIL_SERVICES_BUS=vcan0 "$VALHIL_SUITE_SERVICES_TEST" --test-threads=1) 2>&1 | tee "$out"
    rc=${PIPESTATUS[0]}
    if [ "$rc" = 0 ] && ! grep -Eq '^test result: ok\. [1-9][0-9]* passed' "$out"; then
        note "the node_services_pydronecan test binary ran no tests"
        rc=1
    fi
    rm -f "$out"
    return "$rc"
}

# ---- step: the full HIL run over vcan0, with candump and pydronecan on the bus ----------------
build_valhil_run() {
    # The same selection as the test command's `cargo test --workspace`, so that its build is
    # reused: `cargo build --bin valhil` alone unifies the dependencies' features differently
    # and rebuilds dozens of crates.
    "$CARGO" test --workspace --no-run --quiet || return 1
    export VALHIL_SUITE_VALHIL="${CARGO_TARGET_DIR:-$REPO/target}/debug/valhil"
    [ -x "$VALHIL_SUITE_VALHIL" ] || {
        note "no valhil binary at $VALHIL_SUITE_VALHIL"
        return 1
    }
    if [ -z "${VALHIL_PYTHON:-}" ] || ! "$VALHIL_PYTHON" -c 'import dronecan' 2>/dev/null; then
        note "VALHIL_PYTHON (${VALHIL_PYTHON:-unset}) lacks dronecan: pip install dronecan==1.0.27"
        return 1
    fi
}

# Counts the raw CAN sockets that receive every frame of vcan0 (candump's, pydronecan's): one
# line each in the kernel's rx_all receive list.
rx_all_vcan0() { grep -c '^ *vcan0 ' /proc/net/can/rcvlist_all; }

run_valhil_run() {
    local dir out dump peer rc t0
    dir=$(mktemp -d)
    out="$dir/summary.json"
    dump="$dir/candump.log"
    peer="$dir/peer.json"
    t0=$SECONDS
    # The whole run as on the bench (deploy/bench.toml: plant and nodes on vcan0), with the
    # loops slowed and the timeouts widened: a software-emulated CPU cannot keep 1 kHz loops,
    # and timing in the VM is not what this step checks. A light payload climbs quickly.
    cat >"$dir/vm.toml" <<'TOML'
[run]
bus = "vcan0"
simulated_plant = true
auto_arm = true
watchdog_timeout_s = 2.0
stop_on_crash = false
schedule = "timer"

[run.rates]
plant_hz = 200.0
sensors_hz = 100.0
control_hz = 100.0
actuators_hz = 50.0

[run.esc]
command_rate_hz = 50.0
status_timeout_ms = 3000.0

[run.emulated_esc]
command_timeout_ms = 2000.0
status_rate_hz = 20.0

[run.emulated_sensors]
ahrs_rate_hz = 50.0
gnss_rate_hz = 10.0

[run.sensor_reader]
ahrs_timeout_ms = 2000.0
gnss_timeout_ms = 2000.0

[run.tic]
ports = ["emulated"]
# A starved guest answers late: at the default 50 ms a late reply was read as 4 unexpected
# bytes of the next exchange, five in a row faulted the board (a cold CI run with a build
# beside the VM).
response_timeout_ms = 500
TOML
    local peer_pid="" dump_pid=""
    # shellcheck disable=SC2317 # called on every way out
    stop_observers() {
        [ -n "$peer_pid" ] && kill "$peer_pid" 2>/dev/null
        [ -n "$dump_pid" ] && kill "$dump_pid" 2>/dev/null
        wait 2>/dev/null
    }
    # The outside observers listen before the run starts; the run starts only then.
    # 1. pydronecan. Importing dronecan parses the whole DSDL tree: 25 to 60 s of CPU under
    #    TCG. Started together with the run, it took one of the two vCPUs while the run came up
    #    and was still importing when a failed run had already ended. So wait for its `ready`
    #    (socket open, handlers registered). It runs niced, so that decoding every frame in
    #    Python takes no CPU time from the run it observes (falling behind, it only loses
    #    frames from its own socket queue). It listens until told to stop (SIGTERM).
    nice -n 19 "$VALHIL_PYTHON" "$REPO/tests/peers/dronecan_listen.py" vcan0 900 \
        >"$peer" 2>"$dir/peer.err" &
    peer_pid=$!
    # shellcheck disable=SC2317 # called through wait_for
    peer_ready() {
        kill -0 "$peer_pid" 2>/dev/null || return 0 # exited: stop waiting, reported below
        grep -qx ready "$dir/peer.err"
    }
    if ! wait_for 200 peer_ready || ! grep -qx ready "$dir/peer.err"; then
        note "pydronecan did not get ready on vcan0 (its stderr follows)"
        sed 's/^/    peer: /' "$dir/peer.err"
        stop_observers
        return 1
    fi
    echo "pydronecan listening on vcan0 after $((SECONDS - t0)) s"
    # 2. candump records the first 200 frames; it listens once its socket joins rx_all.
    local sockets
    sockets=$(rx_all_vcan0)
    candump -L -n 200 -T 60000 vcan0 >"$dump" 2>/dev/null &
    dump_pid=$!
    # shellcheck disable=SC2317 # called through wait_for
    candump_listening() {
        kill -0 "$dump_pid" 2>/dev/null || return 0
        [ "$(rx_all_vcan0)" -gt "$sockets" ]
    }
    if ! wait_for 30 candump_listening || ! kill -0 "$dump_pid" 2>/dev/null; then
        note "candump did not start listening on vcan0"
        stop_observers
        return 1
    fi
    # 3. The run.
    local t_run=$SECONDS
    (cd "$dir" && "$VALHIL_SUITE_VALHIL" run --no-logger --config "$dir/vm.toml" --payload-kg 0 \
        --duration 60 --json >"$out" 2>"$dir/run.err")
    rc=$?
    echo "valhil run took $((SECONDS - t_run)) s; pydronecan used $(ps -o time= -p "$peer_pid") of CPU"
    kill -TERM "$peer_pid" 2>/dev/null
    wait "$peer_pid"
    local peer_rc=$?
    peer_pid=""
    # candump has ended after 200 frames; if not, it saw fewer (checked below).
    kill "$dump_pid" 2>/dev/null
    wait "$dump_pid"
    dump_pid=""
    echo "pydronecan on vcan0 saw: $(cat "$peer")"
    echo "candump vcan0 (first lines of $(wc -l <"$dump") frames):"
    head -n 5 "$dump" | sed 's/^/    /'
    sed 's/^/    run: /' "$dir/run.err"
    if [ "$rc" != 0 ]; then
        note "valhil run exited with status $rc"
        return 1
    fi
    if [ "$peer_rc" != 0 ]; then
        sed 's/^/    peer: /' "$dir/peer.err"
        note "pydronecan did not see NodeStatus, esc.Status and RPMCommand on vcan0"
        return 1
    fi
    [ "$(wc -l <"$dump")" -ge 200 ] || {
        note "candump saw fewer than 200 frames on vcan0"
        return 1
    }
    python3 - "$out" <<'PY' || return 1
import json, sys
d = json.load(open(sys.argv[1]))
print("valhil run over vcan0:", {k: d[k] for k in ("bus", "reached_altitude", "max_altitude_m", "crashed", "failsafes", "duration_s", "can_bus_load_pct")})
print("loops (Hz, misses):", {n: (round(l["rate_hz"], 1), l["misses"]) for n, l in d["loops"].items()})
# A flight that reached altitude and then crashed, or flew on in failsafe, is no pass.
ok = (d["bus"] == "vcan0" and d["reached_altitude"] and not d["crashed"]
      and d["failsafes"] == 0 and d["can_frames"] > 0)
if not ok:
    print("the run must reach altitude over vcan0 without crash or failsafe", file=sys.stderr)
# This step flies the timers (its config sets them; scenario-vcan0 flies the default, triggered).
timers = all(d["loops"][n].get("schedule") == "timer" for n in ("sensors", "control", "actuators"))
if not timers:
    print("the run over vcan0 did not fly the timer schedule:",
          {n: l.get("schedule") for n, l in d["loops"].items()}, file=sys.stderr)
ok = ok and timers
sys.exit(0 if ok else 1)
PY
    replay_candump "$dir" "$out" || return 1
    rm -rf "$dir"
}

# The run's own CAN log (runs/<..>.candump, written by valhil run's supervisor) replays with
# can-utils' canplayer: its first 500 frames, played from vcan0's log onto vcan1 at their
# logged times, arrive on vcan1 as candump sees them, id and data unchanged and in order.
replay_candump() {
    local dir=$1 out=$2 log replayed rp sockets
    log=$(python3 -c 'import json, sys; print(json.load(open(sys.argv[1]))["candump"] or "")' "$out")
    # The summary names it by its absolute path (a relative one is the run directory's).
    case $log in
    /* | '') ;;
    *) log="$dir/$log" ;;
    esac
    [ -s "$log" ] || {
        note "valhil run wrote no candump log (summary: candump = '$log')"
        return 1
    }
    replayed="$dir/replayed.log"
    sockets=$(grep -c '^ *vcan1 ' /proc/net/can/rcvlist_all)
    candump -L vcan1 >"$replayed" &
    rp=$!
    # shellcheck disable=SC2317 # called through wait_for
    vcan1_listening() { [ "$(grep -c '^ *vcan1 ' /proc/net/can/rcvlist_all)" -gt "$sockets" ]; }
    wait_for 30 vcan1_listening || {
        kill "$rp" 2>/dev/null
        note "candump did not start listening on vcan1"
        return 1
    }
    # (This canplayer has no frame count option: play the first 500 lines.)
    head -n 500 "$log" >"$dir/first500.candump"
    canplayer -I "$dir/first500.candump" vcan1=vcan0 || {
        kill "$rp" 2>/dev/null
        note "canplayer failed"
        return 1
    }
    # candump has read what vcan1 delivered once the queue is empty: poll for the count.
    # shellcheck disable=SC2317 # called through wait_for
    replayed_all() { [ "$(wc -l <"$replayed")" -ge 500 ]; }
    wait_for 30 replayed_all
    kill "$rp" 2>/dev/null
    wait "$rp" 2>/dev/null
    echo "canplayer replayed $(wc -l <"$replayed") of the run's $(wc -l <"$log") logged frames onto vcan1"
    python3 - "$log" "$replayed" <<'PY'
import sys
def frames(path, n):
    out = []
    for line in open(path):
        parts = line.split()
        if len(parts) >= 3:
            out.append(parts[2].upper())
        if len(out) == n:
            break
    return out
want, got = frames(sys.argv[1], 500), frames(sys.argv[2], 500)
if want != got:
    print(f"replayed frames differ: {len(got)} of {len(want)}; first mismatch at",
          next((i for i, (a, b) in enumerate(zip(want, got)) if a != b), min(len(want), len(got))),
          file=sys.stderr)
    sys.exit(1)
print("replayed frames equal the log's, in order:", len(got))
PY
}

# ---- step: a fault scenario on vcan0 (valhil test --bus vcan0) ---------------------------------
# ESC 2 goes silent 12 s into a hover (at 5 s, a starved guest had not armed yet: arming was
# refused for the lost ESC and no failsafe came); the actuators must fail safe (esc_lost). The loops are
# slowed and the timeouts widened as in run_valhil_run (TCG), so the expectation is the reason,
# not a latency. The fault acts in the plant's bus participants, here real SocketCAN sockets.
run_scenario_vcan0() {
    local dir rc
    dir=$(mktemp -d)
    cat >"$dir/esc-silent-vcan0.toml" <<'TOML'
title = "ESC 2 silent in hover, on vcan0"
intent = "The actuators fail safe (esc_lost) once ESC 2's status is older than its timeout."
duration_s = 30.0

[config.run]
payload_kg = 0.0
watchdog_timeout_s = 2.0
stop_on_crash = false
[config.run.rates]
plant_hz = 200.0
sensors_hz = 100.0
control_hz = 100.0
actuators_hz = 50.0
[config.run.esc]
command_rate_hz = 50.0
status_timeout_ms = 3000.0
[config.run.emulated_esc]
command_timeout_ms = 2000.0
status_rate_hz = 20.0
[config.run.emulated_sensors]
ahrs_rate_hz = 50.0
gnss_rate_hz = 10.0
[config.run.sensor_reader]
ahrs_timeout_ms = 2000.0
gnss_timeout_ms = 2000.0
[config.run.tic]
response_timeout_ms = 500
[config.mission]
altitude_m = 1.0
waypoints_m = [[0.0, 0.0]]
hold_s = 60.0

[[faults]]
kind = "esc_silent"
target = "esc2"
at_s = 12.0

[expect]
failsafe = "esc_lost"
events = ["armed", "fault_start", "failsafe"]
TOML
    (cd "$dir" && "$VALHIL_SUITE_VALHIL" test "$dir/esc-silent-vcan0.toml" --bus vcan0 \
        --out "$dir/runs" >"$dir/out.txt" 2>"$dir/err.txt")
    rc=$?
    sed 's/^/    /' "$dir/out.txt"
    if [ "$rc" != 0 ] || ! grep -q '^PASS  esc-silent-vcan0' "$dir/out.txt"; then
        note "valhil test --bus vcan0 exited $rc"
        sed 's/^/    run: /' "$dir"/runs/*/run.stderr 2>/dev/null | tail -n 30
        return 1
    fi
    if ! grep -q '"bus": "vcan0"' "$dir"/runs/*/summary.json; then
        note "the scenario's run was not on vcan0"
        return 1
    fi
    # The scenario flies deploy/sim.toml's triggered schedule (valhil-run-vcan0 the timers), so
    # this is the step where sensors wait on real SocketCAN frames: check that it did.
    python3 - "$dir"/runs/*/summary.json <<'PY' || return 1
import json, sys
loops = json.load(open(sys.argv[1]))["loops"]
got = {n: loops[n].get("schedule") for n in ("sensors", "control", "actuators")}
print("schedules on vcan0:", got)
if set(got.values()) != {"triggered"}:
    print("the scenario on vcan0 did not fly the triggered schedule", file=sys.stderr)
    sys.exit(1)
PY
}

register_steps() {
    add_step driver-vcan-tests run_driver_vcan_tests build_driver_vcan_tests
    add_step candump-smoke run_candump_smoke
    add_step dronecan-esc-roundtrip run_esc_roundtrip build_esc_roundtrip
    # Not registered yet: dronecan-services-vcan0 (run_services_vcan0 above). Its one try under
    # TCG failed: ESCs 1 to 3 answered GetNodeInfo, but ESC 4 never received its request and the
    # peer gave up after 60 s (the ESCs sent 78,635 frames in 167 s through the pipe bridge).
    # The full HIL run over vcan0 with pydronecan and candump watching (slowed loops and
    # widened timeouts under TCG, see run_valhil_run). Under TCG on a busy 2-core host the
    # step took 75 to 150 s (pydronecan's start-up 24 to 57 s, the run up to its 60 s limit).
    add_step valhil-run-vcan0 run_valhil_run build_valhil_run 300
    # A fault scenario on vcan0 (the build is the previous step's).
    add_step scenario-vcan0 run_scenario_vcan0 build_valhil_run 300
}

# ---- inner mode: run steps (in the VM, or directly) and print result lines ---------------------
# Result lines, parsed by the outer mode: "vcan-suite-result PASS|FAIL NAME SECONDS [REASON]"
run_one() { # run_one NAME (in a fresh process, under the step timeout)
    local name=$1 fn=${STEP_RUN[$1]}
    "$fn"
}

inner() {
    local step_timeout=$1 name start rc secs reason limit
    shift
    for name in "$@"; do
        [ -n "${STEP_RUN[$name]:-}" ] || {
            echo "vcan-suite-result FAIL $name 0 unknown step"
            continue
        }
        printf '\n==== step %s ====\n' "$name"
        limit=$step_timeout
        [ "$limit" = own ] && limit=${STEP_TIMEOUT[$name]}
        start=$(date +%s%N)
        (cd "$REPO" && timeout -k 5 "$limit" bash "$SELF" --run-one "$name")
        rc=$?
        secs=$(awk -v ns=$(($(date +%s%N) - start)) 'BEGIN { printf "%.1f", ns / 1e9 }')
        if [ "$rc" = 0 ]; then
            echo "vcan-suite-result PASS $name $secs"
        else
            reason="exit status $rc"
            [ "$rc" = 124 ] && reason="timed out after ${limit}s"
            echo "vcan-suite-result FAIL $name $secs $reason"
        fi
    done
}

host_has_can() {
    [ -d /proc/net/can ] && return 0
    modprobe -q can 2>/dev/null && [ -d /proc/net/can ] && return 0
    if ip link add dev vcantest type vcan 2>/dev/null; then
        ip link del dev vcantest
        return 0
    fi
    return 1
}

main() {
    local mode=auto timeout=900 step_timeout=own only=() name
    while [ $# -gt 0 ]; do
        case "$1" in
            --vm) mode=vm ;;
            --direct) mode=direct ;;
            --timeout) timeout=$2 && shift ;;
            --step-timeout) step_timeout=$2 && shift ;;
            --only) only+=("$2") && shift ;;
            --list)
                printf '%s\n' "${STEP_NAMES[@]}"
                exit 0
                ;;
            --inner)
                shift
                step_timeout=$1
                shift
                inner "$step_timeout" "$@"
                exit 0
                ;;
            -h | --help)
                sed -n '2,/^set -uo/p' "$0" | sed '$d' | sed 's/^# \{0,1\}//'
                exit 0
                ;;
            *)
                note "unknown argument '$1' (try --help)"
                exit 2
                ;;
        esac
        shift
    done
    local steps=("${STEP_NAMES[@]}")
    if [ ${#only[@]} -gt 0 ]; then
        for name in "${only[@]}"; do
            [ -n "${STEP_RUN[$name]:-}" ] || {
                note "no step '$name' (steps: ${STEP_NAMES[*]})"
                exit 2
            }
        done
        steps=("${only[@]}")
    fi

    if [ "$mode" = auto ]; then
        if host_has_can; then mode=direct; else mode=vm; fi
    fi
    if [ "$mode" = vm ]; then
        note "mode: vm (one boot of tests/vcan-vm/run-in-vm.sh for all steps)"
        # The guest sees the host's root read-only and the clone (its workdir) read-write, but
        # its own empty /tmp, /run and /dev/shm: a target dir or a venv there would be missing
        # in it, and every step would fail on that.
        local d
        for d in "${CARGO_TARGET_DIR:-$REPO/target}" "${VALHIL_CACHE:-$HOME/.cache/valhil}"; do
            d=$(realpath -m "$d")
            case "$d" in
                "$REPO" | "$REPO"/*) ;;
                /tmp | /tmp/* | /run/* | /dev/shm/*)
                    note "$d is under /tmp, /run or /dev/shm, which the VM does not share: put CARGO_TARGET_DIR and VALHIL_CACHE elsewhere (or inside the clone)"
                    return 2 ;;
            esac
        done
    else
        note "mode: direct (the host kernel has CAN)"
    fi

    local t0 log
    t0=$(date +%s%N)
    log=$(mktemp)
    declare -A result=() detail=()

    # Host builds.
    local runnable=()
    for name in "${steps[@]}"; do
        if [ -n "${STEP_BUILD[$name]}" ]; then
            note "building for step $name"
            # In this shell (not a subshell), so that its exports reach the VM.
            pushd "$REPO" >/dev/null || exit 1
            "${STEP_BUILD[$name]}" >&2
            local brc=$?
            popd >/dev/null || exit 1
            if [ "$brc" != 0 ]; then
                result[$name]=FAIL
                detail[$name]="build failed (status $brc)"
                continue
            fi
        fi
        runnable+=("$name")
    done

    # One VM boot (or the host) for all runnable steps.
    local rc=0
    if [ ${#runnable[@]} -gt 0 ]; then
        if [ "$mode" = vm ]; then
            "$HERE/run-in-vm.sh" --timeout "$timeout" --workdir "$REPO" -- \
                "$SELF" --inner "$step_timeout" "${runnable[@]}" | tee "$log"
            rc=${PIPESTATUS[0]}
        else
            "$REPO/deploy/setup-vcan.sh" >&2 || {
                note "deploy/setup-vcan.sh failed (root needed for --direct)"
                rc=1
            }
            if [ "$rc" = 0 ]; then
                "$SELF" --inner "$step_timeout" "${runnable[@]}" | tee "$log"
                rc=${PIPESTATUS[0]}
            fi
        fi
    fi
    local status secs why
    while read -r _ status name secs why; do
        result[$name]=$status
        detail[$name]="$secs s${why:+, $why}"
    done < <(grep '^vcan-suite-result ' "$log")
    rm -f "$log"

    # Summary.
    local passed=0 failed=0
    echo
    echo "==== vcan suite summary ($mode) ===="
    for name in "${steps[@]}"; do
        if [ -z "${result[$name]:-}" ]; then
            result[$name]=FAIL
            detail[$name]="did not run (the $mode run ended with status $rc)"
        fi
        if [ "${result[$name]}" = PASS ]; then
            passed=$((passed + 1))
        else
            failed=$((failed + 1))
        fi
        printf '%s %s (%s)\n' "${result[$name]}" "$name" "${detail[$name]}"
    done
    awk -v ns=$(($(date +%s%N) - t0)) 'BEGIN { printf "suite time %.1f s\n", ns / 1e9 }'
    echo "$passed passed, $failed failed"
    [ "$failed" = 0 ]
}

register_steps
if [ "${1:-}" = --run-one ]; then
    run_one "$2"
    exit $?
fi
main "$@"
