//! SUMO in process: the second [`Simulation`] backend, over SUMO's own C++ library (libsumo)
//! through a thin cxx shim. No serialization, no socket, no second process.
//!
//! libsumo holds one simulation per process, so at most one [`LibsumoSimulation`] exists at a
//! time (a second `start` is an error, not a crash). C++ exceptions become [`SimError::Libsumo`];
//! a fatal abort inside SUMO kills the whole actor process, which its supervisor (the launcher or
//! compose) restarts.
//!
//! The backend exists only when the build found libsumo (cfg `libsumo`, set by `build.rs`);
//! otherwise [`LibsumoSimulation::start`] says so.

use crate::config::SumoConfig;
use crate::install::SumoInstall;
use crate::sim::{SimError, Simulation, SimulationCounts, VehicleSink};
use std::path::Path;

#[cfg(libsumo)]
mod ffi;

/// Whether this build links libsumo.
pub fn available() -> bool {
    cfg!(libsumo)
}

#[cfg(libsumo)]
static IN_USE: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// The simulation of this process, run by libsumo.
pub struct LibsumoSimulation {
    version: String,
    #[cfg(libsumo)]
    collector: cxx::UniquePtr<ffi::bridge::Collector>,
    open: bool,
    #[cfg(libsumo)]
    backlog: crate::sim::Backlog,
    /// [`Simulation::follow_route_files`]: leave a vehicle out of the step it departed in.
    #[cfg(libsumo)]
    follow: bool,
}

#[cfg(libsumo)]
fn err(e: cxx::Exception) -> SimError {
    SimError::Libsumo(e.what().to_owned())
}

impl LibsumoSimulation {
    /// Starts SUMO in this process with the same options the TraCI backend would give it.
    pub fn start(install: &SumoInstall, net: &Path, seed: u64, config: &SumoConfig) -> Result<Self, SimError> {
        let args =
            crate::traci::process::sumo_args(net, seed, i64::from(config.time_to_teleport_s), &config.extra_args);
        Self::launch(install, args)
    }

    /// Whether a simulation of this process is running now (libsumo holds one at a time).
    pub fn in_use() -> bool {
        #[cfg(libsumo)]
        return IN_USE.load(std::sync::atomic::Ordering::Acquire);
        #[cfg(not(libsumo))]
        false
    }

    /// Starts SUMO in this process with exactly `args` (the network and every option, as
    /// [`crate::sim::TraciSimulation::launch`] takes them, TraCI's port aside).
    #[cfg(libsumo)]
    pub fn launch(install: &SumoInstall, args: Vec<String>) -> Result<Self, SimError> {
        use std::sync::atomic::Ordering;
        if IN_USE.compare_exchange(false, true, Ordering::AcqRel, Ordering::Acquire).is_err() {
            return Err(SimError::Libsumo("libsumo runs one simulation per process and one is running".into()));
        }
        let mut full = vec![install.sumo().display().to_string()];
        full.extend(args);
        let started = ffi::bridge::start(&full).map_err(err).and_then(|()| ffi::bridge::version().map_err(err));
        match started {
            Ok(version) => Ok(Self {
                version,
                collector: ffi::bridge::new_collector(),
                open: true,
                backlog: Default::default(),
                follow: false,
            }),
            Err(e) => {
                IN_USE.store(false, Ordering::Release);
                Err(e)
            }
        }
    }

    #[cfg(not(libsumo))]
    pub fn launch(_install: &SumoInstall, _args: Vec<String>) -> Result<Self, SimError> {
        Err(SimError::Libsumo(
            "this build has no libsumo backend: SUMO's include/libsumo and lib64/libsumocpp.so were not found when the \
             actor was compiled (install SUMO with `make`, then rebuild)"
                .into(),
        ))
    }

    #[cfg(libsumo)]
    fn shut(&mut self) -> Result<(), SimError> {
        if !std::mem::replace(&mut self.open, false) {
            return Ok(());
        }
        let result = ffi::bridge::close().map_err(err);
        IN_USE.store(false, std::sync::atomic::Ordering::Release);
        result
    }

    #[cfg(not(libsumo))]
    fn shut(&mut self) -> Result<(), SimError> {
        self.open = false;
        Ok(())
    }
}

impl Drop for LibsumoSimulation {
    fn drop(&mut self) {
        let _ = self.shut();
    }
}

/// The non-empty parts of `a\0b\0…`.
#[cfg(libsumo)]
fn parts(buf: &[u8]) -> impl Iterator<Item = &str> {
    buf.split(|&b| b == 0).filter(|s| !s.is_empty()).map(|s| std::str::from_utf8(s).unwrap_or(""))
}

