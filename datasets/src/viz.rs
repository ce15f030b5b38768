//! A small RGB canvas for the pictures people look at (frames with labels, depth maps,
//! histograms, maps): rectangles, lines, a 5x7 bitmap font and the turbo colour map.
//! Hand-written because the pictures need text without shipping a font file.

use std::path::Path;

use crate::DatasetError;
use crate::fsio::write_atomic;
use crate::image::{PngLevel, encode_png_rgb};

pub type Rgb = [u8; 3];

pub const WHITE: Rgb = [255, 255, 255];
pub const BLACK: Rgb = [0, 0, 0];
pub const GREY: Rgb = [128, 128, 128];
pub const RED: Rgb = [230, 40, 40];
pub const GREEN: Rgb = [40, 220, 80];
pub const YELLOW: Rgb = [250, 210, 30];
pub const BLUE: Rgb = [50, 110, 230];

/// An RGB image being drawn on.
#[derive(Debug, Clone)]
pub struct Canvas {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<u8>,
}

impl Canvas {
    /// A canvas filled with `background`.
    pub fn new(width: usize, height: usize, background: Rgb) -> Self {
        let mut pixels = Vec::with_capacity(width * height * 3);
        for _ in 0..width * height {
            pixels.extend_from_slice(&background);
        }
        Self {
            width,
            height,
            pixels,
        }
    }

