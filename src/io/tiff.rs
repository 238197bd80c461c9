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
use crate::io::blocks::{from_le_bytes, undo_float_predictor, BlockGrid, BlockSource};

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
        let structure = |key: &str| band_or_ds_item(ds, &band, key, "IMAGE_STRUCTURE");
        let compression = match structure("COMPRESSION").as_deref() {
            None => Compression::None,
            Some("DEFLATE") => Compression::Deflate,
            Some(_) => return Ok(None),
        };
        let float_predictor = match structure("PREDICTOR").as_deref() {
            None | Some("1") => false,
            Some("3") => true,
            Some(_) => return Ok(None),
        };
        if ds.raster_count() > 1 && structure("INTERLEAVE").as_deref() != Some("BAND") {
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
        let mut reader = TiffBlocks {
            fp: None,
            cpath,
            path: path_s,
            grid,
            compression,
            float_predictor,
            extents: Vec::new(),
            fill: nodata.unwrap_or(0.0),
            to_nan: match values {
                Values::NodataAsNan => nodata,
                Values::Raw => None,
            },
        };
        let mut magic = [0u8; 2];
        match reader.read_at(0, &mut magic) {
            Ok(()) if &magic == b"II" => {}
            _ => return Ok(None),
        }
        if persistent {
            reader.fp = Some(reader.handle()?);
        }
        let item = |key: String| -> Option<u64> {
            use gdal::Metadata;
            band.metadata_item(&key, "TIFF")?.parse().ok()
        };
        for by in 0..grid.blocks_y() {
            for bx in 0..grid.blocks_x() {
                let offset = item(format!("BLOCK_OFFSET_{bx}_{by}"));
                let size = item(format!("BLOCK_SIZE_{bx}_{by}"));
                reader.extents.push(match (offset, size) {
                    (Some(o), Some(s)) if o > 0 && s > 0 => Some((o, s as usize)),
                    _ => None,
                });
            }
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

/// An IMAGE_STRUCTURE item of the band, or of the dataset when the band has none.
fn band_or_ds_item(
    ds: &Dataset,
    band: &gdal::raster::RasterBand,
    key: &str,
    domain: &str,
) -> Option<String> {
    use gdal::Metadata;
    band.metadata_item(key, domain)
        .or_else(|| ds.metadata_item(key, domain))
}

impl BlockSource for TiffBlocks {
    fn grid(&self) -> BlockGrid {
        self.grid
    }

    fn decode(&mut self, bx: usize, by: usize, out: &mut Vec<f32>) -> Result<()> {
        let g = self.grid;
        // Every value a caller reads is written below: no zeroing of recycled buffers.
        if out.len() != g.block_w * g.block_h {
            out.clear();
            out.resize(g.block_w * g.block_h, 0.0);
        }
        let Some((offset, size)) = self.extents[by * g.blocks_x() + bx] else {
            let fill = match self.to_nan {
                Some(nd) if nd == self.fill => f32::NAN,
                _ => self.fill,
            };
            out.fill(fill);
            return Ok(());
        };
        // Tiles are stored whole; the last strip of a stripped file may hold only its valid
        // rows. Either is accepted, as long as the valid rows are there.
        let row_bytes = g.block_w * 4;
        let needed = g.valid(bx, by).h * row_bytes;
        let (mut compressed, mut raw) = BYTES.with(|b| std::mem::take(&mut *b.borrow_mut()));
        raw.resize(g.block_h * row_bytes, 0);
        let result = (|| {
            let got = match self.compression {
                Compression::None => {
                    let got = size.min(raw.len()) / row_bytes * row_bytes;
                    if got < needed {
                        return Err(self.corrupt(bx, by, "is shorter than its block"));
                    }
                    self.read_at(offset, &mut raw[..got])?;
                    got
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
                    if ok.is_null() || got < needed || !got.is_multiple_of(row_bytes) {
                        return Err(self.corrupt(bx, by, "does not inflate to its block size"));
                    }
                    got
                }
            };
            // NaN never equals anything, so without nodata nothing is replaced.
            let nd = self.to_nan.unwrap_or(f32::NAN);
            for (y, row) in raw[..got].chunks_exact_mut(row_bytes).enumerate() {
                let o = &mut out[y * g.block_w..(y + 1) * g.block_w];
                if self.float_predictor {
                    undo_float_predictor(row, o, nd);
                } else {
                    from_le_bytes(row, o, nd);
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
