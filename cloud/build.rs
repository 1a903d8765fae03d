//! Embeds the run-time search path of the Python the trainer links against, so that the
//! binaries and tests find `libpython3.x.so` without `LD_LIBRARY_PATH`.
fn main() {
    let cfg = pyo3_build_config::get();
    if let Some(dir) = cfg.lib_dir() {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
    println!("cargo:rerun-if-env-changed=PYO3_PYTHON");
}
