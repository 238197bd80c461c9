#!/usr/bin/python3
"""A mosaic of fields (docs/PERFORMANCE.md run Z): gently sloping ground cut into fields of
60-140 px by 3 m hedges 2 px wide, a gate through a hedge here and there (some fields join),
and trees of 2-5 px scattered inside them (holes in the zones). Unlike `landing-sites synth`,
whose roads join nearly all flat ground into one zone, every zone is local: what a nightly
update of the zones file is for. Writes DIR/dsm and DIR/dtm, K x K tiled DEFLATE GeoTIFFs each,
EPSG:27700 at 1 m.

    /usr/bin/python3 scripts/fields-mosaic.py DIR SIZE K SEED [TREES]
    e.g. /usr/bin/python3 scripts/fields-mosaic.py g36 6000 6 4 150

TREES: one tree per that many square pixels (default 150). Needs Debian's python3-gdal."""
import os
import sys

import numpy as np
from osgeo import gdal, osr

gdal.UseExceptions()


def cuts(rng, n):
    """Hedge positions along one axis: fields 60-140 px wide."""
    c, x = [], 0
    while x < n:
        x += int(rng.integers(60, 140))
        c.append(x)
    return [v for v in c if v < n]


def main():
    out, n, k, seed = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    per_tree = int(sys.argv[5]) if len(sys.argv) > 5 else 150
    rng = np.random.default_rng(seed)
    dtm = (50 + np.add.outer(np.arange(n) * 0.01, np.arange(n) * 0.005)).astype("f4")
    dsm = dtm.copy()
    for x in cuts(rng, n):
        dsm[:, x:x + 2] += 3
    for y in cuts(rng, n):
        dsm[y:y + 2, :] += 3
    for _ in range(n // 20):  # gates
        y, x = rng.integers(0, n - 6, 2)
        dsm[y:y + 6, x:x + 6] = dtm[y:y + 6, x:x + 6]
    for _ in range(n * n // per_tree):  # trees
        y, x = rng.integers(0, n - 8, 2)
        s = int(rng.integers(2, 6))
        dsm[y:y + s, x:x + s] += 8
    srs = osr.SpatialReference()
    srs.ImportFromEPSG(27700)
    step = n // k
    for name, a in (("dsm", dsm), ("dtm", dtm)):
        os.makedirs(f"{out}/{name}", exist_ok=True)
        for i in range(k):
            for j in range(k):
                y0, x0 = i * step, j * step
                y1 = n if i == k - 1 else y0 + step
                x1 = n if j == k - 1 else x0 + step
                d = gdal.GetDriverByName("GTiff").Create(
                    f"{out}/{name}/{name}_{i}_{j}.tif", x1 - x0, y1 - y0, 1, gdal.GDT_Float32,
                    ["TILED=YES", "COMPRESS=DEFLATE"])
                d.SetGeoTransform([400000 + x0, 1, 0, 300000 - y0, 0, -1])
                d.SetSpatialRef(srs)
                d.GetRasterBand(1).WriteArray(a[y0:y1, x0:x1])
                d = None


if __name__ == "__main__":
    main()
