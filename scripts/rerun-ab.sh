#!/bin/bash
# Reruns of `detect --zones --state` under several settings, alternating, each after one change
# to one source file (FILE, BLOCK as in nightly-ratio.sh): each setting keeps its own state,
# made by a first run that is not timed. Prints each setting's rerun times and their median, and
# the median CPU time (user + sys) of its reruns. With FIRST=1, first runs instead: each timed
# run on a fresh state, nothing edited (docs/PERFORMANCE.md run AC).
# A setting is an environment assignment (X=1 for none) and a binary. docs/PERFORMANCE.md run R.
#
#   scripts/rerun-ab.sh SCENE ROUNDS ENV BIN [ENV BIN]...
#   e.g. scripts/rerun-ab.sh m36 10 X=1 target/release/landing-sites \
#          GLIBC_TUNABLES=glibc.malloc.hugetlb=1 target/release/landing-sites
set -euo pipefail
scene=$1 n=$2
shift 2
cfgs=()
while [ $# -gt 1 ]; do cfgs+=("$1|$2"); shift 2; done
w=$(mktemp -d)
trap 'rm -rf "$w"' EXIT
# shellcheck source=edit-block.sh
. "$(dirname "$0")/edit-block.sh"
run() { /usr/bin/time -f "%U %S" -o "$w/cpu" env $2 "$3" detect --dsm "$scene/dsm" --dtm "$scene/dtm" --out "$w/o$1.tif" --zones "$w/z$1.gpkg" --state "$w/st$1" -q > /dev/null 2>&1; }
for i in "${!cfgs[@]}"; do IFS='|' read -r e b <<< "${cfgs[$i]}"; run "$i" "$e" "$b"; done
declare -A times cpu
s=12
first=${FIRST:-}
for _ in $(seq 1 "$n"); do
  if [ -z "$first" ]; then
    edit $s
    s=$((-s))
  fi
  for i in "${!cfgs[@]}"; do
    IFS='|' read -r e b <<< "${cfgs[$i]}"
    [ -n "$first" ] && rm -rf "$w/st$i" "$w/o$i.tif" "$w/z$i.gpkg"
    a=$(date +%s%N); run "$i" "$e" "$b"; z=$(date +%s%N)
    times[$i]="${times[$i]:-} $(( (z - a) / 1000000 ))"
    cpu[$i]="${cpu[$i]:-} $(awk '{printf "%d", ($1 + $2) * 1000}' "$w/cpu")"
  done
done
[ $s = -12 ] && edit -12
what=reruns
[ -n "$first" ] && what="first runs"
for i in "${!cfgs[@]}"; do
  med=$(echo ${times[$i]} | tr ' ' '\n' | sort -n | awk '{a[NR]=$1} END{print a[int((NR+1)/2)]}')
  cmed=$(echo ${cpu[$i]} | tr ' ' '\n' | sort -n | awk '{a[NR]=$1} END{print a[int((NR+1)/2)]}')
  echo "${cfgs[$i]}: median ${med} ms (CPU, user + sys: ${cmed} ms), $what (ms):${times[$i]}"
done
