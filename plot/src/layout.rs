//! Panels on a grid of equal cells, rendered to RGB and written as PNG.

use std::path::Path;

use plotters::prelude::*;

use crate::backend::*;
use crate::charts::*;
use crate::panels::Panel;
use crate::{PlotError, draw_error};

/// Panel size in pixels and how many panels per row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    pub panel_width: u32,
    pub panel_height: u32,
    pub columns: u32,
}

impl Layout {
    /// `count` panels of 640 x 360 stacked vertically.
    pub fn column() -> Self {
        Self {
            panel_width: 640,
            panel_height: 360,
            columns: 1,
        }
    }

    /// Width and height of a figure of `panels` panels.
    pub fn size(&self, panels: usize) -> (u32, u32) {
        let columns = self.columns.max(1);
        let rows = (panels as u32).div_ceil(columns).max(1);
        (self.panel_width * columns, self.panel_height * rows)
    }
}

/// Draws `panels` (row-major, `layout.columns` per row) into an RGB buffer; returns its width,
/// height and bytes.
pub fn render(panels: &[Panel], layout: &Layout) -> Result<(u32, u32, Vec<u8>), PlotError> {
    font_ready()?;
    let (w, h) = layout.size(panels.len());
    if w == 0 || h == 0 || u64::from(w) * u64::from(h) > 1 << 26 {
        return Err(PlotError::Invalid(format!(
            "a {w} x {h} figure: expected a positive size up to 64 Mpx"
        )));
    }
    let mut buffer = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_error)?;
        let columns = layout.columns.max(1) as usize;
        let rows = panels.len().div_ceil(columns).max(1);
        let areas = root.split_evenly((rows, columns));
        for (panel, area) in panels.iter().zip(&areas) {
            match panel {
                Panel::Line(c) => draw_line_chart(area, c)?,
                Panel::Bar(c) => draw_bar_chart(area, c)?,
                Panel::Map(c) => draw_map(area, c)?,
                Panel::Rates(c) => draw_rates(area, c)?,
            }
        }
        root.present().map_err(draw_error)?;
    }
    Ok((w, h, buffer))
}

/// Renders `panels` and writes them as an RGB PNG, atomically (a temp file renamed into place).
pub fn save_png(path: &Path, panels: &[Panel], layout: &Layout) -> Result<(), PlotError> {
    let (w, h, rgb) = render(panels, layout)?;
    let io = |source| PlotError::Io {
        path: path.display().to_string(),
        source,
    };
    let mut bytes = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut bytes, w, h);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        encoder.set_compression(png::Compression::Fast);
        let mut writer = encoder
            .write_header()
            .map_err(|e| PlotError::Draw(format!("PNG header: {e}")))?;
        writer
            .write_image_data(&rgb)
            .map_err(|e| PlotError::Draw(format!("PNG data: {e}")))?;
    }
    let mut tmp_name = path.file_name().unwrap_or_default().to_os_string();
    tmp_name.push(".tmp");
    let tmp = path.with_file_name(tmp_name);
    write_new(&tmp, &bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io(e)
    })
}

/// `bytes` into a fresh `tmp`: a leftover (file or link) is removed first and the file is
/// created with `create_new`, which never follows a link planted there.
fn write_new(tmp: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write as _;
    if std::fs::symlink_metadata(tmp).is_ok_and(|m| !m.is_dir()) {
        std::fs::remove_file(tmp)?;
    }
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(tmp)?;
    file.write_all(bytes)
}
