#!/usr/bin/python3
# Where a run's CPU goes, by module (docs/NIGHTLY.md, "The tile side on a 3 × 3 mosaic"): reads
# `perf script -F tid,time,ip,sym,dso` of a `perf record -F 4000 -g --call-graph dwarf` run and
# prints, per 10 ms of the run, the leading landing_sites modules (or the library, outside
# them), then the milliseconds of CPU each took (at 4 kHz, 4 samples a millisecond).
#
#   perf record -q -F 4000 -g --call-graph dwarf,16384 -o run.perf -- landing-sites detect ...
#   perf script -i run.perf -F tid,time,ip,sym,dso > run.txt
#   /usr/bin/python3 scripts/perf-phases.py run.txt [BUCKET_SECONDS]
import sys, re, collections
# timeline: per 10 ms bucket, per thread, the innermost landing_sites frame (phase) or dso
samples=[];cur=None
for line in open(sys.argv[1]):
    if not line.strip():
        if cur: samples.append(cur); cur=None
        continue
    m=re.match(r'^\s*(\d+)\s+(\d+\.\d+):', line)
    if m: cur=(int(m.group(1)), float(m.group(2)), []); continue
    p=line.strip().split(None,1)
    if cur and len(p)>1: cur[2].append(p[1])
if cur: samples.append(cur)
t0=min(s[1] for s in samples); t1=max(s[1] for s in samples)
print(f"span {1e3*(t1-t0):.1f} ms, {len(samples)} samples")
def phase(fr):
    ls=[f for f in fr if 'landing_sites::' in f]
    for f in ls:
        # prefer most specific (innermost) known module
        m=re.search(r'landing_sites::([a-z_]+)::([a-z_]+)',f)
        if m: return m.group(1)+'::'+m.group(2)
    d=fr[-1] if fr else '?'
    m=re.search(r'\(([^)]*)\)\s*$', fr[0] if fr else '')
    return 'nolib:'+(m.group(1).split('/')[-1] if m else '?')
B=float(sys.argv[2]) if len(sys.argv)>2 else 0.01
tot=collections.Counter()
bk=collections.defaultdict(collections.Counter)
for s in samples:
    ph=phase(s[2]); tot[ph]+=1
    bk[int((s[1]-t0)/B)][ph]+=1
for b in sorted(bk):
    c=bk[b]; print(f"{b*B*1e3:6.0f} ms n={sum(c.values()):4d} "+", ".join(f"{k}:{v}" for k,v in c.most_common(4)))
print("total by phase (ms CPU at 4 kHz):")
for k,v in tot.most_common(25): print(f"  {v/4:7.1f} {k}")
