//! PNG pictures and plots for runs and diagnostics: loss curves and metric bars (`plots`,
//! with plotters), the attention overlay and the top-down scene view (`pictures`).
//!
//! Everything draws into an RGB8 buffer and is written with the `image` crate. Text (axis
//! labels, legends) needs a TrueType font: `NTR_FONT=path.ttf`, else the first of
//! `FONT_CANDIDATES` that exists (Debian: `apt-get install fonts-dejavu-core`).
pub mod pictures;
pub mod plots;

pub use pictures::{attention_overlay, overlay_rgb, topdown, topdown_scored, TopdownView};
pub use plots::{loss_curves, metric_bars, PLOT_SIZE};

use crate::{Error, Result};
use std::path::Path;
use std::sync::OnceLock;

pub const FONT_CANDIDATES: [&str; 4] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/Library/Fonts/Arial Unicode.ttf",
];

/// Font family name the plots ask plotters for.
pub const FONT: &str = "sans-serif";

/// Register the label font with plotters once per process.
pub fn ensure_font() -> Result<()> {
    static FONT_READY: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    FONT_READY
        .get_or_init(|| {
            let env = std::env::var("NTR_FONT").ok();
            let paths: Vec<String> = env
                .iter()
                .cloned()
                .chain(FONT_CANDIDATES.iter().map(|s| s.to_string()))
                .collect();
            let path = paths
                .iter()
                .find(|p| Path::new(p).is_file())
                .ok_or_else(|| {
                    format!(
                        "no font for plot labels: set NTR_FONT=path/to/font.ttf or install one \
                     (apt-get install -y fonts-dejavu-core); looked for {paths:?}"
                    )
                })?;
            let bytes = std::fs::read(path).map_err(|e| format!("font {path}: {e}"))?;
            plotters::style::register_font(
                FONT,
                plotters::style::FontStyle::Normal,
                Box::leak(bytes.into_boxed_slice()),
            )
            .map_err(|_| format!("font {path}: not a TrueType/OpenType font"))
        })
        .clone()
        .map_err(Error::Config)
}

/// Write a row-major RGB8 buffer as a PNG, creating the parent directory.
pub fn save_png(rgb: Vec<u8>, width: u32, height: u32, out: &Path) -> Result<()> {
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    let img = image::RgbImage::from_raw(width, height, rgb).ok_or_else(|| {
        Error::Data(format!(
            "{}: buffer is not {width} x {height} RGB",
            out.display()
        ))
    })?;
    img.save_with_format(out, image::ImageFormat::Png)
        .map_err(|e| Error::Data(format!("{}: writing PNG: {e}", out.display())))
}

/// A plotters error as ours, naming the picture.
pub(crate) fn draw_err<E: std::fmt::Debug>(what: &str) -> impl Fn(E) -> Error + '_ {
    move |e| Error::Data(format!("{what}: drawing failed: {e:?}"))
}