#[cfg(libsumo)]
impl Simulation for LibsumoSimulation {
    fn add_route(&mut self, id: &str, edges: &[&str]) -> Result<(), SimError> {
        let edges: Vec<String> = edges.iter().map(|e| e.to_string()).collect();
        ffi::bridge::add_route(id, &edges).map_err(err)
    }

    fn add_vehicle(&mut self, id: &str, route: &str) -> Result<(), SimError> {
        // The TraCI backend's vehicle.add: the default type, the best lane, the maximum speed.
        ffi::bridge::add_departure(id, route, "DEFAULT_VEHTYPE", "best", "base", "max").map_err(err)?;
        self.backlog.added();
        Ok(())
    }

    fn add_departure(&mut self, d: &crate::sim::Departure<'_>) -> Result<(), SimError> {
        ffi::bridge::add_departure(d.id, d.route, d.type_id, d.depart_lane, d.depart_pos, d.depart_speed).map_err(err)
    }

    fn follow_route_files(&mut self) -> Result<(), SimError> {
        self.follow = true;
        Ok(())
    }

    fn set_signal_state(&mut self, tls: &str, state: &str) -> Result<(), SimError> {
        ffi::bridge::set_signal_state(tls, state).map_err(err)
    }

    fn step(&mut self, sink: &mut dyn VehicleSink) -> Result<SimulationCounts, SimError> {
        let c = self.collector.pin_mut().step().map_err(err)?;
        let collector = &*self.collector;
        // A handful per step: a linear search is cheaper than hashing every vehicle's id.
        let departed: Vec<&[u8]> = if self.follow {
            collector.departed().split(|&b| b == 0).filter(|s| !s.is_empty()).collect()
        } else {
            Vec::new()
        };
        let mut names = collector.names().split(|&b| b == 0);
        let text = |b| std::str::from_utf8(b).unwrap_or("");
        for pair in collector.values().chunks_exact(2) {
            let (Some(id), Some(lane)) = (names.next(), names.next()) else {
                return Err(SimError::Libsumo("the shim returned fewer names than values".into()));
            };
            if !departed.contains(&id) {
                sink.vehicle(text(id), text(lane), pair[0], pair[1]);
            }
        }
        for &id in &departed {
            sink.departed(text(id));
        }
        let mut arrived = 0;
        for id in parts(collector.arrived()) {
            sink.arrived(id);
            arrived += 1;
        }
        let nonneg = |v: i32| v.max(0) as u32;
        let mut counts = SimulationCounts {
            time: c.time,
            departed: nonneg(c.departed),
            arrived,
            teleports: nonneg(c.teleports),
            min_expected: nonneg(c.min_expected),
            colliding: nonneg(c.colliding),
            pending: 0,
        };
        self.backlog.stepped(&mut counts);
        Ok(counts)
    }

    fn signal_state(&mut self, tls: &str) -> Result<String, SimError> {
        ffi::bridge::signal_state(tls).map_err(err)
    }

    fn close(mut self: Box<Self>) -> Result<(), SimError> {
        self.shut()
    }

    fn describe(&self) -> String {
        format!("libsumo ({})", self.version)
    }

    fn pid(&self) -> Option<u32> {
        None
    }
}

#[cfg(not(libsumo))]
impl Simulation for LibsumoSimulation {
    fn add_route(&mut self, _: &str, _: &[&str]) -> Result<(), SimError> {
        unreachable_backend()
    }
    fn add_vehicle(&mut self, _: &str, _: &str) -> Result<(), SimError> {
        unreachable_backend()
    }
    fn add_departure(&mut self, _: &crate::sim::Departure<'_>) -> Result<(), SimError> {
        unreachable_backend()
    }
    fn follow_route_files(&mut self) -> Result<(), SimError> {
        unreachable_backend()
    }
    fn set_signal_state(&mut self, _: &str, _: &str) -> Result<(), SimError> {
        unreachable_backend()
    }
    fn step(&mut self, _: &mut dyn VehicleSink) -> Result<SimulationCounts, SimError> {
        unreachable_backend()
    }
    fn signal_state(&mut self, _: &str) -> Result<String, SimError> {
        unreachable_backend()
    }
    fn close(self: Box<Self>) -> Result<(), SimError> {
        Ok(())
    }
    fn describe(&self) -> String {
        format!("libsumo ({}, not built)", self.version)
    }
    fn pid(&self) -> Option<u32> {
        None
    }
}

/// Without libsumo no value of this type can be made (`start` always fails).
#[cfg(not(libsumo))]
fn unreachable_backend<T>() -> Result<T, SimError> {
    Err(SimError::Libsumo("this build has no libsumo backend".into()))
}
