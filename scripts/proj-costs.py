#!/usr/bin/python3
"""What PROJ costs a thread, by what it is given (docs/PERFORMANCE.md run Y; `io::crs`,
`io::proj`). Each line runs in a process of its own, after the process's own start of PROJ
(its database opened, a first transformation made); then, on each of ROUNDS fresh threads, the
operation twice: the first time on that thread, and again. Prints the medians in ms.

    /usr/bin/python3 scripts/proj-costs.py [ROUNDS]

Needs Debian's python3-gdal (the `python3` first on PATH has no GDAL)."""
import statistics
import subprocess
import sys
import threading
import time

# label: (what the thread does first, untimed; what is timed)
CASES = {
    "read GDAL's WKT1 of EPSG:27700": ("pass", "srs('wkt1')"),
    "read EPSG:27700": ("pass", "srs('epsg')"),
    "read the WKT1, write it again as WKT1": ("pass", "srs('wkt1').ExportToWkt()"),
    "read EPSG:27700, write it as WKT1": ("pass", "srs('epsg').ExportToWkt()"),
    "write a GeoTIFF's keys from the WKT1": ("pass", "tiff(srs('wkt1'))"),
    "write a GeoTIFF's keys from EPSG:27700": ("pass", "tiff(srs('epsg'))"),
    "read a GeoTIFF's keys": ("pass", "keys()"),
    "read a GeoTIFF's keys after reading the WKT1": ("srs('wkt1')", "keys()"),
    "a transformation to WGS 84 (GDAL's cache holds one)": ("pass", "to_wgs84(srs('epsg'))"),
    "a COG of a 300 x 300 GeoTIFF": ("pass", "cog()"),
    "a COG of it after reading a GeoTIFF's keys": ("keys()", "cog()"),
}

PRELUDE = r"""
import threading, time
from osgeo import gdal, osr
gdal.UseExceptions(); osr.UseExceptions()
e = osr.SpatialReference(); e.ImportFromEPSG(27700)
FORMS = {'wkt1': e.ExportToWkt(), 'epsg': 'EPSG:27700'}
w84 = osr.SpatialReference(); w84.ImportFromEPSG(4326)
def srs(kind):
    s = osr.SpatialReference(); s.SetFromUserInput(FORMS[kind]); return s
def to_wgs84(s):
    osr.CoordinateTransformation(s, w84)
def name():
    return '/vsimem/t%d-%d.tif' % (threading.get_ident(), time.perf_counter_ns())
def tiff(s, n=None, size=1):
    d = gdal.GetDriverByName('GTiff').Create(n or name(), size, size, 1)
    d.SetSpatialRef(s); d.SetGeoTransform([400000, 1, 0, 300000, 0, -1]); d = None
SAMPLE = '/vsimem/sample.tif'
tiff(e, SAMPLE, 300)
def keys():
    gdal.Open(SAMPLE).GetSpatialRef()
def cog():
    gdal.GetDriverByName('COG').CreateCopy(name(), gdal.Open(SAMPLE))
to_wgs84(e)
"""

RUN = r"""
out = []
for _ in range(ROUNDS):
    r = []
    def go():
        SETUP
        for _ in (1, 2):
            t = time.perf_counter(); CODE; r.append((time.perf_counter() - t) * 1e3)
    th = threading.Thread(target=go); th.start(); th.join()
    out.append(r)
print(' '.join('%.3f,%.3f' % tuple(x) for x in out))
"""


def first_in_process(code):
    """The first use of PROJ in a fresh process (its database opened)."""
    src = ("import time\nfrom osgeo import osr\nt = time.perf_counter()\n" + code +
           "\nprint('%.3f' % ((time.perf_counter() - t) * 1e3))")
    return float(subprocess.run([sys.executable, "-c", src], capture_output=True, text=True,
                                check=True).stdout)


def main():
    rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 5
    print(f"{'':58} first on a thread  again  (median of {rounds} threads, ms)")
    for label, (setup, code) in CASES.items():
        run = RUN.replace("ROUNDS", str(rounds)).replace("SETUP", setup)
        src = PRELUDE + run.replace("CODE", code)
        o = subprocess.run([sys.executable, "-c", src], capture_output=True, text=True, check=True)
        pairs = [tuple(map(float, p.split(","))) for p in o.stdout.split()]
        a = statistics.median(p[0] for p in pairs)
        b = statistics.median(p[1] for p in pairs)
        print(f"{label:58} {a:8.1f}  {b:8.1f}")
    epsg = [first_in_process("s = osr.SpatialReference(); s.ImportFromEPSG(27700)")
            for _ in range(rounds)]
    ct = [first_in_process("s = osr.SpatialReference(); s.ImportFromEPSG(27700)\n"
                           "w = osr.SpatialReference(); w.ImportFromEPSG(4326)\n"
                           "osr.CoordinateTransformation(s, w)") for _ in range(rounds)]
    # The same with an area of interest (run AB: PROJ's search costs the same).
    aoi = [first_in_process("s = osr.SpatialReference(); s.ImportFromEPSG(27700)\n"
                            "w = osr.SpatialReference(); w.ImportFromEPSG(4326)\n"
                            "o = osr.CoordinateTransformationOptions()\n"
                            "o.SetAreaOfInterest(-0.2, 51.4, -0.1, 51.6)\n"
                            "osr.CoordinateTransformation(s, w, o)") for _ in range(rounds)]
    print(f"{'a process reading EPSG:27700 first (PROJ database opened)':58} "
          f"{statistics.median(epsg):8.1f}")
    print(f"{'... and making its first transformation to WGS 84':58} "
          f"{statistics.median(ct):8.1f}")
    print(f"{'... the same with an area of interest':58} "
          f"{statistics.median(aoi):8.1f}")


if __name__ == "__main__":
    main()
