//! A quick-look PNG in the class colours, read from the finished COG's overviews.

use std::path::Path;

use gdal::raster::{Buffer, RasterCreationOptions, ResampleAlg};
use gdal::{Dataset, DriverManager};

use crate::error::{Error, Result};
use crate::io::cog::colour_table;

/// Longest side of a preview, in pixels.
pub const PREVIEW_MAX_SIDE: usize = 1024;

/// The preview size for a `w × h` raster: the raster itself when small, else scaled so the
/// longer side is `PREVIEW_MAX_SIDE`.
pub fn preview_size(w: usize, h: usize) -> (usize, usize) {
    let long = w.max(h);
    if long <= PREVIEW_MAX_SIDE {
        return (w, h);
    }
    let s = PREVIEW_MAX_SIDE as f64 / long as f64;
    (
        ((w as f64 * s).round() as usize).max(1),
        ((h as f64 * s).round() as usize).max(1),
    )
}

/// Writes a paletted PNG of the class raster `src` to `dst` (nodata transparent).
pub fn write_preview(src: &Path, dst: &Path) -> Result<()> {
    let ds =
        Dataset::open(src).map_err(|e| Error::gdal(format!("opening {}", src.display()), e))?;
    let band = ds.rasterband(1).map_err(|e| Error::gdal("class band", e))?;
    let (w, h) = band.size();
    let (pw, ph) = preview_size(w, h);
    // Nearest keeps class values pure; GDAL reads from the overview closest to the target size.
    let buf = band
        .read_as::<u8>(
            (0, 0),
            (w, h),
            (pw, ph),
            Some(ResampleAlg::NearestNeighbour),
        )
        .map_err(|e| Error::gdal("reading the classes for the preview", e))?;
    let mem = DriverManager::get_driver_by_name("MEM").map_err(|e| Error::gdal("MEM driver", e))?;
    let tmp = mem
        .create_with_band_type::<u8, _>("", pw, ph, 1)
        .map_err(|e| Error::gdal("preview buffer", e))?;
    {
        let mut b = tmp
            .rasterband(1)
            .map_err(|e| Error::gdal("preview band", e))?;
        let mut data = Buffer::new((pw, ph), buf.data().to_vec());
        b.write((0, 0), (pw, ph), &mut data)
            .map_err(|e| Error::gdal("preview pixels", e))?;
        b.set_color_table(&colour_table());
    }
    let png = DriverManager::get_driver_by_name("PNG").map_err(|e| Error::gdal("PNG driver", e))?;
    tmp.create_copy(&png, dst, &RasterCreationOptions::new())
        .map_err(|e| Error::gdal(format!("writing {}", dst.display()), e))?;
    // PNG's CreateCopy leaves a .aux.xml beside it when it cannot store everything; drop it.
    let _ = std::fs::remove_file(format!("{}.aux.xml", dst.display()));
    Ok(())
}
