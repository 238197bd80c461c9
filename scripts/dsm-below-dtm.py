#!/usr/bin/python3
"""How far real DSMs lie below their DTMs (docs/SPEC.md, step 1's 10 m rule): for each pair,
the deepest DSM - DTM and the share of pixels below -0.5, -2 and -5 m. Debian's python3-gdal.

    /usr/bin/python3 scripts/dsm-below-dtm.py [DSM DTM]...   (default: the bundled fixtures)
"""
import sys

import numpy as np
from osgeo import gdal

FIXTURES = [
    ("tests/data/umep_athens/DSM.tif", "tests/data/umep_athens/DEM.tif"),
    ("tests/data/umep_goteborg_kronenhuset/DSM_KRbig.tif", "tests/data/umep_goteborg_kronenhuset/DEM_KRbig.tif"),
    ("tests/data/umep_gustav_adolfs/DSM_GA.tif", "tests/data/umep_gustav_adolfs/DEM_GA.tif"),
    ("tests/data/umep_gvc/DSM_GVC_1m.tif", "tests/data/umep_gvc/DEM_GVC_1m.tif"),
]


def band(path):
    ds = gdal.Open(path)  # (kept: a band outlives its dataset only in a crash)
    b = ds.GetRasterBand(1)
    a = b.ReadAsArray().astype("float64")
    nd = b.GetNoDataValue()
    if nd is not None:
        a[a == nd] = np.nan
    return a


args = sys.argv[1:]
pairs = list(zip(args[::2], args[1::2])) if args else FIXTURES
for dsm, dtm in pairs:
    d = band(dsm) - band(dtm)
    d = d[~np.isnan(d)]
    shares = ", ".join(f"below {m} m {100 * (d < m).mean():.3f} %" for m in (-0.5, -2, -5))
    print(f"{dsm}: deepest {d.min():.2f} m; {shares}")
