#!/bin/bash
# When each step of one run starts and ends, in milliseconds from exec (docs/NIGHTLY.md, "Where
# a small mosaic's rerun goes"): runs the command under `strace --seccomp-bpf` (only the traced
# calls stop, so the run is slowed little) with `-v` added, and prints the time of each line
# the run wrote to stderr, then of its exit. Run it once for a first run and once for a rerun.
#
#   scripts/phase-timeline.sh landing-sites detect --dsm q9/dsm --dtm q9/dtm --out o.tif ...
set -euo pipefail
log=$(mktemp)
trap 'rm -f "$log"' EXIT
strace --seccomp-bpf -f -tt -e trace=write,execve,exit_group -s 80 -o "$log" "$@" -v 2> /dev/null
/usr/bin/python3 - "$log" <<'PY'
import re, sys
def ms(stamp):
    h, m, s = stamp.split(":")
    return (float(h) * 3600 + float(m) * 60 + float(s)) * 1000
t0, name = None, ""
for line in open(sys.argv[1]).read().splitlines():
    parts = line.split(None, 2)
    if len(parts) < 3:
        continue
    t = ms(parts[1])
    t0 = t if t0 is None else t0
    if parts[2].startswith("exit_group"):
        print("%7.1f exit" % (t - t0))
        continue
    m = re.match(r'write\(2, "(.*?)"(\.\.\.)?, \d+', parts[2])
    if not m:
        continue
    text = m.group(1)
    if " info: " in text:
        print("%7.1f %s" % (t - t0, text.split(" info: ", 1)[1][:100]))
    elif text.startswith(("started", "done")):
        # A progress line is written in pieces: its stamp, its name, ": ", then this.
        print("%7.1f %s: %s" % (t - t0, name, text[:60]))
    elif re.fullmatch(r"[A-Za-z][A-Za-z0-9 ]*", text):
        name = text
PY
