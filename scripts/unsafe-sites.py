#!/usr/bin/env python3
"""Counts the `unsafe` sites in src/ (blocks, functions, impls) and checks that each has a
SAFETY comment (or, for an `unsafe fn`, a `# Safety` doc section) in the lines just above it.
Prints every site; exits 1 when one lacks its comment or there are more than the limit
(default 25). Used by `make lint`."""
import re, sys, pathlib

limit = int(sys.argv[1]) if len(sys.argv) > 1 else 25
site = re.compile(r'\bunsafe\b')
sites, missing = 0, []
for path in sorted(pathlib.Path('src').rglob('*.rs')):
    lines = path.read_text().split('\n')
    for i, line in enumerate(lines):
        code = re.sub(r'//.*', '', line)
        code = re.sub(r'"(\\.|[^"\\])*"', '""', code)
        if not site.search(code):
            continue
        sites += 1
        above = '\n'.join(lines[max(0, i - 6):i + 1])
        ok = 'SAFETY' in above or '# Safety' in above
        print(f'{"ok  " if ok else "MISS"} {path}:{i + 1}: {line.strip()}')
        if not ok:
            missing.append(f'{path}:{i + 1}')
print(f'{sites} unsafe sites (limit {limit}), {len(missing)} without a SAFETY comment')
sys.exit(1 if missing or sites > limit else 0)
