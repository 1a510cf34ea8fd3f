//! Links the system OpenBLAS, the BLAS and LAPACK behind clarabel's PSD cones and
//! [`lmi::blas`] (why not through openblas-src: the workspace Cargo.toml).

fn main() {
    if let Err(e) = pkg_config::Config::new().probe("openblas") {
        panic!("labmate-lmi links the system OpenBLAS, which pkg-config did not find (Debian: libopenblas-dev and pkg-config, installed by deploy/setup-debian.sh): {e}");
    }
}
