//! Direct block reads of plain Float32 GeoTIFFs: block offsets from GDAL's GTiff driver, bytes
//! through GDAL's virtual file layer, DEFLATE through GDAL's zlib (libdeflate), the predictor
//! undone in `blocks`.
//!
//! Only the layout national LiDAR tiles use is taken this way: GTiff driver, Float32 band 1,
//! byte order `II`, DEFLATE or no compression, no predictor or the floating-point one, one band
//! or bands stored separately. VRT mosaics of such files are read through this too (`mosaic`);
//! anything else is read by GDAL's `RasterIO`, which `io::GdalReader` falls back to, and
//! `tests/direct_read.rs` checks that the readers give the same bits. Set
//! `LANDING_SITES_DIRECT_READ=0` to always use `RasterIO`.

use std::ffi::{CStr, CString};
use std::path::Path;

use gdal::Dataset;

use crate::error::{Error, Result};
use crate::io::blocks::{le_values, predicted_values, BlockGrid, BlockSource};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Compression {
    None,
    Deflate,
}

/// What decoded blocks hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Values {
    /// Nodata as NaN: the file is the whole model.
    NodataAsNan,
    /// The stored values, nodata included: the file is one source of a mosaic, whose own rules
    /// decide what is nodata (`mosaic`).
    Raw,
}

/// One source file's blocks, read through a VSI handle of its own (one per reading thread).
pub struct TiffBlocks {
    /// Kept open for a whole model; opened per block for the many files of a mosaic, so a
    /// national mosaic does not hold thousands of descriptors.
    fp: Option<VsiFile>,
    cpath: CString,
    path: String,
    grid: BlockGrid,
    compression: Compression,
    float_predictor: bool,
    /// Offset and byte count of each block, row-major; `None` for a block never written
    /// (a sparse file), which reads as nodata (or 0 without nodata), as GDAL reads it.
    extents: Vec<Option<(u64, usize)>>,
    /// What a never-written block reads as (the band's nodata, or 0), as GDAL reads it.
    fill: f32,
    /// Values turned into NaN as blocks are decoded.
    to_nan: Option<f32>,
}

thread_local! {
    /// Compressed and inflated bytes of the block being decoded: one pair per reading thread,
    /// however many files a mosaic has.
    static BYTES: std::cell::RefCell<(Vec<u8>, Vec<u8>)> = const {
        std::cell::RefCell::new((Vec::new(), Vec::new()))
    };
}

/// A file opened read-only through GDAL's virtual file layer (local files, `/vsizip/`,
/// `/vsicurl/`, …), closed when dropped. The only owner of a VSI handle in the crate.
pub struct VsiFile(std::ptr::NonNull<gdal_sys::VSILFILE>);

// SAFETY: a VSI handle is not tied to the thread that opened it; `VsiFile` is not `Sync` and
// every use takes `&mut self`, so one thread at a time uses it.
unsafe impl Send for VsiFile {}

impl VsiFile {
    /// Opens `path` for reading; `None` when GDAL cannot.
    pub fn open(path: &CStr) -> Option<VsiFile> {
        // SAFETY: both strings are NUL-terminated and live across the call.
        let fp = unsafe { gdal_sys::VSIFOpenL(path.as_ptr(), c"rb".as_ptr()) };
        std::ptr::NonNull::new(fp).map(VsiFile)
    }

    /// The file's length in bytes.
    pub fn len(&mut self) -> Option<u64> {
        // SAFETY: the handle is open (closed only by `drop`); seeking to the end and asking
        // for the position only move this handle's cursor.
        let len = unsafe {
            if gdal_sys::VSIFSeekL(self.0.as_ptr(), 0, libc::SEEK_END) != 0 {
                return None;
            }
            gdal_sys::VSIFTellL(self.0.as_ptr())
        };
        Some(len)
    }

    /// Fills `buf` from byte `offset`; false when the file ends first or reading fails.
    pub fn read_at(&mut self, offset: u64, buf: &mut [u8]) -> bool {
        // SAFETY: the handle is open (closed only by `drop`) and `buf` is writable for its
        // whole length.
        unsafe {
            gdal_sys::VSIFSeekL(self.0.as_ptr(), offset, 0) == 0
                && gdal_sys::VSIFReadL(buf.as_mut_ptr().cast(), 1, buf.len(), self.0.as_ptr())
                    == buf.len()
        }
    }
}

