#!/usr/bin/env bash
# The whole valhil test suite:
#   1. cargo fmt --check, and clippy's lints as errors on every crate of the workspace (the
#      test build compiles them through clippy-driver: tests/clippy-wrapper);
#   2. every Rust test (unit, property, doc, multi-process), with the Python peers
#      (pydronecan, ticlib) as independent protocol checks;
#   3. the vcan suite: SocketCAN tests on a real vcan0, in a QEMU VM when this kernel has
#      no CAN (tests/vcan-vm/), directly when it has;
#   4. the scenario library (tests/scenarios): faults injected into full HIL runs, one
#      verdict per expectation (`valhil test`), known weaknesses expected to fail;
#   5. the viewer smoke test: the headless Rerun viewer renders a short run's recording
#      (tests/viewer/), and, as its negative control, refuses a recording without it.
#
#   tests/run.sh
#
# Needs: a Rust toolchain, python3 with venv, and for step 3 the Debian packages
# qemu-system-x86 busybox-static can-utils (the harness says exactly what is missing), for
# step 5 mesa-vulkan-drivers libvulkan1 (Vulkan on the CPU: lavapipe).
# Caches live outside the clone, in ${VALHIL_CACHE:-~/.cache/valhil}: the cargo target dir
# (unless CARGO_TARGET_DIR is set), the Python venv and the VM kernel.
set -euo pipefail
cd "$(dirname "$0")/.."

cache=${VALHIL_CACHE:-$HOME/.cache/valhil}
export VALHIL_CACHE=$cache
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$cache/target}
mkdir -p "$cache"
log=$(mktemp)
trap 'rm -f "$log"' EXIT

step() { printf '\n== %s\n' "$*"; }

step "Python peers (pydronecan, ticlib) in $cache/venv"
if [ ! -x "$cache/venv/bin/python" ]; then
    python3 -m venv "$cache/venv"
fi
"$cache/venv/bin/pip" install --quiet --disable-pip-version-check -r tests/requirements.txt
export VALHIL_PYTHON=$cache/venv/bin/python

step "cargo fmt --check"
cargo fmt --all -- --check

step "lint gate: clippy-driver -D warnings on the workspace's crates, in the test build"
# Every crate of the workspace is compiled through clippy-driver with -D warnings (the lints
# of `cargo clippy --workspace --all-targets -- -D warnings`: the test build compiles the same
# targets, the workspace having no benches), the dependencies by rustc, once. A separate
# `cargo clippy` would check every dependency a second time. Exported for the vcan suite's
# cargo calls too, so that they reuse this build.
export RUSTC_WORKSPACE_WRAPPER=$PWD/tests/clippy-wrapper
# The gate's negative control: a file that breaks one default lint must fail through it.
if "$RUSTC_WORKSPACE_WRAPPER" rustc --edition 2024 --crate-type lib --emit=metadata \
    -o "$log.rmeta" tests/clippy-control.rs >"$log.clippy" 2>&1; then
    echo "lint gate: tests/clippy-control.rs compiled without a clippy error" >&2
    exit 1
elif ! grep -q 'needless_return' "$log.clippy"; then
    cat "$log.clippy" >&2
    echo "lint gate: the control failed, but not on its lint" >&2
    exit 1
fi
rm -f "$log.clippy" "$log.rmeta"
echo "lint gate: the control file fails on clippy::needless_return, as it must"

step "cargo test"
cargo test --workspace --locked 2>&1 | tee -a "$log"

step "vcan suite (tests/vcan-vm)"
tests/vcan-vm/fetch-kernel.sh
tests/vcan-vm/run-suite.sh 2>&1 | tee -a "$log"