    /// Sets one pixel; coordinates outside the canvas are ignored.
    pub fn set(&mut self, x: i64, y: i64, c: Rgb) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let i = (y as usize * self.width + x as usize) * 3;
            self.pixels[i..i + 3].copy_from_slice(&c);
        }
    }

    /// Blends `c` over one pixel with opacity `alpha`.
    pub fn blend(&mut self, x: i64, y: i64, c: Rgb, alpha: f64) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let i = (y as usize * self.width + x as usize) * 3;
            for (p, &ck) in self.pixels[i..i + 3].iter_mut().zip(&c) {
                *p = (f64::from(*p) * (1.0 - alpha) + f64::from(ck) * alpha).round() as u8;
            }
        }
    }

    pub fn fill_rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
        for y in y0.min(y1)..y0.max(y1) {
            for x in x0.min(x1)..x0.max(x1) {
                self.set(x, y, c);
            }
        }
    }

    /// Outline of a rectangle, `thickness` pixels wide inward.
    pub fn rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, thickness: i64, c: Rgb) {
        for t in 0..thickness {
            self.line(x0 + t, y0 + t, x1 - t, y0 + t, c);
            self.line(x1 - t, y0 + t, x1 - t, y1 - t, c);
            self.line(x1 - t, y1 - t, x0 + t, y1 - t, c);
            self.line(x0 + t, y1 - t, x0 + t, y0 + t, c);
        }
    }

    /// A one-pixel line (Bresenham).
    pub fn line(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        // Long lines off the canvas end anyway: bound the walk.
        for _ in 0..=(dx - dy).min(100_000) {
            self.set(x, y, c);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Copies an RGB image of `width` x `height` to (x, y).
    pub fn blit(&mut self, rgb: &[u8], width: usize, height: usize, x: usize, y: usize) {
        for row in 0..height.min(self.height.saturating_sub(y)) {
            let n = width.min(self.width.saturating_sub(x));
            let src = &rgb[row * width * 3..(row * width + n) * 3];
            let at = ((y + row) * self.width + x) * 3;
            self.pixels[at..at + n * 3].copy_from_slice(src);
        }
    }

    /// Draws `text` with its top-left at (x, y), each font pixel `scale` pixels wide.
    pub fn text(&mut self, x: i64, y: i64, scale: i64, c: Rgb, text: &str) {
        let mut cx = x;
        for ch in text.chars() {
            let glyph = glyph(ch);
            for (col, bits) in glyph.iter().enumerate() {
                for row in 0..7 {
                    if bits >> row & 1 == 1 {
                        let (px, py) = (cx + col as i64 * scale, y + row * scale);
                        self.fill_rect(px, py, px + scale, py + scale, c);
                    }
                }
            }
            cx += 6 * scale;
        }
    }

    /// Text on a dark box, for labels over images.
    pub fn label(&mut self, x: i64, y: i64, scale: i64, c: Rgb, text: &str) {
        let w = text_width(text, scale);
        for py in y - scale..y + 8 * scale {
            for px in x - scale..x + w + scale {
                self.blend(px, py, BLACK, 0.55);
            }
        }
        self.text(x, y, scale, c, text);
    }

    /// Writes the canvas as PNG (atomically).
    pub fn save(&self, path: &Path) -> Result<(), DatasetError> {
        let mut png = Vec::new();
        encode_png_rgb(
            &self.pixels,
            self.width as u32,
            self.height as u32,
            PngLevel::Balanced,
            &mut png,
        )
        .map_err(|e| DatasetError::invalid(path, e.to_string()))?;
        write_atomic(path, &png)
    }
}

/// Width in pixels of `text` at `scale`.
pub fn text_width(text: &str, scale: i64) -> i64 {
    text.chars().count() as i64 * 6 * scale
}

/// The turbo colour map at t in [0, 1] (polynomial fit by Google).
pub fn turbo(t: f64) -> Rgb {
    let t = t.clamp(0.0, 1.0);
    let r = 0.135_721_38
        + t * (4.615_392_6
            + t * (-42.660_322_58
                + t * (132.131_082_34 + t * (-152.942_393_96 + t * 59.286_379_43))));
    let g = 0.091_402_61
        + t * (2.194_188_39
            + t * (4.842_966_58 + t * (-14.185_033_33 + t * (4.277_298_57 + t * 2.829_566_04))));
    let b = 0.106_673_3
        + t * (12.641_946_08
            + t * (-60.582_048_36
                + t * (110.362_767_71 + t * (-89.903_109_12 + t * 27.348_249_73))));
    [r, g, b].map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
}

/// Colour of a depth on a log scale over [near, far]: near = red end of turbo, far = blue.
pub fn depth_colour(depth: f64, near: f64, far: f64) -> Rgb {
    if !depth.is_finite() {
        return [20, 20, 20];
    }
    let t = (depth.max(near).ln() - near.ln()) / (far.ln() - near.ln());
    turbo(1.0 - t)
}

/// Column-major 5x7 glyphs (bit 0 = top row), after the classic glcdfont; lowercase is drawn as
/// uppercase, unknown characters as a box.
fn glyph(c: char) -> [u8; 5] {
    match c.to_ascii_uppercase() {
        ' ' => [0x00, 0x00, 0x00, 0x00, 0x00],
        '!' => [0x00, 0x00, 0x5F, 0x00, 0x00],
        '%' => [0x23, 0x13, 0x08, 0x64, 0x62],
        '(' => [0x00, 0x1C, 0x22, 0x41, 0x00],
        ')' => [0x00, 0x41, 0x22, 0x1C, 0x00],
        '+' => [0x08, 0x08, 0x3E, 0x08, 0x08],
        ',' => [0x00, 0x50, 0x30, 0x00, 0x00],
        '-' => [0x08, 0x08, 0x08, 0x08, 0x08],
        '.' => [0x00, 0x60, 0x60, 0x00, 0x00],
        '/' => [0x20, 0x10, 0x08, 0x04, 0x02],
        '0' => [0x3E, 0x51, 0x49, 0x45, 0x3E],
        '1' => [0x00, 0x42, 0x7F, 0x40, 0x00],
        '2' => [0x42, 0x61, 0x51, 0x49, 0x46],
        '3' => [0x21, 0x41, 0x45, 0x4B, 0x31],
        '4' => [0x18, 0x14, 0x12, 0x7F, 0x10],
        '5' => [0x27, 0x45, 0x45, 0x45, 0x39],
        '6' => [0x3C, 0x4A, 0x49, 0x49, 0x30],
        '7' => [0x01, 0x71, 0x09, 0x05, 0x03],
        '8' => [0x36, 0x49, 0x49, 0x49, 0x36],
        '9' => [0x06, 0x49, 0x49, 0x29, 0x1E],
        ':' => [0x00, 0x36, 0x36, 0x00, 0x00],
        '<' => [0x08, 0x14, 0x22, 0x41, 0x00],
        '=' => [0x14, 0x14, 0x14, 0x14, 0x14],
        '>' => [0x00, 0x41, 0x22, 0x14, 0x08],
        'A' => [0x7E, 0x11, 0x11, 0x11, 0x7E],
        'B' => [0x7F, 0x49, 0x49, 0x49, 0x36],
        'C' => [0x3E, 0x41, 0x41, 0x41, 0x22],
        'D' => [0x7F, 0x41, 0x41, 0x22, 0x1C],
        'E' => [0x7F, 0x49, 0x49, 0x49, 0x41],
        'F' => [0x7F, 0x09, 0x09, 0x09, 0x01],
        'G' => [0x3E, 0x41, 0x49, 0x49, 0x7A],
        'H' => [0x7F, 0x08, 0x08, 0x08, 0x7F],
        'I' => [0x00, 0x41, 0x7F, 0x41, 0x00],
        'J' => [0x20, 0x40, 0x41, 0x3F, 0x01],
        'K' => [0x7F, 0x08, 0x14, 0x22, 0x41],
        'L' => [0x7F, 0x40, 0x40, 0x40, 0x40],
        'M' => [0x7F, 0x02, 0x0C, 0x02, 0x7F],
        'N' => [0x7F, 0x04, 0x08, 0x10, 0x7F],
        'O' => [0x3E, 0x41, 0x41, 0x41, 0x3E],
        'P' => [0x7F, 0x09, 0x09, 0x09, 0x06],
        'Q' => [0x3E, 0x41, 0x51, 0x21, 0x5E],
        'R' => [0x7F, 0x09, 0x19, 0x29, 0x46],
        'S' => [0x46, 0x49, 0x49, 0x49, 0x31],
        'T' => [0x01, 0x01, 0x7F, 0x01, 0x01],
        'U' => [0x3F, 0x40, 0x40, 0x40, 0x3F],
        'V' => [0x1F, 0x20, 0x40, 0x20, 0x1F],
        'W' => [0x3F, 0x40, 0x38, 0x40, 0x3F],
        'X' => [0x63, 0x14, 0x08, 0x14, 0x63],
        'Y' => [0x07, 0x08, 0x70, 0x08, 0x07],
        'Z' => [0x61, 0x51, 0x49, 0x45, 0x43],
        '_' => [0x40, 0x40, 0x40, 0x40, 0x40],
        _ => [0x7F, 0x41, 0x41, 0x41, 0x7F],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_hits_both_ends_and_text_has_ink() {
        let mut c = Canvas::new(20, 10, BLACK);
        c.line(1, 1, 18, 8, WHITE);
        assert_eq!(&c.pixels[(20 + 1) * 3..(20 + 1) * 3 + 3], &WHITE);
        assert_eq!(&c.pixels[(8 * 20 + 18) * 3..(8 * 20 + 18) * 3 + 3], &WHITE);
        let mut t = Canvas::new(12, 8, BLACK);
        t.text(0, 0, 1, WHITE, "1");
        assert!(t.pixels.iter().filter(|&&p| p == 255).count() >= 3 * 9);
    }

    #[test]
    fn turbo_ends_and_depth_order() {
        assert!(turbo(0.15)[2] > turbo(0.15)[0], "turbo starts blue");
        assert!(turbo(1.0)[0] > turbo(1.0)[2], "turbo ends red");
        assert_eq!(depth_colour(0.1, 0.1, 10.0), turbo(1.0));
        assert_eq!(depth_colour(10.0, 0.1, 10.0), turbo(0.0));
    }
}
