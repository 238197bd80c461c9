#!/bin/bash
# Issue 12's nightly ratio (docs/NIGHTLY.md): for each round and each binary, a first run of
# `detect --zones --state` on a fresh state, then three reruns, each after one change to one
# source file (a 120 × 140 px block of dsm_3_2.tif raised or lowered 12 m); prints the first
# run, the reruns and the median rerun over the first. Binaries alternate, so both see the
# same load. Needs Debian's python3-gdal for the edit. FILE and BLOCK choose another file and
# block (for files smaller than 640 px: FILE=dsm_1_1.tif BLOCK="100:220, 200:340"). VRT=1
# gives the scene's VRTs (`SCENE/dsm.vrt`, `dtm.vrt`, as `synth` writes them) instead of its
# folders.
#
#   scripts/nightly-ratio.sh SCENE ROUNDS [--plain] BIN...
#   e.g. landing-sites synth --out m36 --size 6000 6000 --tiles 6 --seed 8
#        scripts/nightly-ratio.sh m36 5 target/release/landing-sites
set -euo pipefail
scene=$1 rounds=$2
shift 2
plain=no
if [ "${1:-}" = "--plain" ]; then plain=yes; shift; fi
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
# shellcheck source=edit-block.sh
. "$(dirname "$0")/edit-block.sh"
timed() {
  /usr/bin/time -f "%e" -o "$work/time" "$@" > /dev/null 2>&1 || { echo "failed: $*" >&2; exit 1; }
  cat "$work/time"
}
for _ in $(seq 1 "$rounds"); do
  for bin in "$@"; do
    rm -rf "$work/st" "$work/o.tif" "$work/z.gpkg"
    zones=()
    [ "$plain" = no ] && zones=(--zones "$work/z.gpkg")
    ext=""
    [ "${VRT:-}" = 1 ] && ext=.vrt
    run=("$bin" detect --dsm "$scene/dsm$ext" --dtm "$scene/dtm$ext" --out "$work/o.tif" "${zones[@]}" --state "$work/st" -q ${EXTRA:-})
    first=$(timed "${run[@]}")
    reruns=()
    for i in 1 2 3; do
      if [ $((i % 2)) = 1 ]; then edit 12; else edit -12; fi
      reruns+=("$(timed "${run[@]}")")
    done
    edit -12 # back as it was
    median=$(printf '%s\n' "${reruns[@]}" | sort -n | sed -n 2p)
    echo "$scene $bin first $first reruns ${reruns[*]} ratio $(echo "scale=3; $median / $first" | bc)"
  done
done
