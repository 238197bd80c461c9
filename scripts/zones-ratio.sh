#!/bin/bash
# Issue 12's "--zones within 2 x detect" on 72 Mpx pairs of the three synthetic landscapes
# (docs/PERFORMANCE.md, run V): makes each pair once under DIR (8485 x 8485 px, seed 11), then
# per landscape RUNS rounds of `detect` and `detect --zones` under /usr/bin/time for each
# binary in turn (so all see the same load); prints each run, each binary's medians and their
# ratio. Asserts nothing.
#
#   scripts/zones-ratio.sh DIR RUNS BIN...
#   e.g. scripts/zones-ratio.sh /tmp/b72 5 target/release/landing-sites /tmp/ls-base
set -euo pipefail
dir=$1 runs=$2
shift 2
mkdir -p "$dir"
for land in rolling urban mountain; do
  [ -f "$dir/$land/dsm.tif" ] ||
    "$1" synth --out "$dir/$land" --size 8485 8485 --landscape "$land" --seed 11 > /dev/null 2>&1
done
timed() {
  /usr/bin/time -f "%e %M" -o "$dir/time" "$@" > /dev/null 2>&1 || { echo "failed: $*" >&2; exit 1; }
  cat "$dir/time"
}
median() { printf '%s\n' "$@" | sort -n | sed -n "$(( ($# + 1) / 2 ))p"; }
for land in rolling urban mountain; do
  declare -A plain=() zones=()
  for i in $(seq 1 "$runs"); do
    for bin in "$@"; do
      run=("$bin" detect -q --dsm "$dir/$land/dsm.tif" --dtm "$dir/$land/dtm.tif")
      a=$(timed "${run[@]}" --out "$dir/o.tif")
      z=$(timed "${run[@]}" --out "$dir/oz.tif" --zones "$dir/z.gpkg" --summary "$dir/s.json")
      plain[$bin]+="${a% *} " zones[$bin]+="${z% *} "
      echo "$land run $i $bin: detect ${a% *} s, ${a#* } KB; --zones ${z% *} s, ${z#* } KB"
    done
  done
  n=$(/usr/bin/python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['landing_zones'])" "$dir/s.json")
  for bin in "$@"; do
    # shellcheck disable=SC2086
    pm=$(median ${plain[$bin]}) zm=$(median ${zones[$bin]})
    echo "$land ($n zones) $bin: medians detect $pm s, --zones $zm s, ratio $(echo "scale=2; $zm / $pm" | bc)"
  done
  unset plain zones
done
