//! The engine on plain arrays: a DSM and DTM held in memory, a writer that collects the classes,
//! and whole runs over them — the reference path of the tests.

use crate::algo::grid::{Rect, Window};
use crate::algo::params::{CellSize, Params};
use crate::algo::sample::Sample;
use crate::engine::config::{RunConfig, Threads};
use crate::engine::progress::Mode;
use crate::engine::scratch::MemoryScratch;
use crate::engine::{ClassWriter, Exclusion, Inputs, Model, Reader, RunStats};
use crate::error::Result;

#[derive(Debug, Clone)]
pub struct MemoryInputs {
    pub width: usize,
    pub height: usize,
    pub dsm: Vec<f64>,
    pub dtm: Vec<f64>,
}

impl Inputs for MemoryInputs {
    type Reader<'a> = MemoryReader<'a>;
    fn reader(&self, model: Model) -> Result<MemoryReader<'_>> {
        let values = match model {
            Model::Dsm => &self.dsm,
            Model::Dtm => &self.dtm,
        };
        Ok(MemoryReader {
            width: self.width,
            values,
        })
    }
}

/// Reader over one array of [`MemoryInputs`].
pub struct MemoryReader<'a> {
    width: usize,
    values: &'a [f64],
}

impl Reader for MemoryReader<'_> {
    fn read<T: Sample>(&mut self, window: &Window, buf: &mut [T]) -> Result<()> {
        let (rect, ox, oy) = window.readable();
        self.read_rect(rect, (ox, oy), window.padded_size().0, buf);
        Ok(())
    }
    fn read_part<T: Sample>(
        &mut self,
        window: &Window,
        (rect, ox, oy): (Rect, usize, usize),
        buf: &mut [T],
    ) -> Result<()> {
        self.read_rect(rect, (ox, oy), window.padded_size().0, buf);
        Ok(())
    }
}

impl MemoryReader<'_> {
    /// Copies `rect` into `buf` (rows `pw` apart) at `(ox, oy)`.
    fn read_rect<T: Sample>(&self, rect: Rect, (ox, oy): (usize, usize), pw: usize, buf: &mut [T]) {
        for r in 0..rect.h {
            let src = (rect.y + r) * self.width + rect.x;
            let dst = (oy + r) * pw + ox;
            for (d, &v) in buf[dst..dst + rect.w]
                .iter_mut()
                .zip(&self.values[src..src + rect.w])
            {
                *d = T::from_f64(v);
            }
        }
    }
}

/// Scratch kept in memory (tests); [`DirScratch`] is the bounded-memory one.
/// Collects the classes of a whole raster in memory (tests, previews of small rasters).
pub struct MemoryWriter {
    pub width: usize,
    pub classes: Vec<u8>,
}

impl MemoryWriter {
    pub fn new(width: usize, height: usize) -> Self {
        MemoryWriter {
            width,
            classes: vec![u8::MAX; width * height],
        }
    }
}

impl ClassWriter for MemoryWriter {
    fn write(&mut self, core: Rect, classes: &[u8]) -> Result<()> {
        for r in 0..core.h {
            let dst = (core.y + r) * self.width + core.x;
            self.classes[dst..dst + core.w].copy_from_slice(&classes[r * core.w..(r + 1) * core.w]);
        }
        Ok(())
    }
}

/// Runs the whole method on in-memory arrays; the reference path for tests.
pub fn run_in_memory(
    inputs: &MemoryInputs,
    params: &Params,
    cell: CellSize,
    tile: usize,
    threads: usize,
) -> Result<(Vec<u8>, RunStats)> {
    run_inputs_in_memory(
        inputs,
        inputs.width,
        inputs.height,
        params,
        cell,
        tile,
        threads,
    )
}

/// [`MemoryInputs`] read into `f32` windows, the path Float32 rasters take (for tests: the
/// values should be f32 numbers already).
pub struct SinglePrecision(pub MemoryInputs);

impl Inputs for SinglePrecision {
    type Reader<'a> = MemoryReader<'a>;
    fn reader(&self, model: Model) -> Result<MemoryReader<'_>> {
        self.0.reader(model)
    }
    fn single_precision(&self) -> bool {
        true
    }
}

/// [`MemoryInputs`] with an exclusion mask (one flag per pixel, row-major), as `--exclude`
/// layers give it.
pub struct Excluding {
    pub inputs: MemoryInputs,
    pub excluded: Vec<bool>,
}

struct MaskExclusion<'a> {
    width: usize,
    mask: &'a [bool],
}

impl Exclusion for MaskExclusion<'_> {
    fn excluded(&mut self, core: Rect) -> Result<Vec<bool>> {
        let mut out = Vec::with_capacity(core.len());
        for r in core.y..core.y + core.h {
            out.extend_from_slice(&self.mask[r * self.width + core.x..][..core.w]);
        }
        Ok(out)
    }
}

impl Inputs for Excluding {
    type Reader<'a> = MemoryReader<'a>;
    fn reader(&self, model: Model) -> Result<MemoryReader<'_>> {
        self.inputs.reader(model)
    }
    fn exclusion(&self) -> Result<Option<Box<dyn Exclusion + '_>>> {
        Ok(Some(Box::new(MaskExclusion {
            width: self.inputs.width,
            mask: &self.excluded,
        })))
    }
}

/// [`run_in_memory`] for any inputs of `width × height`.
pub fn run_inputs_in_memory<I: Inputs>(
    inputs: &I,
    width: usize,
    height: usize,
    params: &Params,
    cell: CellSize,
    tile: usize,
    threads: usize,
) -> Result<(Vec<u8>, RunStats)> {
    let cfg = RunConfig::new(
        width,
        height,
        *params,
        cell,
        tile,
        Threads::new(threads)?,
        Mode::Quiet,
    )?;
    let scratch = MemoryScratch::default();
    let mut writer = MemoryWriter::new(width, height);
    let stats = crate::engine::run(&cfg, inputs, &scratch, &mut writer)?;
    Ok((writer.classes, stats))
}
