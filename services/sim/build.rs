fn main() {
    // Link against (and find at run time) the libpython pyo3 was configured
    // with, not whichever one the loader finds first.
    pyo3_build_config::add_libpython_rpath_link_args();
}
