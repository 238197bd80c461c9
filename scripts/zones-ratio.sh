#!/bin/bash
# Issue 12's "--zones within 2 x detect" on 72 Mpx pairs of the three synthetic landscapes
# (docs/PERFORMANCE.md, run V): makes each pair once under DIR (8485 x 8485 px, seed 11), then
# per landscape five alternations of `detect` and `detect --zones` under /usr/bin/time; prints
# each run, the medians and their ratio. Asserts nothing.
#
#   scripts/zones-ratio.sh BIN DIR
#   e.g. scripts/zones-ratio.sh target/release/landing-sites /tmp/b72
set -euo pipefail
bin=$1 dir=$2
mkdir -p "$dir"
for land in rolling urban mountain; do
  [ -f "$dir/$land/dsm.tif" ] ||
    "$bin" synth --out "$dir/$land" --size 8485 8485 --landscape "$land" --seed 11 > /dev/null 2>&1
done
timed() { /usr/bin/time -f "%e %M" -o "$dir/time" "$@" > /dev/null 2>&1; cat "$dir/time"; }
for land in rolling urban mountain; do
  plain=() zones=()
  for i in 1 2 3 4 5; do
    run=("$bin" detect -q --dsm "$dir/$land/dsm.tif" --dtm "$dir/$land/dtm.tif")
    a=$(timed "${run[@]}" --out "$dir/o.tif")
    z=$(timed "${run[@]}" --out "$dir/oz.tif" --zones "$dir/z.gpkg" --summary "$dir/s.json")
    plain+=("${a% *}") zones+=("${z% *}")
    echo "$land run $i: detect ${a% *} s, ${a#* } KB; --zones ${z% *} s, ${z#* } KB"
  done
  pm=$(printf '%s\n' "${plain[@]}" | sort -n | sed -n 3p)
  zm=$(printf '%s\n' "${zones[@]}" | sort -n | sed -n 3p)
  n=$(/usr/bin/python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['landing_zones'])" "$dir/s.json")
  echo "$land: $n zones; medians: detect $pm s, --zones $zm s, ratio $(echo "scale=2; $zm / $pm" | bc)"
done
