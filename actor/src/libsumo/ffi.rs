//! The cxx bridge to the C++ shim over libsumo (`shim.h`, `shim.cc`). Every function returns
//! `Result`: the shim's `trycatch` turns any C++ exception into an `Err`, so nothing unwinds
//! across the boundary.

#[cxx::bridge(namespace = "drmarl")]
pub mod bridge {
    /// What a step reports about the simulation itself.
    struct StepCounts {
        time: f64,
        departed: i32,
        teleports: i32,
        min_expected: i32,
    }

    unsafe extern "C++" {
        include!("actor/src/libsumo/shim.h");

        /// `libsumo::Simulation::start` with a full command line (`args[0]` is "sumo").
        fn start(args: &[String]) -> Result<()>;
        fn close() -> Result<()>;
        fn version() -> Result<String>;
        fn add_route(id: &str, edges: &[String]) -> Result<()>;
        fn add_vehicle(id: &str, route: &str) -> Result<()>;
        fn set_signal_state(tls: &str, state: &str) -> Result<()>;
        fn signal_state(tls: &str) -> Result<String>;
        /// One step; appends `id\0lane\0` per vehicle to `names`, `position, speed` to
        /// `values`, and `id\0` per arrived vehicle to `arrived` (all cleared first).
        fn step(names: &mut Vec<u8>, values: &mut Vec<f64>, arrived: &mut Vec<u8>) -> Result<StepCounts>;
    }
}
