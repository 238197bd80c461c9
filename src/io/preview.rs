//! A quick-look PNG a person can read alone: the map in the class colours (read from the
//! finished COG's overviews), a title with the run's key parameters, a scale bar, a legend with
//! each class's share of the valid pixels, and a world file (`.wld`, plus GDAL's `.aux.xml`
//! with the CRS) so that QGIS places the map part where it belongs.

use std::path::{Path, PathBuf};

use font8x8::UnicodeFonts;
use gdal::raster::{Buffer, RasterCreationOptions, ResampleAlg};
use gdal::{Dataset, DriverManager};

use crate::algo::mask::class;
use crate::error::{Error, Result};
use crate::io::cog::COLOURS;

/// Longest side of the map part of a preview, in pixels.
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

/// What the preview says besides the map.
pub struct PreviewText {
    /// The title: the run's key parameters.
    pub title: String,
    /// Pixels per class of the whole map (the legend's shares).
    pub counts: [u64; class::COUNT],
}

/// What the legend calls each class.
const LEGEND: [&str; class::COUNT] = [
    "nodata",
    "landing zone",
    "too steep or too small",
    "building or vegetation",
    "no surface data (water?)",
    "excluded",
];

/// An RGBA canvas with 8 × 8 bitmap text scaled by `scale`.
struct Canvas {
    w: usize,
    h: usize,
    px: Vec<[u8; 4]>,
    scale: usize,
}

impl Canvas {
    fn fill(&mut self, x: usize, y: usize, w: usize, h: usize, c: [u8; 4]) {
        for yy in y..(y + h).min(self.h) {
            for xx in x..(x + w).min(self.w) {
                self.px[yy * self.w + xx] = c;
            }
        }
    }
    /// Draws `text` with its top-left corner at `(x, y)`; returns the x after it.
    fn text(&mut self, mut x: usize, y: usize, text: &str) -> usize {
        let s = self.scale;
        for ch in text.chars() {
            let glyph = font8x8::BASIC_FONTS
                .get(ch)
                .or_else(|| font8x8::LATIN_FONTS.get(ch))
                .unwrap_or(font8x8::BASIC_FONTS.get('?').expect("ASCII glyph"));
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits >> col & 1 == 1 {
                        self.fill(x + col * s, y + row * s, s, s, [0, 0, 0, 255]);
                    }
                }
            }
            x += 8 * s;
        }
        x
    }
}

/// `text` cut into lines of at most `width` characters, at spaces where it can.
fn wrap(text: &str, width: usize) -> Vec<String> {
    let mut lines = vec![String::new()];
    for word in text.split(' ') {
        let last = lines.last_mut().expect("a line");
        if !last.is_empty() && last.chars().count() + 1 + word.chars().count() > width {
            lines.push(word.to_string());
        } else {
            if !last.is_empty() {
                last.push(' ');
            }
            last.push_str(word);
        }
    }
    lines
}

/// The longest 1, 2 or 5 × 10ᵏ metres not above `m`.
fn nice_length(m: f64) -> f64 {
    let p = 10f64.powf(m.log10().floor());
    [5.0, 2.0, 1.0]
        .into_iter()
        .map(|k| k * p)
        .find(|&l| l <= m)
        .unwrap_or(p)
}

