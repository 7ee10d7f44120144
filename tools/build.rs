//! Build script: gives the `crosta` binary (and this crate's tests) an rpath to the libpython
//! that pyo3 linked against, passed on by crosta-sim's build script when the `maniskill`
//! feature is on (see `sim-bridge/build.rs` for why).

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_CROSTA_SIM_PYTHON_LIB_DIR");
    if let Ok(dir) = std::env::var("DEP_CROSTA_SIM_PYTHON_LIB_DIR") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
