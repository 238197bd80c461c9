#!/usr/bin/python3
"""Issue 12's "what will be checked", on mosaics the tests do not use: each bundled real scene
cut into k x k files (k random in 2..6), random --connectivity, --order, --min-radius and
format; a first run with --state, then two changes to random files (blocks at edges, so on
seams, or inside; raised or lowered), each followed by a --state rerun; then a clean run on another tiling (97-px tiles).
Checked: every feature valid (GEOS); features = components of class 1 in the COG (GDAL's own
polygonizer, an independent count) = the summary's landing_zones = touchdown points; the
rerun's features and COG equal the clean run's. Exit 1 on any failure.

    /usr/bin/python3 scripts/check-zones.py target/release/landing-sites SEED [WORKDIR]

Needs Debian's python3-gdal (the first python3 on PATH may lack GDAL)."""
import json, os, random, shutil, subprocess, sys
from osgeo import gdal, ogr
gdal.UseExceptions()
BIN = os.path.abspath(sys.argv[1])
seed = int(sys.argv[2]) if len(sys.argv) > 2 else 1
rnd = random.Random(seed)
D = os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', 'tests', 'data')
scenes = [
    ('athens', f'{D}/umep_athens/DSM.tif', f'{D}/umep_athens/DEM.tif'),
    ('kr', f'{D}/umep_goteborg_kronenhuset/DSM_KRbig.tif', f'{D}/umep_goteborg_kronenhuset/DEM_KRbig.tif'),
    ('ga', f'{D}/umep_gustav_adolfs/DSM_GA.tif', f'{D}/umep_gustav_adolfs/DEM_GA.tif'),
    ('gvc', f'{D}/umep_gvc/DSM_GVC_1m.tif', f'{D}/umep_gvc/DEM_GVC_1m.tif'),
]
root = sys.argv[3] if len(sys.argv) > 3 else '/tmp/check-zones'
shutil.rmtree(root, ignore_errors=True)


def split(src, out, k):
    os.makedirs(out)
    ds = gdal.Open(src)
    w, h = ds.RasterXSize, ds.RasterYSize
    xs = [w * i // k for i in range(k + 1)]
    ys = [h * i // k for i in range(k + 1)]
    names = []
    for j in range(k):
        for i in range(k):
            n = f'{out}/t_{j}_{i}.tif'
            gdal.Translate(n, ds, srcWin=[xs[i], ys[j], xs[i + 1] - xs[i], ys[j + 1] - ys[j]],
                           creationOptions=['TILED=YES', 'COMPRESS=DEFLATE'])
            names.append(n)
    return names


def run(args):
    r = subprocess.run([BIN, 'detect', '-q'] + args, capture_output=True, text=True)
    if r.returncode != 0:
        print('FAILED', args, r.stderr)
        sys.exit(1)


def features(path):
    ds = ogr.Open(path)
    out = {}
    for li in range(ds.GetLayerCount()):
        lyr = ds.GetLayer(li)
        lyr.ResetReading()
        rows = []
        for f in lyr:
            g = f.GetGeometryRef()
            rows.append((tuple(f.GetField(i) for i in range(f.GetFieldCount())),
                         g.ExportToWkb() if g else None, g.IsValid() if g else None))
        # As a set: the order of features follows the tiling (tile by tile, then seams).
        out[lyr.GetName()] = sorted(rows, key=repr)
    return out


def components(cog, conn):
    ds = gdal.Open(cog)
    b = ds.GetRasterBand(1)
    a = b.ReadAsArray()
    mem = gdal.GetDriverByName('MEM').Create('', ds.RasterXSize, ds.RasterYSize, 1, gdal.GDT_Byte)
    mem.GetRasterBand(1).WriteArray((a == 1).astype('uint8'))
    drv = ogr.GetDriverByName('Memory')
    vds = drv.CreateDataSource('m')
    lyr = vds.CreateLayer('p')
    lyr.CreateField(ogr.FieldDefn('v', ogr.OFTInteger))
    opts = ['8CONNECTED=8'] if conn == 8 else []
    gdal.Polygonize(mem.GetRasterBand(1), mem.GetRasterBand(1), lyr, 0, opts)
    n = sum(1 for f in lyr if f.GetField(0) == 1)
    del lyr, vds, mem, ds
    return n


def checksum(cog):
    ds = gdal.Open(cog)
    return ds.GetRasterBand(1).Checksum()


fails = 0
for name, dsm, dtm in scenes:
    k = rnd.randint(2, 6)
    conn = rnd.choice([8, 4])
    fmt = rnd.choice(['gpkg', 'gpkg', 'fgb', 'geojson'])
    extra = ['--connectivity', str(conn)]
    if rnd.random() < 0.3:
        extra += ['--order', 'paper']
    if rnd.random() < 0.3:
        extra += ['--min-radius', '3']
    base = f'{root}/{name}'
    dsms = split(dsm, f'{base}/dsm', k)
    split(dtm, f'{base}/dtm', k)
    A, B = f'{base}/A', f'{base}/B'
    os.makedirs(A); os.makedirs(B)
    common = ['--dsm', f'{base}/dsm', '--dtm', f'{base}/dtm'] + extra
    run(common + ['--out', f'{A}/o.tif', '--zones', f'{A}/z.{fmt}', '--state', f'{A}/st',
                  '--summary', f'{A}/s.json'])
    # One file changed twice: a raised block somewhere (often at an edge, so on a seam).
    for step in range(2):
        f = rnd.choice(dsms)
        ds = gdal.Open(f, 1)
        bnd = ds.GetRasterBand(1)
        a = bnd.ReadAsArray()
        h, w = a.shape
        bh, bw = rnd.randint(3, max(4, h // 2)), rnd.randint(3, max(4, w // 2))
        y = rnd.choice([0, h - bh, rnd.randint(0, h - bh)])
        x = rnd.choice([0, w - bw, rnd.randint(0, w - bw)])
        a[y:y + bh, x:x + bw] += rnd.choice([-6.0, 12.0, 0.5])
        bnd.WriteArray(a)
        ds = None
        run(common + ['--out', f'{A}/o.tif', '--zones', f'{A}/z.{fmt}', '--state', f'{A}/st',
                      '--summary', f'{A}/s.json'])
    # The clean run on another tiling (97-px tiles): what it writes must not depend on tiles.
    run(common + ['--out', f'{B}/o.tif', '--zones', f'{B}/z.{fmt}', '--summary', f'{B}/s.json',
                  '--tile-size', '97'])
    fa, fb = features(f'{A}/z.{fmt}'), features(f'{B}/z.{fmt}')
    zl = ([l for l in fa if 'zone' in l] or list(fa))[0]
    nz = len(fa[zl])
    comps = components(f'{B}/o.tif', conn)
    summ = json.load(open(f'{B}/s.json'))['landing_zones']
    summa = json.load(open(f'{A}/s.json'))['landing_zones']
    invalid = sum(1 for r in fa[zl] if r[2] is False)
    td = len(fa.get('touchdown', [])) if fmt == 'gpkg' else None
    same = fa == fb
    same_cog = checksum(f'{A}/o.tif') == checksum(f'{B}/o.tif')
    ok = same and same_cog and invalid == 0 and nz == comps == summ == summa and (td is None or td == nz)
    fails += not ok
    print(f'{name}: k={k} conn={conn} {fmt} {extra}: features {nz} components {comps} summary {summ}/{summa} '
          f'touchdown {td} invalid {invalid} incremental==clean {same} cog {same_cog} -> {"OK" if ok else "FAIL"}')
sys.exit(1 if fails else 0)
