#!/usr/bin/python3
"""What asking each file of a folder for its band's unit type costs, with GDAL's defaults and
with GDAL_GEOREF_SOURCES=PAM (what `io::inputs::heights_in_metres` sets while it checks a
mosaic's files): a GeoTIFF otherwise reads its CRS through PROJ before it answers. Each way in
a process of its own, ROUNDS times; prints the medians in ms. Asserts nothing.

    /usr/bin/python3 scripts/unit-type-costs.py DIR [ROUNDS]
    e.g. landing-sites synth --out d36 --tiles 6; /usr/bin/python3 scripts/unit-type-costs.py d36/dsm

Needs Debian's python3-gdal (the `python3` first on PATH has no GDAL)."""
import statistics
import subprocess
import sys

CODE = r"""
import glob, time
from osgeo import gdal
files = sorted(glob.glob(@DIR@ + '/*.tif'))
if @SRC@:
    gdal.SetConfigOption('GDAL_GEOREF_SOURCES', @SRC@)
t = time.perf_counter()
for f in files:
    d = gdal.Open(f)  # kept while its band is used
    d.GetRasterBand(1).GetUnitType()
print('%d %.3f' % (len(files), (time.perf_counter() - t) * 1e3))
"""


def main():
    folder, rounds = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 5
    for label, sources in [("GDAL's defaults", ""), ("GDAL_GEOREF_SOURCES=PAM", "PAM")]:
        src = CODE.replace("@DIR@", repr(folder)).replace("@SRC@", repr(sources))
        runs = [subprocess.run([sys.executable, "-c", src], capture_output=True, text=True,
                               check=True).stdout.split() for _ in range(rounds)]
        ms = statistics.median(float(r[1]) for r in runs)
        print(f"{label:26} {runs[0][0]} files: {ms:7.1f} ms (median of {rounds})")


if __name__ == "__main__":
    main()
