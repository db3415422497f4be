//! Links SUMO's in-process C++ library (libsumo) when it can be found, and says so when not.
//!
//! SUMO is found as the actor finds it at run time (`src/install.rs`: `SUMO_HOME`, `PATH`, the
//! project's `.venv`). With `include/libsumo/libsumo.h` and `lib64/libsumocpp.so` present, the
//! C++ shim is compiled, the library linked with its folder on the runtime path, and the cfg
//! `libsumo` set; otherwise the libsumo backend reports at run time that it was not built.

#[path = "src/install.rs"]
#[allow(dead_code)]
mod install;

use std::path::PathBuf;

fn main() {
    println!("cargo::rustc-check-cfg=cfg(libsumo)");
    println!("cargo:rerun-if-env-changed=SUMO_HOME");
    for file in ["src/libsumo/ffi.rs", "src/libsumo/shim.h", "src/libsumo/shim.cc", "src/install.rs"] {
        println!("cargo:rerun-if-changed={file}");
    }
    let home = match install::SumoInstall::locate(None) {
        Ok(install) => install.home,
        Err(e) => {
            // Only while no SUMO is found do PATH and `.venv` matter: one installed later is
            // picked up.
            // Once found, the build reruns when that SUMO changes, not whenever PATH does
            // (`make run` after `make test`, or a shell with `.venv/bin` on it).
            println!("cargo:rerun-if-env-changed=PATH");
            let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR"));
            println!("cargo:rerun-if-changed={}", manifest.join("../.venv").display());
            println!("cargo:warning=libsumo backend disabled: {e}");
            return;
        }
    };
    let include = home.join("include");
    let lib = home.join("lib64");
    println!("cargo:rerun-if-changed={}", home.join("bin").join("sumo").display());
    println!("cargo:rerun-if-changed={}", include.join("libsumo").join("libsumo.h").display());
    println!("cargo:rerun-if-changed={}", lib.join("libsumocpp.so").display());
    if !include.join("libsumo").join("libsumo.h").is_file() || !lib.join("libsumocpp.so").is_file() {
        println!(
            "cargo:warning=libsumo backend disabled: {} has no include/libsumo/libsumo.h and lib64/libsumocpp.so \
             (the eclipse-sumo wheel ships both; `make` installs it)",
            home.display()
        );
        return;
    }
    cxx_build::bridge("src/libsumo/ffi.rs")
        .file("src/libsumo/shim.cc")
        .include(&include)
        .std("c++17")
        .flag_if_supported("-Wno-unused-parameter")
        .compile("actor-libsumo-shim");
    println!("cargo:rustc-link-search=native={}", lib.display());
    println!("cargo:rustc-link-lib=dylib=sumocpp");
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
    println!("cargo:rustc-cfg=libsumo");
    println!("cargo:LIB_DIR={}", lib.display());
}
