//! The one font of every figure: DejaVu Sans (Bitstream Vera license, `ui/assets/`), compiled
//! into the binary and registered with plotters' pure-Rust `ab_glyph` text renderer as the
//! `sans-serif` family, so no system font library is needed at build or run time.

use plotters::style::FontStyle;
use std::sync::OnceLock;

/// The family name every text style of this crate uses (plotters' default family, too).
pub(crate) const FAMILY: &str = "sans-serif";

static DEJAVU_SANS: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");

/// Registers the font once per process; an error says the bundled file does not parse.
pub(crate) fn ensure_registered() -> Result<(), String> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(FAMILY, FontStyle::Normal, DEJAVU_SANS).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err("the bundled font DejaVuSans.ttf does not parse".into())
    }
}
