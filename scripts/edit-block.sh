# Sourced by nightly-ratio.sh, nightly-peers.sh and rerun-ab.sh: `edit DZ` raises (or lowers)
# a block of one DSM file of the scene in `$scene` by DZ metres, in place, through GDAL (Debian's
# python3-gdal).
# FILE (default dsm_3_2.tif) and BLOCK (numpy rows, columns; default "300:420, 500:640")
# choose the file and the block.
edit() {
  /usr/bin/python3 -c "
from osgeo import gdal
d = gdal.Open('$scene/dsm/${FILE:-dsm_3_2.tif}', 1); b = d.GetRasterBand(1); a = b.ReadAsArray()
# (Nodata pixels stay nodata.)
import numpy as np
blk = a[${BLOCK:-300:420, 500:640}]; nd = b.GetNoDataValue()
a[${BLOCK:-300:420, 500:640}] = blk + $1 if nd is None else np.where(blk == nd, blk, blk + $1)
b.WriteArray(a)"
}
