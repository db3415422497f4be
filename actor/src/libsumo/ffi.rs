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
        colliding: i32,
    }

    unsafe extern "C++" {
        include!("actor/src/libsumo/shim.h");

        /// Buffers one step's samples on the C++ side, read by Rust without copying.
        type Collector;

        /// `libsumo::Simulation::start` with a full command line (`args[0]` is "sumo").
        fn start(args: &[String]) -> Result<()>;
        fn close() -> Result<()>;
        fn version() -> Result<String>;
        fn add_route(id: &str, edges: &[String]) -> Result<()>;
        fn add_departure(id: &str, route: &str, type_id: &str, lane: &str, pos: &str, speed: &str) -> Result<()>;
        fn set_signal_state(tls: &str, state: &str) -> Result<()>;
        fn signal_state(tls: &str) -> Result<String>;

        fn new_collector() -> UniquePtr<Collector>;
        /// One step; then `names` holds `id\0lane\0` per vehicle, `values` its position and
        /// speed, `arrived` `id\0` per vehicle that arrived and `departed` `id\0` per vehicle
        /// that departed.
        fn step(self: Pin<&mut Collector>) -> Result<StepCounts>;
        fn names(self: &Collector) -> &[u8];
        fn values(self: &Collector) -> &[f64];
        fn arrived(self: &Collector) -> &[u8];
        fn departed(self: &Collector) -> &[u8];
    }
}
