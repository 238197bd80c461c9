#!/bin/bash
# A nightly rerun of a small mosaic against what GDAL's own programs take for a part of it, all
# measured in the same minutes (docs/NIGHTLY.md, "Small mosaics"): for each round, a first run
# of `detect --zones --state` on a fresh state, the rerun that finds nothing changed (`up to
# date`), a rerun after one change to one source file (as in nightly-ratio.sh), then on the
# outputs the rerun published: `gdal_translate -of COG` of the COG (the options detect uses),
# `ogr2ogr` of the GeoPackage, `gdalinfo` of the changed file (a GDAL process that reads one
# header) and `BIN --version` (a process that loads GDAL and does nothing). Prints the medians
# and the rerun over each peer; stops at the first command that fails (its time would mean
# nothing). Asserts nothing.
# Needs Debian's python3-gdal for the edit; FILE and BLOCK as for nightly-ratio.sh.
#
#   scripts/nightly-peers.sh SCENE ROUNDS BIN
#   e.g. landing-sites synth --out d36 --tiles 6
#        FILE=dsm_2_2.tif BLOCK="100:200, 100:220" scripts/nightly-peers.sh d36 9 target/release/landing-sites
set -euo pipefail
scene=$1 rounds=$2 bin=$3
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
# shellcheck source=edit-block.sh
. "$(dirname "$0")/edit-block.sh"
# Milliseconds a command takes, its output dropped.
ms() {
  local t0
  t0=$(date +%s%N)
  "$@" > /dev/null 2>&1 || { echo "failed: $*" >&2; exit 1; }
  echo $((($(date +%s%N) - t0) / 1000000))
}
median() { printf '%s\n' "$@" | sort -n | sed -n "$((($# + 1) / 2))p"; }
run=("$bin" detect --dsm "$scene/dsm" --dtm "$scene/dtm" --out "$work/o.tif"
  --zones "$work/z.gpkg" --state "$work/st" -q)
firsts=() same=() reruns=() cogs=() gpkgs=() infos=() versions=()
for i in $(seq 1 "$rounds"); do
  rm -rf "$work/st" "$work/o.tif" "$work/z.gpkg"
  firsts+=("$(ms "${run[@]}")")
  same+=("$(ms "${run[@]}")")
  if [ $((i % 2)) = 1 ]; then edit 12; else edit -12; fi
  reruns+=("$(ms "${run[@]}")")
  rm -f "$work/peer.tif" "$work/peer.gpkg"
  cogs+=("$(ms gdal_translate -q -of COG -co COMPRESS=DEFLATE -co LEVEL=1 -co BLOCKSIZE=512 \
    -co OVERVIEW_RESAMPLING=NEAREST "$work/o.tif" "$work/peer.tif")")
  gpkgs+=("$(ms ogr2ogr -f GPKG "$work/peer.gpkg" "$work/z.gpkg")")
  infos+=("$(ms gdalinfo "$scene/dsm/${FILE:-dsm_3_2.tif}")")
  versions+=("$(ms "$bin" --version)")
done
[ $((rounds % 2)) = 1 ] && edit -12 # back as it was
f=$(median "${firsts[@]}") r=$(median "${reruns[@]}") c=$(median "${cogs[@]}") g=$(median "${gpkgs[@]}") n=$(median "${infos[@]}")
u=$(median "${same[@]}") v=$(median "${versions[@]}")
echo "$scene, medians of $rounds: first run $f ms, rerun $r ms (up to date: $u ms), gdal_translate -of COG $c ms, ogr2ogr $g ms, gdalinfo $n ms, --version $v ms"
echo "rerun / first $(echo "scale=3; $r / $f" | bc); rerun / COG copy $(echo "scale=2; $r / $c" | bc); rerun / (COG copy + ogr2ogr) $(echo "scale=2; $r / ($c + $g)" | bc); rerun / gdalinfo $(echo "scale=2; $r / $n" | bc)"
