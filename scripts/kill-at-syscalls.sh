#!/bin/bash
# What a killed run leaves (engine::workdir): SIGKILLs `detect` at each call of SYSCALL in turn
# (strace's fault injection, counted on the main thread), lets the next run sweep, and prints
# what is still beside --out after it. Asserts nothing; tests/nightly.rs has the test.
#
#   scripts/kill-at-syscalls.sh BIN SCENE SYSCALL     e.g. ... target/release/landing-sites d36 unlinkat
set -euo pipefail
bin=$1 scene=$2 call=$3
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
run=("$bin" detect --dsm "$scene/dsm" --dtm "$scene/dtm" --out "$out/out.tif" -q ${EXTRA:-})
"${run[@]}" > /dev/null 2>&1 || true
strace -f -c -e trace="$call" -o "$out/count" "${run[@]}" > /dev/null 2>&1 || true
total=$(awk -v s="$call" '$NF == s { print $4 }' "$out/count")
left=0
for n in $(seq 1 "${total:-0}"); do
  strace -f -o /dev/null -e trace="$call" -e inject="$call:signal=SIGKILL:when=$n" "${run[@]}" > /dev/null 2>&1 || true
  "${run[@]}" > /dev/null 2>&1 || true # the next run sweeps
  stray=$(ls -A "$out" | grep landing-sites || true)
  if [ -n "$stray" ]; then
    left=$((left + 1))
    echo "killed at $call #$n: left $stray"
    rm -rf "$out"/.*landing-sites*
  fi
done
echo "$call: $left of ${total:-0} kills left something"
