#!/usr/bin/python3
"""What SQLite charges to index a zones file's boxes one by one (docs/PERFORMANCE.md run AA):
the boxes of both layers of FILE.gpkg inserted into an in-memory R-tree in fid order, then in
a random order, against the same rows into a plain table. Prints seconds and microseconds per
box. Asserts nothing.

    /usr/bin/python3 scripts/rtree-costs.py FILE.gpkg

Needs Debian's python3-gdal (the first python3 on PATH may lack GDAL)."""
import random, sqlite3, sys, time
from osgeo import ogr

ds = ogr.Open(sys.argv[1])
print('SQLite', sqlite3.sqlite_version)
for name in ['landing_zones', 'touchdown']:
    rows = [(f.GetFID(),) + f.GetGeometryRef().GetEnvelope() for f in ds.GetLayerByName(name)]
    shuffled = rows[:]
    random.Random(1).shuffle(shuffled)
    for label, table, data in [('R-tree, fid order', 'rtree', rows),
                               ('R-tree, random order', 'rtree', shuffled),
                               ('plain table', 'plain', rows)]:
        con = sqlite3.connect(':memory:')
        if table == 'rtree':
            con.execute('CREATE VIRTUAL TABLE t USING rtree(id, minx, maxx, miny, maxy)')
        else:
            con.execute('CREATE TABLE t(id INTEGER PRIMARY KEY, a, b, c, d)')
        start = time.perf_counter()
        con.executemany('INSERT INTO t VALUES (?, ?, ?, ?, ?)', data)
        con.commit()
        s = time.perf_counter() - start
        print(f'{name}: {len(data)} boxes, {label}: {s:.3f} s, {1e6 * s / max(len(data), 1):.1f} µs each')
