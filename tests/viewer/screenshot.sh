#!/usr/bin/env bash
# A screenshot of the Rerun viewer showing a valhil recording, with the recording's own layout
# (its blueprint), at the end of the recording; and a smoke test of the viewer.
#
#   tests/viewer/screenshot.sh [RUN.rrd] [OUT.png]      # default: a fresh run, docs/viewer.png
#   tests/viewer/screenshot.sh --smoke [RUN.rrd] OUT.png  # + assert OUT.png is 1600x1000, not blank
#
# Without RUN.rrd it flies the default mission (deploy/sim.toml: VAL, 3.37 kg, ~94 s) with
# the release binaries, in a scratch directory, on a run prefix and shm CAN bus of its own;
# --smoke without RUN.rrd flies its first 15 s (RUN_DURATION). docs/viewer.png is made with
# no arguments. tests/run.sh runs the smoke test (step 4) with the test build's binaries.
#
# The viewer runs headless (`rerun --headless`: egui's offscreen harness, no X server and no
# Xvfb), rendering with Vulkan; on a machine without a GPU that is Mesa's lavapipe:
#   apt-get install --no-install-recommends mesa-vulkan-drivers libvulkan1
# and the rerun CLI with its Python SDK (tests/requirements.txt: rerun-sdk==0.36.3), the same
# version as the SDK that wrote the file.
#
# Environment: VALHIL_RERUN (the rerun CLI; default: `rerun` on PATH, then the venvs in
# ${VALHIL_CACHE:-~/.cache/valhil}), VALHIL_BIN (the directory of valhil and valhil-logger;
# default $CARGO_TARGET_DIR/release), VIEWER_SIZE (default 1600x1000), VIEWER_TIMEOUT
# (s, default 180), RUN_DURATION (s, cap on the mission flown when no .rrd is given).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/../.." && pwd)
cache=${VALHIL_CACHE:-$HOME/.cache/valhil}
size=${VIEWER_SIZE:-1600x1000}
timeout=${VIEWER_TIMEOUT:-180}

die() {
    printf 'screenshot.sh: %s\n' "$*" >&2
    exit 1
}

smoke=false
if [ "${1:-}" = --smoke ]; then
    smoke=true
    shift
    case $# in
    1) set -- "" "$1" ;;
    2) ;;
    *) die "usage: $0 --smoke [RUN.rrd] OUT.png" ;;
    esac
    RUN_DURATION=${RUN_DURATION:-15}
fi
case "${1:-}" in -h | --help)
    sed -n '2,/^set -e/p' "$0" | sed '$d; s/^# \{0,1\}//'
    exit 0
    ;;
esac
rrd=${1:-}
out=${2:-$repo/docs/viewer.png}

# --- what the viewer needs -------------------------------------------------------------
rerun=${VALHIL_RERUN:-}
if [ -z "$rerun" ]; then
    for c in "$(command -v rerun || true)" "$cache/venv-rerun/bin/rerun" "$cache/venv/bin/rerun"; do
        if [ -n "$c" ] && [ -x "$c" ]; then
            rerun=$c
            break
        fi
    done
fi
[ -n "$rerun" ] && [ -x "$rerun" ] ||
    die "no rerun CLI: pip install rerun-sdk==0.36.3 (tests/requirements.txt), or set VALHIL_RERUN"
version=$("$rerun" --version 2>/dev/null | awk 'NR == 1 {print $2}')
[ "$version" = 0.36.3 ] ||
    printf 'screenshot.sh: warning: %s is rerun %s; the logger writes 0.36.3\n' "$rerun" "${version:-?}" >&2
# The pip `rerun` is a Python entry point: its interpreter has rerun-sdk (ViewerClient) and
# Pillow. Any other rerun needs a Python with both beside it.
python=$(dirname "$rerun")/python
[ -x "$python" ] || python=python3
"$python" -c 'import rerun.experimental, PIL' 2>/dev/null ||
    die "$python lacks rerun-sdk/Pillow: use the rerun of a pip install rerun-sdk==0.36.3"

ldconfig=$(command -v ldconfig || echo /sbin/ldconfig)
# grep without -q: under pipefail, a grep that quits at the first match can kill ldconfig
# with SIGPIPE and fail the pipeline although the library is there.
if [ -x "$ldconfig" ] && ! "$ldconfig" -p | grep 'libvulkan\.so\.1' >/dev/null; then
    die "no Vulkan loader (libvulkan.so.1): apt-get install --no-install-recommends libvulkan1 mesa-vulkan-drivers"
fi
icds=$(ls /usr/share/vulkan/icd.d/*.json /etc/vulkan/icd.d/*.json 2>/dev/null || true)
if [ -n "${VK_ICD_FILENAMES:-}${VK_DRIVER_FILES:-}" ]; then
    : # the caller chose the driver
elif [ -z "$icds" ]; then
    die "no Vulkan driver (ICD) in /usr/share/vulkan/icd.d: apt-get install --no-install-recommends mesa-vulkan-drivers (lavapipe, software)"
fi

# --- the recording --------------------------------------------------------------------
scratch=
cleanup() { [ -z "$scratch" ] || rm -rf "$scratch"; }
trap cleanup EXIT
if [ -z "$rrd" ]; then
    bin=${VALHIL_BIN:-${CARGO_TARGET_DIR:-$repo/target}/release}
    for b in valhil valhil-logger; do
        [ -x "$bin/$b" ] ||
            die "no $bin/$b: cargo build --release --bin valhil --bin valhil-logger (or set VALHIL_BIN)"
    done
    scratch=$(mktemp -d /tmp/valhil-viewer.XXXXXX)
    # The built-in config with a run prefix and a CAN bus of this run's own: the default
    # shm:valhil bus is shared by every simulated run on the machine.
    tag=viewer$$
    sed -e "s/^bus = .*/bus = \"shm:$tag\"/" -e "s/^\[run\]$/[run]\nprefix = \"$tag\"/" \
        "$repo/deploy/sim.toml" >"$scratch/sim.toml"
    grep -q "^prefix = \"$tag\"" "$scratch/sim.toml" || die "could not make $scratch/sim.toml"
    rrd=$scratch/run.rrd
    args=(run --config "$scratch/sim.toml" --rrd "$rrd" --json)
    [ -z "${RUN_DURATION:-}" ] || args+=(--duration "$RUN_DURATION")
    echo "screenshot.sh: valhil ${args[*]} (in $scratch)"
    (cd "$scratch" && "$bin/valhil" "${args[@]}" >summary.json) ||
        die "valhil run failed (summary: $scratch/summary.json)"
    "$python" -c 'import json,sys; s=json.load(open(sys.argv[1])); print("screenshot.sh: run:", {k: s.get(k) for k in ("prefix","bus","duration_s","tracks","crashed","rms_xy_m","logger_samples","logger_lost_samples")})' \
        "$scratch/summary.json" || true
fi
[ -f "$rrd" ] || die "no recording $rrd"

mkdir -p "$(dirname "$out")"
start=$(date +%s%N)
"$python" "$here/screenshot.py" shot "$rerun" "$rrd" "$out" --size "$size" --timeout "$timeout"
if $smoke; then
    "$python" "$here/screenshot.py" check "$out" --size "$size"
    ms=$((($(date +%s%N) - start) / 1000000))
    printf 'screenshot.sh: smoke test passed in %d.%03d s\n' $((ms / 1000)) $((ms % 1000))
fi
