//! Writing an RGB buffer as a PNG atomically: encode to a temporary file next to the target,
//! then rename it over the target, so a reader never sees half a figure.

use super::PlotError;
use std::io::Write;
use std::path::Path;

/// Writes `rgb` (`size.0 × size.1` pixels, 3 bytes each, row-major) to `path` as PNG.
pub(super) fn write_png(path: &Path, size: (u32, u32), rgb: &[u8]) -> Result<(), PlotError> {
    let io = |cause: std::io::Error| PlotError::Io {
        path: path.to_path_buf(),
        cause,
    };
    let name = path
        .file_name()
        .ok_or_else(|| io(std::io::Error::other("the path names no file")))?;
    let tmp = path.with_file_name(format!(
        ".{}.tmp{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let result = encode(&tmp, size, rgb).and_then(|()| std::fs::rename(&tmp, path));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(io)
}

/// Encodes the PNG in memory, then writes and syncs it to `tmp`.
fn encode(tmp: &Path, (w, h): (u32, u32), rgb: &[u8]) -> std::io::Result<()> {
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().map_err(std::io::Error::other)?;
        writer
            .write_image_data(rgb)
            .map_err(std::io::Error::other)?;
        writer.finish().map_err(std::io::Error::other)?;
    }
    let mut file = std::fs::File::create(tmp)?;
    file.write_all(&bytes)?;
    file.sync_all()
}
