//! PNG previews of depth and confidence maps: a colour map (turbo for depth, viridis for confidence) with a legend
//! bar on the right labelled with the value range. Pixels without a value are black.
//!
//! The legend labels use a built-in 3x5 digit font: an image crate does not draw text, and a font file cannot
//! be assumed on the user's machine.

use crate::error::Result;
use crate::io::FloatImage;
use image::{Rgb, RgbImage};
use std::path::Path;

/// Which colour map a preview uses.
#[derive(Clone, Copy, Debug)]
pub enum ColorMap {
    Turbo,
    Viridis,
}

impl ColorMap {
    fn eval(self, t: f64) -> [u8; 3] {
        let c = match self {
            ColorMap::Turbo => colorous::TURBO.eval_continuous(t.clamp(0.0, 1.0)),
            ColorMap::Viridis => colorous::VIRIDIS.eval_continuous(t.clamp(0.0, 1.0)),
        };
        [c.r, c.g, c.b]
    }
}

const LEGEND_WIDTH: u32 = 64;

/// Renders `map` (channel 0) with values in `lo..hi` mapped to the colour map; values <= 0 or non-finite are
/// "no data". A legend bar with `lo`, the midpoint and `hi` printed beside it is appended on the right.
pub fn render_preview(map: &FloatImage, lo: f64, hi: f64, cmap: ColorMap) -> RgbImage {
    let (w, h) = (map.width as u32, map.height as u32);
    let span = if hi > lo { hi - lo } else { 1.0 };
    let mut img = RgbImage::new(w + LEGEND_WIDTH, h.max(40));
    for y in 0..h {
        for x in 0..w {
            let v = map.get(x as usize, y as usize) as f64;
            let c = if v.is_finite() && v > 0.0 {
                cmap.eval((v - lo) / span)
            } else {
                [0, 0, 0]
            };
            img.put_pixel(x, y, Rgb(c));
        }
    }
    // Legend: white background, a bar from hi (top) to lo (bottom), three labels.
    let top = 6u32;
    let bottom = img.height() - 6;
    for y in 0..img.height() {
        for x in w..w + LEGEND_WIDTH {
            img.put_pixel(x, y, Rgb([255, 255, 255]));
        }
    }
    for y in top..bottom {
        let t = 1.0 - (y - top) as f64 / (bottom - top - 1).max(1) as f64;
        let c = cmap.eval(t);
        for x in w + 4..w + 14 {
            img.put_pixel(x, y, Rgb(c));
        }
    }
    let labels = [
        (top, hi),
        ((top + bottom) / 2, (lo + hi) / 2.0),
        (bottom - 10, lo),
    ];
    for (y, value) in labels {
        draw_text(&mut img, w + 17, y, &format_value(value), 2);
    }
    img
}

/// Writes a preview PNG atomically.
pub fn write_preview(
    path: &Path,
    map: &FloatImage,
    lo: f64,
    hi: f64,
    cmap: ColorMap,
) -> Result<()> {
    super::save_png(
        path,
        &image::DynamicImage::ImageRgb8(render_preview(map, lo, hi, cmap)),
    )
}

pub(crate) fn format_value(v: f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(0.01..100000.0).contains(&a) {
        format!("{v:.2e}")
    } else if a >= 100.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.3}")
    }
}

/// 3x5 glyphs, one row per u8 (3 low bits, MSB-left).
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        '+' => [0, 2, 7, 2, 0],
        'e' => [0, 7, 7, 4, 7],
        _ => return None,
    })
}

pub(crate) fn draw_text(img: &mut RgbImage, x0: u32, y0: u32, text: &str, scale: u32) {
    let mut x = x0;
    for ch in text.chars() {
        if let Some(g) = glyph(ch) {
            for (row, bits) in g.iter().enumerate() {
                for col in 0..3 {
                    if bits & (4 >> col) != 0 {
                        for dy in 0..scale {
                            for dx in 0..scale {
                                let (px, py) = (x + col * scale + dx, y0 + row as u32 * scale + dy);
                                if px < img.width() && py < img.height() {
                                    img.put_pixel(px, py, Rgb([0, 0, 0]));
                                }
                            }
                        }
                    }
                }
            }
        }
        x += 4 * scale;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn preview_has_legend_and_black_holes() {
        let mut m = FloatImage::new(20, 50, 1);
        for y in 0..50 {
            for x in 0..20 {
                m.set(x, y, if x == 0 { 0.0 } else { 1.0 + y as f32 });
            }
        }
        let img = render_preview(&m, 1.0, 50.0, ColorMap::Turbo);
        assert_eq!(img.width(), 20 + LEGEND_WIDTH);
        assert_eq!(img.get_pixel(0, 10).0, [0, 0, 0]);
        assert_ne!(img.get_pixel(5, 0).0, img.get_pixel(5, 49).0);
        // Some black text pixels exist in the legend area.
        let dark = (20..img.width())
            .flat_map(|x| (0..img.height()).map(move |y| (x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0 == [0, 0, 0])
            .count();
        assert!(dark > 20);
    }
}