impl crate::io::ifd::ReadAt for VsiFile {
    fn read_at(&mut self, offset: u64, buf: &mut [u8]) -> bool {
        VsiFile::read_at(self, offset, buf)
    }
}

impl Drop for VsiFile {
    fn drop(&mut self) {
        // SAFETY: the handle was opened by VSIFOpenL and is closed once, here.
        unsafe { gdal_sys::VSIFCloseL(self.0.as_ptr()) };
    }
}

/// A copy for another reader: same blocks, no open handle (it opens the file per block).
impl Clone for TiffBlocks {
    fn clone(&self) -> TiffBlocks {
        TiffBlocks {
            fp: None,
            cpath: self.cpath.clone(),
            path: self.path.clone(),
            grid: self.grid,
            compression: self.compression,
            float_predictor: self.float_predictor,
            extents: self.extents.clone(),
            fill: self.fill,
            to_nan: self.to_nan,
        }
    }
}

/// All that [`TiffBlocks::open`] finds of a file but its handle, kept between runs for the
/// files of a mosaic (`mosaic::Layouts`). Floats as their bits: a NaN nodata stays one.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct KeptLayout {
    size: (usize, usize),
    block: (usize, usize),
    deflate: bool,
    float_predictor: bool,
    extents: Vec<Option<(u64, usize)>>,
    fill: u32,
    to_nan: Option<u32>,
}

impl TiffBlocks {
    /// What to keep of this reader.
    pub fn kept(&self) -> KeptLayout {
        KeptLayout {
            size: (self.grid.width, self.grid.height),
            block: (self.grid.block_w, self.grid.block_h),
            deflate: self.compression == Compression::Deflate,
            float_predictor: self.float_predictor,
            extents: self.extents.clone(),
            fill: self.fill.to_bits(),
            to_nan: self.to_nan.map(f32::to_bits),
        }
    }

    /// The reader of `path` that `kept` describes (opened per block); `None` for a
    /// description no reader of this build could have given (then the file is opened).
    pub fn from_kept(path: &Path, kept: &KeptLayout) -> Option<TiffBlocks> {
        let grid = BlockGrid {
            width: kept.size.0,
            height: kept.size.1,
            block_w: kept.block.0,
            block_h: kept.block.1,
        };
        let whole = grid.width > 0 && grid.height > 0 && grid.block_w > 0 && grid.block_h > 0;
        if !whole
            || kept.extents.len() != grid.blocks_x() * grid.blocks_y()
            || (kept.float_predictor && !kept.deflate)
        {
            return None;
        }
        let path_s = path.to_str()?.to_string();
        Some(TiffBlocks {
            fp: None,
            cpath: CString::new(path_s.clone()).ok()?,
            path: path_s,
            grid,
            compression: match kept.deflate {
                true => Compression::Deflate,
                false => Compression::None,
            },
            float_predictor: kept.float_predictor,
            extents: kept.extents.clone(),
            fill: f32::from_bits(kept.fill),
            to_nan: kept.to_nan.map(f32::from_bits),
        })
    }

    /// Width and height of the file.
    pub fn size(&self) -> (usize, usize) {
        (self.grid.width, self.grid.height)
    }

    /// The file's path, as it was opened.
    pub fn path(&self) -> &str {
        &self.path
    }
}

/// Whether direct reads are allowed (`LANDING_SITES_DIRECT_READ=0` turns them off).
pub fn direct_reads_enabled() -> bool {
    std::env::var("LANDING_SITES_DIRECT_READ").map_or(true, |v| v != "0")
}

