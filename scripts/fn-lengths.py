#!/usr/bin/env python3
"""Lists Rust functions in src/ longer than a limit (default 120 lines, signature to closing
brace), longest first; exits 1 when any is over. Used by `make lint`."""
import re, sys, pathlib

limit = int(sys.argv[1]) if len(sys.argv) > 1 else 120
fn_re = re.compile(r'^\s*(pub(\([^)]*\))?\s+)?(const\s+)?(unsafe\s+)?(extern\s+"C"\s+)?fn\s+(\w+)')
over = []
for path in sorted(pathlib.Path('src').rglob('*.rs')):
    lines = path.read_text().split('\n')
    i = 0
    while i < len(lines):
        m = fn_re.match(lines[i])
        if not m:
            i += 1
            continue
        # Find the opening brace of the body (or a `;` for a declaration).
        depth, j, started = 0, i, False
        while j < len(lines):
            code = re.sub(r'//.*', '', lines[j])
            code = re.sub(r'"(\\.|[^"\\])*"', '""', code)
            for ch in code:
                if ch == '{':
                    depth += 1
                    started = True
                elif ch == '}':
                    depth -= 1
            if not started and code.rstrip().endswith(';'):
                break
            if started and depth == 0:
                break
            j += 1
        n = j - i + 1
        if started and n > limit:
            over.append((n, f'{path}:{i + 1}', m.group(6)))
        i += 1
for n, where, name in sorted(over, reverse=True):
    print(f'{n:5} {where} {name}')
sys.exit(1 if over else 0)
