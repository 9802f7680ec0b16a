#!/usr/bin/env bash
# Shows the fresh-machine condition of issue 12: the default `strata` needs no system library.
#   - its dependency tree has no FFmpeg binding or libclang/bindgen (rav1d's build script links
#     nasm-rs, but calls it only with strata-data's `asm` feature, which is off by default);
#   - it builds with pkg-config finding nothing (PKG_CONFIG_LIBDIR=/nonexistent);
#   - the binary links no FFmpeg / dav1d library;
#   - it runs `demo`, and reads and decodes the AV1 LeRobot v3.0 fixture dataset with its own
#     Rust decoder (`dataset validate` decodes every frame, `dataset frame` writes one as PNG).
# Uses the dev profile (the suite's target dir, so it costs no second build); the README's
# `cargo run --release` differs only in optimisation. Called by tools/test.sh.
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
cd "$repo"
die() { printf 'check_fresh_build: %s\n' "$*" >&2; exit 1; }
export PKG_CONFIG_LIBDIR=/nonexistent PKG_CONFIG_PATH=

tree=$(cargo tree -p strata-cli -e normal,build --prefix none)
for crate in ffmpeg-sys-next ffmpeg-next clang-sys bindgen; do
    if grep -q "^$crate v" <<<"$tree"; then
        die "the default strata-cli build depends on $crate (it needs a system library or tool)"
    fi
done

cargo build -p strata-cli
bin="${CARGO_TARGET_DIR:-$repo/target}/debug/strata"
if ldd "$bin" | grep -E 'lib(av|sw|postproc|dav1d|clang)'; then
    die "$bin links a system video library (above)"
fi

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cd "$work" # the binary must not need the repository as its working folder
"$bin" demo >"$work/demo.txt" || die "strata demo failed: $(tail -5 "$work/demo.txt")"
ds="$repo/tests/fixtures/lerobot_av1_v3"
"$bin" dataset info "$ds" | tee "$work/info.txt"
grep -q "av1" "$work/info.txt" || die "strata dataset info does not report the AV1 cameras of $ds"
"$bin" dataset validate "$ds" || die "strata dataset validate $ds failed"
"$bin" dataset frame "$ds" --index 0 --out "$work/frame.png"
[ -s "$work/frame.png" ] || die "strata dataset frame wrote nothing"
echo "check_fresh_build: default build OK (no system library; demo runs; AV1 dataset decodes)"