/// Writes the preview of the class raster `src` to `dst`; returns the side files written
/// beside it (world file, GDAL's `.aux.xml` with the CRS), for publication with it.
pub fn write_preview(src: &Path, dst: &Path, text: &PreviewText) -> Result<Vec<PathBuf>> {
    let ds =
        Dataset::open(src).map_err(|e| Error::gdal(format!("opening {}", src.display()), e))?;
    let band = ds.rasterband(1).map_err(|e| Error::gdal("class band", e))?;
    let (w, h) = band.size();
    let (pw, ph) = preview_size(w, h);
    // Nearest keeps class values pure; GDAL reads from the overview closest to the target size.
    let classes = band
        .read_as::<u8>(
            (0, 0),
            (w, h),
            (pw, ph),
            Some(ResampleAlg::NearestNeighbour),
        )
        .map_err(|e| Error::gdal("reading the classes for the preview", e))?;
    let gt = ds
        .geo_transform()
        .unwrap_or([0.0, 1.0, 0.0, 0.0, 0.0, -1.0]);
    let (sx, sy) = (gt[1] * w as f64 / pw as f64, gt[5] * h as f64 / ph as f64);

    // Layout: title, map, scale bar, legend; at least wide enough for the legend.
    let scale = if pw >= 480 { 2 } else { 1 };
    let (glyph, margin, line) = (8 * scale, 4 * scale, 11 * scale);
    let width = pw.max(36 * glyph + 2 * margin);
    let title = wrap(&text.title, (width - 2 * margin) / glyph);
    let title_h = 2 * margin + title.len() * line;
    let shown: Vec<usize> = (1..class::COUNT).filter(|&c| text.counts[c] > 0).collect();
    let bar_h = 2 * margin + 4 * scale + 2 * scale + line;
    let height = title_h + ph + bar_h + shown.len() * (line + 2 * scale) + margin;
    let mut c = Canvas {
        w: width,
        h: height,
        px: vec![[255, 255, 255, 255]; width * height],
        scale,
    };
    for (i, l) in title.iter().enumerate() {
        c.text(margin, margin + i * line, l);
    }
    let rgba = |v: u8| {
        let [r, g, b, a] = COLOURS[(v as usize).min(class::COUNT - 1)].1;
        [r as u8, g as u8, b as u8, a as u8]
    };
    for (i, &v) in classes.data().iter().enumerate() {
        c.px[(title_h + i / pw) * width + i % pw] = rgba(v);
    }
    // Scale bar: a nice length near a quarter of the map's width.
    let metres_per_px = sx.abs();
    let length = nice_length(pw as f64 * metres_per_px / 4.0);
    let bar = ((length / metres_per_px).round() as usize).max(1);
    let y0 = title_h + ph + margin;
    c.fill(margin, y0, bar, 4 * scale, [0, 0, 0, 255]);
    for x in [margin, margin + bar - scale.min(bar)] {
        c.fill(x, y0 - 2 * scale, scale, 8 * scale, [0, 0, 0, 255]);
    }
    let label = if length >= 1000.0 {
        format!("{} km", length / 1000.0)
    } else {
        format!("{length} m")
    };
    c.text(margin, y0 + 6 * scale + 2 * scale, &label);
    // Legend: a swatch and each class's share of the valid (non-nodata) pixels.
    let valid: u64 = text.counts[1..].iter().sum();
    let mut y = title_h + ph + bar_h;
    for &k in &shown {
        c.fill(margin, y, glyph, glyph, [0, 0, 0, 255]);
        c.fill(
            margin + scale,
            y + scale,
            glyph - 2 * scale,
            glyph - 2 * scale,
            rgba(k as u8),
        );
        let share = 100.0 * text.counts[k] as f64 / valid.max(1) as f64;
        c.text(
            margin + glyph + 2 * margin,
            y,
            &format!("{k} {} {share:.1} %", LEGEND[k]),
        );
        y += line + 2 * scale;
    }
    write_png(
        &c,
        dst,
        [gt[0], sx, 0.0, gt[3] - title_h as f64 * sy, 0.0, sy],
        &ds,
    )
}

/// The canvas as an RGBA PNG placed by `gt` (the map part's georeferencing, shifted by the
/// title), with the source's CRS; returns the side files.
fn write_png(c: &Canvas, dst: &Path, gt: [f64; 6], src: &Dataset) -> Result<Vec<PathBuf>> {
    let mem = DriverManager::get_driver_by_name("MEM").map_err(|e| Error::gdal("MEM driver", e))?;
    let mut tmp = mem
        .create_with_band_type::<u8, _>("", c.w, c.h, 4)
        .map_err(|e| Error::gdal("preview buffer", e))?;
    tmp.set_geo_transform(&gt)
        .map_err(|e| Error::gdal("preview geotransform", e))?;
    if let Ok(srs) = src.spatial_ref() {
        tmp.set_spatial_ref(&srs)
            .map_err(|e| Error::gdal("preview CRS", e))?;
    }
    for b in 0..4 {
        let mut band = tmp
            .rasterband(b + 1)
            .map_err(|e| Error::gdal("preview band", e))?;
        let data: Vec<u8> = c.px.iter().map(|p| p[b]).collect();
        band.write((0, 0), (c.w, c.h), &mut Buffer::new((c.w, c.h), data))
            .map_err(|e| Error::gdal("preview pixels", e))?;
    }
    let png = DriverManager::get_driver_by_name("PNG").map_err(|e| Error::gdal("PNG driver", e))?;
    let opts = RasterCreationOptions::from_iter(["WORLDFILE=YES"]);
    tmp.create_copy(&png, dst, &opts)
        .map_err(|e| Error::gdal(format!("writing {}", dst.display()), e))?;
    let side = [
        dst.with_extension("wld"),
        PathBuf::from(format!("{}.aux.xml", dst.display())),
    ];
    Ok(side.into_iter().filter(|p| p.exists()).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scale_bar_lengths_are_round() {
        assert_eq!(nice_length(730.0), 500.0);
        assert_eq!(nice_length(230.0), 200.0);
        assert_eq!(nice_length(1.4), 1.0);
        assert_eq!(nice_length(99.0), 50.0);
    }

    #[test]
    fn titles_wrap_at_spaces() {
        assert_eq!(wrap("ab cd ef", 5), ["ab cd", "ef"]);
        assert_eq!(wrap("abcdefgh", 3), ["abcdefgh"]);
    }
}
