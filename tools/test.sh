#!/usr/bin/env bash
# The test suite, doing its own setup, on a fresh Debian machine with only the Rust toolchain
# (run as root, or as a user with sudo): README.md's second command, and what .ci/run calls.
#
#   1. Debian packages the tests need: libosmesa6 (MuJoCo's offscreen rendering in the LIBERO
#      tests) and the ffmpeg CLI (the dataset writer encodes camera videos with it). The strata
#      build itself needs neither: it decodes AV1 in Rust.
#   2. The Python peers: target/openpi-venv (tests/openpi_client/requirements.txt: the real
#      openpi client, for the serving and msgpack interop tests) and target/libero-venv
#      (tools/libero/make_venv.sh: LIBERO, MuJoCo 2.3.7, ~2 GB).
#   3. The fresh-build check: the default `strata` builds with pkg-config finding nothing, links
#      no FFmpeg library, runs `demo` and reads the AV1 LeRobot fixture dataset.
#   4. cargo test --workspace.
# A prerequisite it cannot install is an error that names it; no test is skipped for lack of one.
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
cd "$repo"
step() { printf '\n== tools/test.sh: %s\n' "$*" >&2; }
die() { printf 'tools/test.sh: %s\n' "$*" >&2; exit 1; }

step "Debian packages"
need=()
for pkg in libosmesa6 ffmpeg; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need+=("$pkg")
done
if [ ${#need[@]} -gt 0 ]; then
    if [ "$(id -u)" -eq 0 ]; then sudo=(); elif command -v sudo >/dev/null; then sudo=(sudo); else
        die "missing Debian packages: ${need[*]} (run as root, or install them: apt-get install -y ${need[*]})"
    fi
    export DEBIAN_FRONTEND=noninteractive
    "${sudo[@]}" apt-get update -qq || die "apt-get update failed (needed for: ${need[*]})"
    "${sudo[@]}" apt-get install -y -qq "${need[@]}" >/dev/null || die "apt-get install ${need[*]} failed"
fi
command -v python3 >/dev/null || die "python3 is missing (apt-get install -y python3 python3-venv)"

step "Python peers"
venv_ok() { [ -x "$1/bin/python" ] && cmp -s "$2" "$1/.strata-requirements.txt"; }
openpi=target/openpi-venv
if ! venv_ok "$openpi" tests/openpi_client/requirements.txt; then
    python3 -m venv "$openpi" || die "python3 -m venv failed (apt-get install -y python3-venv)"
    "$openpi/bin/python" -m pip install -q --disable-pip-version-check \
        -r tests/openpi_client/requirements.txt || die "pip could not install openpi-client (PyPI)"
    cp tests/openpi_client/requirements.txt "$openpi/.strata-requirements.txt"
fi
tools/libero/make_venv.sh target/libero-venv || die "tools/libero/make_venv.sh target/libero-venv failed"
export STRATA_OPENPI_PYTHON="$repo/$openpi/bin/python"
export STRATA_LIBERO_PYTHON="$repo/target/libero-venv/bin/python"

export PKG_CONFIG_LIBDIR=/nonexistent PKG_CONFIG_PATH=  # as on a machine without system -dev packages
step "fresh-build check (default features, no system library)"
tools/check_fresh_build.sh

step "cargo test --workspace"
cargo test --workspace