step "scenario library (tests/scenarios)"
scen=$(mktemp -d /tmp/valhil-scenarios.XXXXXX)
trap 'rm -f "$log"; rm -rf "$scen"' EXIT
# One at a time: two runs side by side on 2 cores starved a loop past the 50 ms watchdog.
if ! "$CARGO_TARGET_DIR/debug/valhil" test tests/scenarios --junit "$scen/scenarios.xml" --out "$scen/runs" \
    2>"$scen/progress.log" | tee "$scen/verdicts.txt" | tee -a "$log"; then
    # Keep what a failed verdict needs to be understood: every scenario's run folder (config,
    # summary, logs) and the runs' stderr, here and, on CI where the folder is lost, in the log.
    kept=${VALHIL_CACHE:-$HOME/.cache/valhil}/failed-scenarios/$(date -u +%Y%m%dT%H%M%SZ)
    mkdir -p "$kept" && cp -r "$scen"/. "$kept"/
    echo "--- the scenario runs' stderr (last 200 lines of $kept/progress.log) ---" >&2
    tail -n 200 "$scen/progress.log" >&2
    # Last, where a log cut in the middle still shows them: each verdict that turned the library
    # red (FAIL, XPASS, ERROR), and that run's events from its summary.
    echo "--- the verdicts that failed, and their runs' events ---" >&2
    awk '/^[A-Z]/ { show = /^(FAIL|XPASS|ERROR) / } show' "$scen/verdicts.txt" >&2
    for name in $(awk '/^(FAIL|XPASS|ERROR) / { print $2 }' "$scen/verdicts.txt"); do
        echo "events of $name:" >&2
        "$VALHIL_PYTHON" -c 'import json, sys
for e in json.load(open(sys.argv[1])).get("events", []):
    print("  %8.3f s  %-10s %-16s %s" % (e["t_s"], e["node"], e["code"], e["text"]))' \
            "$scen/runs/$name/summary.json" >&2 || echo "  (no summary.json)" >&2
    done
    echo "scenario library failed: its run folders and progress log are kept in $kept" >&2
    exit 1
fi

step "viewer smoke test (tests/viewer)"
viewer=$(mktemp -d /tmp/valhil-viewer-smoke.XXXXXX)
trap 'rm -f "$log"; rm -rf "$viewer" "$scen"' EXIT
# A 15 s run recorded by the test build's binaries, shown in the headless viewer.
VALHIL_BIN=$CARGO_TARGET_DIR/debug tests/viewer/screenshot.sh --smoke "$viewer/run.png"
# The negative control: a recording with one text line and no valhil layout must fail the
# same check, or the check cannot tell a valhil run from an empty viewer.
"$VALHIL_PYTHON" -c 'import rerun as rr, sys; rr.init("valhil"); rr.save(sys.argv[1]); rr.log("x", rr.TextLog("control"))' \
    "$viewer/control.rrd"
if tests/viewer/screenshot.sh --smoke "$viewer/control.rrd" "$viewer/control.png" >"$viewer/control.log" 2>&1; then
    cat "$viewer/control.log"
    echo "viewer smoke test: the check passed a recording without a valhil run" >&2
    exit 1
elif ! grep -q 'blank?' "$viewer/control.log"; then
    cat "$viewer/control.log"
    echo "viewer smoke test: the control failed, but not in the check" >&2
    exit 1
fi
echo "viewer smoke test: the control recording fails the check, as it must"
viewer_passed=1

# One closing line for the whole run.
passed=$(sed -n 's/^test result: [a-zA-Z]*\. \([0-9]*\) passed.*/\1/p' "$log" | paste -sd+ - | bc)
failed=$(sed -n 's/^test result: [a-zA-Z]*\. [0-9]* passed; \([0-9]*\) failed.*/\1/p' "$log" | paste -sd+ - | bc)
vcan_passed=$(sed -n 's/^\([0-9]*\) passed, \([0-9]*\) failed$/\1/p' "$log" | tail -n1)
vcan_failed=$(sed -n 's/^\([0-9]*\) passed, \([0-9]*\) failed$/\2/p' "$log" | tail -n1)
# `N scenarios: P passed, F failed, X expected failures, U unexpected passes, E errors`
# (a red library already stopped the script above: set -e with pipefail).
scen_passed=$(sed -n 's/^[0-9]* scenarios: \([0-9]*\) passed, [0-9]* failed, \([0-9]*\) expected failures.*/\1+\2/p' "$log" | bc)
printf '\nvalhil: %s passed, %s failed\n' "$((passed + ${vcan_passed:-0} + ${scen_passed:-0} + viewer_passed))" "$((failed + ${vcan_failed:-0}))"
