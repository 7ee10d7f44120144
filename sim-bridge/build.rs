//! Build script: with the `maniskill` feature, records where the libpython that pyo3 links
//! against lives, as an rpath of this crate's test binaries and as `links` metadata
//! (`DEP_CROSTA_SIM_PYTHON_LIB_DIR`) for the `crosta` binary's build script. Without it the
//! dynamic loader takes the first `libpython3.X.so` on its default path — on Debian the
//! system's 3.11.2 even when pyo3 was built against (and the venv made by) a pyenv 3.11.7 — and
//! stdlib extension modules of the other patch release fail to load (`_ssl`: undefined symbol
//! `_PyModule_Add`).

fn main() {
    #[cfg(feature = "maniskill")]
    {
        let cfg = pyo3_build_config::get();
        if let (true, Some(dir)) = (cfg.shared(), cfg.lib_dir()) {
            println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
            println!("cargo:lib_dir={dir}");
        }
    }
}