impl TiffBlocks {
    /// Opens `path` (already open as `ds`) for direct reads of band 1, or `None` when its
    /// layout is not one this reader takes (then GDAL's `RasterIO` reads it). With `persistent`
    /// the file stays open; otherwise it is opened for each block.
    pub fn open(
        ds: &Dataset,
        path: &Path,
        values: Values,
        persistent: bool,
    ) -> Result<Option<TiffBlocks>> {
        if ds.driver().short_name() != "GTiff" {
            return Ok(None);
        }
        let band = ds
            .rasterband(1)
            .map_err(|e| Error::gdal("band 1".to_string(), e))?;
        if band.band_type() != gdal::raster::GdalDataType::Float32 {
            return Ok(None);
        }
        let (width, height) = ds.raster_size();
        let (block_w, block_h) = band.block_size();
        let grid = BlockGrid {
            width,
            height,
            block_w,
            block_h,
        };
        let path_s = path.to_string_lossy().to_string();
        let cpath = CString::new(path_s.clone())
            .map_err(|_| Error::Input(format!("{path_s}: a path with a NUL byte")))?;
        let nodata = band.no_data_value().map(|v| v as f32);
        let Some(mut file) = VsiFile::open(&cpath) else {
            return Ok(None);
        };
        let Some(layout) = Layout::of(&mut file, grid, ds.raster_count() as u64)
            .map_err(|why| Error::Input(format!("{path_s} is damaged: {why}")))?
        else {
            return Ok(None);
        };
        let mut reader = TiffBlocks {
            fp: None,
            cpath,
            path: path_s,
            grid,
            compression: layout.compression,
            float_predictor: layout.float_predictor,
            extents: layout.extents,
            fill: nodata.unwrap_or(0.0),
            to_nan: match values {
                Values::NodataAsNan => nodata,
                Values::Raw => None,
            },
        };
        if persistent {
            reader.fp = Some(file);
        }
        Ok(Some(reader))
    }

    fn handle(&self) -> Result<VsiFile> {
        VsiFile::open(&self.cpath)
            .ok_or_else(|| Error::Runtime(format!("{}: cannot be opened", self.path)))
    }

    fn read_at(&mut self, offset: u64, buf: &mut [u8]) -> Result<()> {
        let ok = match &mut self.fp {
            Some(fp) => fp.read_at(offset, buf),
            None => self.handle()?.read_at(offset, buf),
        };
        if !ok {
            return Err(Error::Runtime(format!(
                "{}: reading {} bytes at offset {offset} failed (truncated file?)",
                self.path,
                buf.len()
            )));
        }
        Ok(())
    }
}

/// What the file's own tags say about its layout, when it is exactly one the direct reader
/// decodes: Float32 samples (32 bits, IEEE float), byte order `II`, fill order 1, no
/// compression or DEFLATE (code 8 — not the legacy 32946, whose predictor GDAL does not
/// report), no predictor or the floating-point one (3; with DEFLATE only), one band or bands
/// stored separately, blocks as GDAL reports them, and one offset and one byte count per block,
/// each block inside the file with a byte count no larger than its block can need. A block with
/// offset and count both 0 was never written (sparse); any other zero is left to GDAL.
struct Layout {
    compression: Compression,
    float_predictor: bool,
    extents: Vec<Option<(u64, usize)>>,
}

impl Layout {
    /// `Ok(None)`: not a layout this reader takes (GDAL reads it). `Err`: a layout it takes
    /// whose block tables cannot be right — shorter or longer than the blocks, or pointing past
    /// the end of the file (a truncated download): refused, not handed on.
    fn of(file: &mut VsiFile, grid: BlockGrid, bands: u64) -> Result<Option<Layout>, String> {
        use crate::io::ifd::Tags;
        let Some(len) = file.len() else {
            return Ok(None);
        };
        let Some(t) = Tags::read(file, len) else {
            return Ok(None);
        };
        let all = |v: &[u64], want: u64| {
            v.len() as u64 == t.samples_per_pixel && v.iter().all(|&x| x == want)
        };
        let (w, h) = (grid.width as u64, grid.height as u64);
        let blocks_ok = match t.tile {
            Some((tw, th)) => (tw, th) == (grid.block_w as u64, grid.block_h as u64),
            None => grid.block_w as u64 == w && t.rows_per_strip.min(h) == grid.block_h as u64,
        };
        let planar_ok = t.samples_per_pixel == 1 || t.planar == 2;
        if (t.width, t.height) != (w, h)
            || t.samples_per_pixel != bands
            || !all(&t.bits_per_sample, 32)
            || !all(&t.sample_format, 3)
            || t.fill_order != 1
            || !planar_ok
            || !blocks_ok
        {
            return Ok(None);
        }
        let (compression, float_predictor) = match (t.compression, t.predictor) {
            (1, 1) => (Compression::None, false),
            (8, 1) => (Compression::Deflate, false),
            (8, 3) => (Compression::Deflate, true),
            _ => return Ok(None),
        };
        let n = (grid.blocks_x() * grid.blocks_y()) as u64;
        let per_band = if t.planar == 2 { bands } else { 1 };
        let raw = (grid.block_w * grid.block_h * 4) as u64;
        // zlib's worst case is a few bytes per 16 KiB stored; raw/64 + 1 KiB is ample.
        let bound = raw + raw / 64 + 1024;
        let Some(tables) = t.extents(file, len, n, per_band) else {
            return Err(format!(
                "its block tables do not hold one entry for each of its {} blocks inside the file",
                n * per_band
            ));
        };
        let mut extents = Vec::with_capacity(n as usize);
        for (offset, count) in tables {
            extents.push(match (offset, count) {
                (0, 0) => None,
                (0, _) | (_, 0) => return Ok(None),
                (o, c) if o.saturating_add(c) > len => {
                    return Err(format!(
                        "a block ends at byte {} of a {len}-byte file (truncated?)",
                        o.saturating_add(c)
                    ))
                }
                (_, c) if c > bound => return Ok(None),
                (o, c) => Some((o, c as usize)),
            });
        }
        Ok(Some(Layout {
            compression,
            float_predictor,
            extents,
        }))
    }
}

