#!/usr/bin/env bash
# Build dist/tether-agent: one executable file (a PEX zipapp) holding tether's robot side
# (`tether agent`, `router`, `estop`) and its dependencies, pinned by
# deploy/robot-constraints.txt. It needs only a CPython 3.11 on the robot (Debian bookworm's
# /usr/bin/python3.11); on its first run it unpacks its wheels into $PEX_ROOT (default
# ~/.cache/pex; the systemd unit sets /var/cache/tether/pex).
#
# Usage: deploy/build-agent-binary.sh [--arch ARCH [--glibc 2.N]] [--out FILE]
#   --arch ARCH   build for a robot of another CPU, e.g. aarch64 (Raspberry Pi 4/5, Jetson):
#                 CPython 3.11 on glibc 2.N (default 2.36, Debian bookworm); the wheels are
#                 the binary ones for manylinux_2_N down to manylinux_2_17 (a "complete
#                 platform" for pex, written from packaging.tags). Default: this machine.
#   --out FILE    default dist/tether-agent (dist/tether-agent-ARCH with --arch)
# Environment: PEX (default: the repo's .venv/bin/pex, else pex on PATH; `pip install pex`),
#   PYTHON (for the platform file; default the repo's .venv/bin/python, else python3),
#   TETHER_AGENT_SHEBANG (default '/usr/bin/env python3.11').
#
# Wheels come from the package index pip is configured with (pex --use-pip-config). The
# tree is copied to a scratch folder first, so the build leaves no build/ or *.egg-info.
set -euo pipefail

die() { echo "build-agent-binary: error: $*" >&2; exit 1; }
say() { echo "build-agent-binary: $*" >&2; }

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(cd "$HERE/.." && pwd)"
ARCH=""
GLIBC="2.36"
OUT=""
while (($#)); do
    case "$1" in
        --arch) (($# >= 2)) || die "--arch needs a value"; ARCH="$2"; shift 2 ;;
        --glibc) (($# >= 2)) || die "--glibc needs a value"; GLIBC="$2"; shift 2 ;;
        --out) (($# >= 2)) || die "--out needs a file"; OUT="$2"; shift 2 ;;
        -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; exit 0 ;;
        *) die "unknown argument '$1' (--arch ARCH, --glibc 2.N, --out FILE)" ;;
    esac
done
[[ -z "$ARCH" || "$ARCH" =~ ^(x86_64|aarch64|armv7l|ppc64le|s390x)$ ]] || die "--arch: x86_64, aarch64, armv7l, ppc64le or s390x, got '$ARCH'"
[[ "$GLIBC" =~ ^2\.([0-9]+)$ ]] && ((${BASH_REMATCH[1]} >= 17)) || die "--glibc: 2.17 or newer, got '$GLIBC'"
if [[ -z "$OUT" ]]; then
    if [[ -n "$ARCH" ]]; then OUT="$REPO/dist/tether-agent-$ARCH"; else OUT="$REPO/dist/tether-agent"; fi
fi
if [[ -z "${PYTHON:-}" ]]; then
    if [[ -x "$REPO/.venv/bin/python" ]]; then PYTHON="$REPO/.venv/bin/python"; else PYTHON=python3; fi
fi
if [[ -z "${PEX:-}" ]]; then
    if [[ -x "$REPO/.venv/bin/pex" ]]; then PEX="$REPO/.venv/bin/pex"; else PEX="$(command -v pex || true)"; fi
fi
[[ -n "$PEX" && -x "$PEX" ]] || die "pex not found (pip install pex, or make setup)"
SHEBANG="${TETHER_AGENT_SHEBANG:-/usr/bin/env python3.11}"

TMP="$(mktemp -d "${TMPDIR:-/tmp}/tether-agent-binary.XXXXXX")"
trap 'rm -rf "$TMP"' EXIT
tar -C "$REPO" -c \
    --exclude=./.git --exclude=./.venv --exclude=./wheelhouse --exclude=./results \
    --exclude=./build --exclude=./dist --exclude='*.egg-info' --exclude=__pycache__ \
    --exclude=./.hypothesis --exclude=./.pytest_cache --exclude=./docs . |
    tar -C "$TMP" -x
mkdir -p "$(dirname "$OUT")"
# --jobs 1: one resolve at a time. With two CPython 3.11 on the build host (the system's and
# a pyenv one) pex resolves for both in parallel, and once (2026-12-17) a wheel vanished
# from its download cache under the other resolve (FileNotFoundError in pip's copy).
args=("$TMP" -e agent.cli:main -o "$OUT.tmp" --python-shebang "$SHEBANG"
      --constraints "$REPO/deploy/robot-constraints.txt" --use-pip-config --no-compile --jobs 1)
if [[ -n "$ARCH" ]]; then
    # What CPython 3.11 on that CPU and glibc accepts: pex resolves for exactly these tags.
    "$PYTHON" - "$ARCH" "${GLIBC#2.}" "$TMP/platform.json" <<'PY' || die "cannot write the platform file (needs packaging)"
import json, sys
from packaging import tags
arch, newest, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
platforms = [f"manylinux_2_{minor}_{arch}" for minor in range(newest, 16, -1)] + [f"manylinux2014_{arch}", f"linux_{arch}"]
accepted = [*tags.cpython_tags((3, 11), abis=["cp311"], platforms=platforms), *tags.compatible_tags((3, 11), "cp311", platforms)]
markers = {"implementation_name": "cpython", "implementation_version": "3.11.2", "os_name": "posix",
           "platform_machine": arch, "platform_python_implementation": "CPython", "platform_release": "",
           "platform_system": "Linux", "platform_version": "", "python_full_version": "3.11.2",
           "python_version": "3.11", "sys_platform": "linux"}
json.dump({"marker_environment": markers, "compatible_tags": [str(tag) for tag in accepted]}, open(out, "w"))
PY
    args+=(--complete-platform "$TMP/platform.json")
else
    args+=(--interpreter-constraint "CPython==3.11.*")
fi
start=$SECONDS
if ! SOURCE_DATE_EPOCH=315532800 "$PEX" "${args[@]}" >"$TMP/pex.log" 2>&1; then
    grep -v '^WARNING: Location' "$TMP/pex.log" | tail -n 20 >&2
    die "pex failed"
fi
mv -f "$OUT.tmp" "$OUT"
say "built $OUT: $(( $(stat -c %s "$OUT") / 1000000 )) MB in $((SECONDS - start)) s${ARCH:+ for $ARCH, glibc >= $GLIBC}"
