//! crosta-ui: what a person sees of a run besides numbers. [`plot`] draws PNG figures with
//! `plotters` (text in pure Rust from a bundled DejaVu Sans, no system font library) and
//! [`progress`] shows progress with `indicatif` on a terminal, or plain rate-limited lines in logs.
//! It depends on no other crosta crate.

pub mod plot;
pub mod progress;
