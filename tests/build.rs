//! Puts libsumo's folder on the runtime path of these test binaries, as the actor's build
//! script does for its own (the actor crate links SUMO's C++ library when it found one).

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_SUMOCPP_LIB_DIR");
    if let Ok(dir) = std::env::var("DEP_SUMOCPP_LIB_DIR") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