impl BlockSource for TiffBlocks {
    fn grid(&self) -> BlockGrid {
        self.grid
    }

    fn decode(&mut self, bx: usize, by: usize, out: &mut Vec<f32>) -> Result<()> {
        let g = self.grid;
        // Only the rows inside the raster are made, each value written once (no zeroing): the
        // padding rows of a tile larger than its file (half of a 250-row file's 512-row block)
        // are inflated but never converted. (In `perf record` of a 3 Mpx rerun, whose blocks
        // land in fresh memory, zeroing whole blocks and converting them took 2.4 × the CPU
        // of inflating them.)
        let rows = g.valid(bx, by).h;
        out.clear();
        let Some((offset, size)) = self.extents[by * g.blocks_x() + bx] else {
            let fill = match self.to_nan {
                Some(nd) if nd == self.fill => f32::NAN,
                _ => self.fill,
            };
            out.resize(g.block_w * rows, fill);
            return Ok(());
        };
        out.reserve_exact(g.block_w * rows);
        // Tiles are stored whole; the last strip of a stripped file may hold only its valid
        // rows. Either is accepted, as long as the valid rows are there.
        let row_bytes = g.block_w * 4;
        let needed = rows * row_bytes;
        let (mut compressed, mut raw) = BYTES.with(|b| std::mem::take(&mut *b.borrow_mut()));
        // One byte more than a block: a stream that inflates to more than its block does not
        // belong to this layout (a patched width, say) and is left to GDAL.
        let block_bytes = g.block_h * row_bytes;
        raw.resize(block_bytes + 1, 0);
        let result = (|| {
            match self.compression {
                Compression::None => {
                    if size.min(block_bytes) < needed {
                        return Err(self.corrupt(bx, by, "is shorter than its block"));
                    }
                    self.read_at(offset, &mut raw[..needed])?;
                }
                Compression::Deflate => {
                    compressed.resize(size, 0);
                    self.read_at(offset, &mut compressed)?;
                    let mut got = 0usize;
                    // SAFETY: both buffers are valid for the lengths passed.
                    let ok = unsafe {
                        gdal_sys::CPLZLibInflate(
                            compressed.as_ptr().cast(),
                            size,
                            raw.as_mut_ptr().cast(),
                            raw.len(),
                            &mut got,
                        )
                    };
                    if ok.is_null()
                        || got < needed
                        || got > block_bytes
                        || !got.is_multiple_of(row_bytes)
                    {
                        return Err(self.corrupt(bx, by, "does not inflate to its block size"));
                    }
                }
            }
            // NaN never equals anything, so without nodata nothing is replaced.
            let nd = self.to_nan.unwrap_or(f32::NAN);
            for row in raw[..needed].chunks_exact_mut(row_bytes) {
                if self.float_predictor {
                    out.extend(predicted_values(row, nd));
                } else {
                    out.extend(le_values(row, nd));
                }
            }
            Ok(())
        })();
        BYTES.with(|b| *b.borrow_mut() = (compressed, raw));
        result
    }
}

impl TiffBlocks {
    fn corrupt(&self, bx: usize, by: usize, what: &str) -> Error {
        Error::Runtime(format!(
            "{}: block {bx},{by} {what}: the file is damaged",
            self.path
        ))
    }
}
