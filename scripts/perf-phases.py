#!/usr/bin/python3
# Where a run's CPU goes, by module (docs/NIGHTLY.md, "The tile side on a 3 × 3 mosaic"): reads
# `perf script -F tid,time,ip,sym,dso` of a `perf record -F 4000 -g --call-graph dwarf` run and
# prints, per 10 ms of the run, the leading landing_sites modules (or the library, outside
# them), then the milliseconds of CPU each took (HZ: the `perf record -F` rate, 4000 unless given).
#
#   perf record -q -F 4000 -g --call-graph dwarf,16384 -o run.perf -- landing-sites detect ...
#   perf script -i run.perf -F tid,time,ip,sym,dso > run.txt
#   /usr/bin/python3 scripts/perf-phases.py run.txt [BUCKET_SECONDS [HZ [MODULE]]]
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
HZ=float(sys.argv[3]) if len(sys.argv)>3 else 4000.0
print(f"total by phase (ms CPU, {HZ:.0f} samples a second):")
for k,v in tot.most_common(25): print(f"  {v*1000/HZ:7.1f} {k}")
# With MODULE (e.g. io::cog): that module's innermost functions by CPU, where its time went.
if len(sys.argv) > 4:
    mod = 'landing_sites::' + sys.argv[4] + '::'
    fns = collections.Counter()
    for s in samples:
        inner = [f for f in s[2] if mod in f]
        if inner:
            fns[re.sub(r'\+0x\S*|\s*\(.*\)\s*$', '', inner[0])[:110]] += 1
    print(f"{sys.argv[4]} by function (ms CPU):")
    for k, v in fns.most_common(15): print(f"  {v*1000/HZ:7.1f} {k}")
