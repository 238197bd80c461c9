#!/usr/bin/python3
"""What updating a copy of a zones GeoPackage costs SQLite (docs/PERFORMANCE.md run Z;
`io::vector::copy_zones_file`): on fresh copies of FILE, the largest zone deleted with
SQLite's `secure_delete` as built (Debian: on) and with FAST; then 200 zones deleted and
written again with SQLite's journal and sync, and without. Prints milliseconds.

    /usr/bin/python3 scripts/gpkg-update-costs.py FILE.gpkg

Needs Debian's python3-gdal (the `python3` first on PATH has no GDAL)."""
import os
import shutil
import sys
import tempfile
import time

from osgeo import gdal, ogr

gdal.UseExceptions()


def ms(t):
    return (time.perf_counter() - t) * 1e3


def copy(src, d):
    p = os.path.join(d, "copy.gpkg")
    shutil.copyfile(src, p)
    return p


def main():
    src = sys.argv[1]
    with tempfile.TemporaryDirectory() as d:
        for mode in (None, "FAST"):
            ds = ogr.Open(copy(src, d), 1)
            if mode:
                ds.ExecuteSQL(f"PRAGMA secure_delete = {mode}")
            layer = ds.GetLayer("landing_zones")
            fid = max((f.GetField("pixels"), f.GetFID()) for f in layer)[1]
            ds.StartTransaction()
            t = time.perf_counter()
            ds.ExecuteSQL(f"DELETE FROM landing_zones WHERE fid = {fid}")
            a = ms(t)
            t = time.perf_counter()
            ds.CommitTransaction()
            print(f"secure_delete {mode or 'as built'}: the largest zone deleted in {a:.1f} ms, "
                  f"committed in {ms(t):.1f} ms")
            ds = None
        for pragmas in ([], ["journal_mode = OFF", "synchronous = OFF"]):
            ds = ogr.Open(copy(src, d), 1)
            for p in ["secure_delete = FAST"] + pragmas:
                ds.ExecuteSQL("PRAGMA " + p)
            layer = ds.GetLayer("landing_zones")
            feats = [f for f in layer][:200]
            ds.StartTransaction()
            t = time.perf_counter()
            fids = ",".join(str(f.GetFID()) for f in feats)
            ds.ExecuteSQL(f"DELETE FROM landing_zones WHERE fid IN ({fids})")
            for f in feats:
                layer.CreateFeature(f)
            a = ms(t)
            t = time.perf_counter()
            ds.CommitTransaction()
            print(f"{', '.join(pragmas) or 'journal and sync as SQLite has them'}: "
                  f"{len(feats)} zones deleted and written again in {a:.1f} ms, committed in "
                  f"{ms(t):.1f} ms")
            ds = None


if __name__ == "__main__":
    main()
