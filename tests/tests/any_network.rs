//! Networks other than the grid, on real SUMO: the RESCO benchmark's eight scenarios (installed
//! by `make resco`) and two hand-built junctions, a T (three phases) and five arms, made here
//! with real netconvert.
//!
//! What is checked: every scenario loads with its routes and lights; SUMO's own programs never
//! green two links that conflict by the junctions' request tables (which is what says our map
//! from a light's links to its junctions' requests is right); the generic reader gives the grid
//! the same conflicts as the grid's own reader; and random decisions, every second for 900 s,
//! with the phases read from each light's program, never show conflicting greens, keep
//! carryover links green, show every yellow for exactly `yellow_s` before red, and turn a link
//! green only after its conflicting links were red for `all_red_s`: on the states SUMO shows.

use actor::config::SignalConfig;
use actor::install::SumoInstall;
use actor::netfile::NetFile;
use actor::network_scenario::NetworkScenario;
use actor::resco;
use actor::rng::SplitMix64;
use actor::signal::{Interval, Signal};
use actor::sim::{Simulation, TraciSimulation, VehicleSink};

fn green(c: u8) -> bool {
    c == b'G' || c == b'g'
}

struct Ignore;

impl VehicleSink for Ignore {
    fn vehicle(&mut self, _: &str, _: &str, _: f64, _: f64) {}
    fn arrived(&mut self, _: &str) {}
}

fn resco_scenario(name: &str) -> NetworkScenario {
    let files = resco::scenario_files(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    NetworkScenario::load(files).unwrap_or_else(|e| panic!("{name}: {e}"))
}

#[test]
fn every_resco_scenario_loads_and_its_own_programs_never_green_conflicting_links() {
    let expected_lights = [16, 16, 1, 3, 8, 1, 7, 21];
    for (name, want) in resco::NAMES.iter().zip(expected_lights) {
        let s = resco_scenario(name);
        assert_eq!(s.controlled.len(), want, "{name}: RESCO controls {want} lights");
        assert!(s.routes.vehicles + s.routes.flows > 0, "{name}: its route files have vehicles");
        assert!(!s.routes.scheduled.is_empty() || s.routes.flows > 0, "{name}: some vehicle departs inside the window");
        let (mut phases, mut foe_pairs, mut yielding_pairs_green) = (0, 0, 0);
        for light in &s.net.lights {
            let n = light.links.len();
            assert!(light.links.iter().any(|l| !l.is_empty()), "{name} {}: some link is controlled", light.id);
            foe_pairs += (0..n).flat_map(|a| (0..n).map(move |b| (a, b))).filter(|&(a, b)| light.foes[a][b]).count();
            for p in light.green_phases() {
                let state = &light.phases[p].state;
                assert_eq!(light.conflict_in(state), None, "{name} {}: SUMO's own phase {p} ({state})", light.id);
                let s = state.as_bytes();
                yielding_pairs_green += (0..n)
                    .flat_map(|a| (0..n).map(move |b| (a, b)))
                    .filter(|&(a, b)| green(s[a]) && green(s[b]) && light.foes[a][b])
                    .count();
                phases += 1;
            }
        }
        assert!(phases >= 2 * s.net.lights.len(), "{name}: {phases} green phases");
        assert!(foe_pairs > 0, "{name}: the request tables give foes");
        // Foes green together only where one yields (permissive turns): the programs have them,
        // so a conflict test that treated every foe as a conflict would refuse SUMO's programs.
        if *name == "cologne1" {
            assert!(yielding_pairs_green > 0, "cologne1's permissive lefts are green beside their foes");
        }
    }
}

#[test]
fn the_generic_reader_gives_the_grid_the_conflicts_the_grid_reader_does() {
    let world = integration_tests::world();
    let net = NetFile::load(&world.network.net_file).unwrap();
    assert_eq!(net.lights.len(), world.network.intersections.len());
    for j in &world.network.intersections {
        let light = net.light(&j.id).unwrap_or_else(|| panic!("light {}", j.id));
        assert_eq!(light.links.len(), j.links.len());
        for (k, link) in j.links.iter().enumerate() {
            let c = &light.links[k];
            assert_eq!(c.len(), 1);
            let from = &net.lanes[c[0].from_lane.unwrap()];
            assert_eq!(net.edges[from.edge].id, world.network.edges[j.incoming[link.approach as usize]].id);
            assert_eq!(from.index, link.from_lane);
        }
        for a in 0..j.links.len() {
            for b in 0..j.links.len() {
                assert_eq!(light.foes[a][b], j.foes[a][b] || j.foes[b][a], "{} links {a}, {b}", j.id);
            }
        }
    }
}

/// Random decisions for every controlled light, every second for `seconds`, checked on the
/// states SUMO shows. Returns (phase switches, carryover checks).
fn random_decisions_stay_safe(
    name: &str,
    scenario: &NetworkScenario,
    timing: SignalConfig,
    seconds: u32,
) -> (u64, u64) {
    let config = integration_tests::config();
    let install = SumoInstall::locate(None).unwrap();
    let mut sumo = TraciSimulation::start_binary(
        &install,
        &install.sumo(),
        &scenario.files.net,
        7,
        &config.sumo,
        &scenario.sumo_args(),
    )
    .unwrap_or_else(|e| panic!("{name}: SUMO starts: {e}"));
    let lights: Vec<_> = scenario.lights().collect();
    let tables: Vec<_> = (0..lights.len()).map(|j| scenario.phase_table(j)).collect();
    let mut signals: Vec<Signal<usize>> = tables.iter().map(|t| Signal::new(t.clone(), timing.clone(), 0)).collect();
    let mut rng = SplitMix64::new(5);
    let mut history: Vec<Vec<Vec<u8>>> = lights.iter().map(|l| vec![Vec::new(); l.links.len()]).collect();
    let (mut switches, mut carryover) = (0u64, 0u64);
    for _ in 0..seconds {
        let mut before = Vec::new();
        for (j, signal) in signals.iter_mut().enumerate() {
            before.push(signal.interval());
            if rng.below(3) == 0 {
                signal.decide(rng.below(tables[j].phase_count() as u64) as usize);
            }
            sumo.set_signal_state(&lights[j].id, &signal.state()).unwrap();
        }
        sumo.step(&mut Ignore).unwrap_or_else(|e| panic!("{name}: step: {e}"));
        for (j, light) in lights.iter().enumerate() {
            let shown = sumo.signal_state(&light.id).unwrap().into_bytes();
            assert_eq!(shown, signals[j].state().into_bytes(), "{name} {}: SUMO shows what was set", light.id);
            if let Some((a, b)) = light.conflict_in(std::str::from_utf8(&shown).unwrap()) {
                panic!(
                    "{name} {}: links {a} and {b} conflict and are both green in {}",
                    light.id,
                    String::from_utf8_lossy(&shown)
                );
            }
            if let Interval::Clearance { from, to, .. } = before[j] {
                for (k, &c) in shown.iter().enumerate() {
                    if tables[j].green[from][k] && tables[j].green[to][k] {
                        assert!(green(c), "{name} {}: carryover link {k} must stay green", light.id);
                        carryover += 1;
                    }
                }
            }
            if matches!(before[j], Interval::Green { .. }) && signals[j].in_clearance() {
                switches += 1;
            }
            for (k, &c) in shown.iter().enumerate() {
                history[j][k].push(c);
            }
            signals[j].advance();
        }
    }
    Box::new(sumo).close().unwrap();
    for (j, links) in history.iter().enumerate() {
        let light = lights[j];
        for (k, h) in links.iter().enumerate() {
            let mut t = 0;
            while t < h.len() {
                if h[t] != b'y' {
                    t += 1;
                    continue;
                }
                let start = t;
                while t < h.len() && h[t] == b'y' {
                    t += 1;
                }
                assert!(
                    start > 0 && green(h[start - 1]),
                    "{name} {} link {k}: yellow at {start} not after green",
                    light.id
                );
                if t < h.len() {
                    assert_eq!(
                        t - start,
                        timing.yellow_s as usize,
                        "{name} {} link {k}: yellow from {start}",
                        light.id
                    );
                    // `s` (stop, then go when clear: a right turn on red) is a red that yields.
                    assert!(
                        matches!(h[t], b'r' | b's'),
                        "{name} {} link {k}: yellow at {start} must end in red, not {}",
                        light.id,
                        h[t] as char
                    );
                }
            }
            for t in 1..h.len() {
                if green(h[t]) && !green(h[t - 1]) {
                    for (f, foe) in links.iter().enumerate() {
                        if light.conflicts[k][f] {
                            let window = &foe[t.saturating_sub(timing.all_red_s as usize)..=t];
                            assert!(
                                window[..window.len() - 1].iter().all(|&c| matches!(c, b'r' | b's'))
                                    && !matches!(window[window.len() - 1], b'G' | b'g' | b'y'),
                                "{name} {} link {k} turned green at {t} while conflicting link {f} was not red for {} s",
                                light.id,
                                timing.all_red_s
                            );
                        }
                    }
                }
            }
        }
    }
    (switches, carryover)
}

fn grid_timing() -> SignalConfig {
    SignalConfig { yellow_s: 3, all_red_s: 2, min_green_s: 5, ..SignalConfig::default() }
}

/// RESCO's timing: 3 s yellow (2 s on arterial4x4), no all-red; its decision step is the
/// minimum green here.
fn resco_timing(name: &str) -> SignalConfig {
    actor::netenv::NetWorld::resco_timing(&resco::protocol(name).unwrap()).0
}

fn check_resco(name: &str) {
    let s = resco_scenario(name);
    let (switches, carryover) = random_decisions_stay_safe(name, &s, grid_timing(), 900);
    assert!(switches > 20 * s.controlled.len() as u64, "{name}: random decisions switch often, got {switches}");
    let (switches, _) = random_decisions_stay_safe(name, &s, resco_timing(name), 600);
    assert!(switches > 10 * s.controlled.len() as u64, "{name} with RESCO's timing: {switches} switches");
    // Carryover exists where two green phases share a link (most real programs do).
    if matches!(name, "cologne1" | "cologne8" | "ingolstadt21") {
        assert!(carryover > 0, "{name}: carryover exercised");
    }
}

#[test]
fn safety_grid4x4() {
    check_resco("grid4x4");
}

#[test]
fn safety_arterial4x4() {
    check_resco("arterial4x4");
}

#[test]
fn safety_cologne1() {
    check_resco("cologne1");
}

#[test]
fn safety_cologne3() {
    check_resco("cologne3");
}

#[test]
fn safety_cologne8() {
    check_resco("cologne8");
}

#[test]
fn safety_ingolstadt1() {
    check_resco("ingolstadt1");
}

#[test]
fn safety_ingolstadt7() {
    check_resco("ingolstadt7");
}

#[test]
fn safety_ingolstadt21() {
    check_resco("ingolstadt21");
}

#[test]
fn safety_hand_built_t_junction_and_five_arms() {
    let dir = tempfile::tempdir().unwrap();
    let tee = integration_tests::hand_built(dir.path(), "tee", &[180.0, 0.0, 270.0], "incoming");
    assert_eq!(tee.green_phases[0].len(), 3, "the T has one phase per arm");
    let five = integration_tests::hand_built(dir.path(), "five", &[90.0, 162.0, 234.0, 306.0, 18.0], "opposites");
    assert!(five.green_phases[0].len() >= 4, "five arms: {:?}", five.green_phases);
    assert_eq!(five.net.lights[0].links.iter().filter(|l| !l.is_empty()).count(), five.net.lights[0].links.len());
    for (name, s) in [("tee", &tee), ("five", &five)] {
        let (switches, carryover) = random_decisions_stay_safe(name, s, grid_timing(), 900);
        assert!(switches > 20, "{name}: {switches} switches");
        if name == "five" {
            assert!(carryover > 0, "{name}: the five-arm program shares links between phases");
        }
    }
}

fn resco_world(name: &str) -> std::sync::Arc<actor::netenv::NetWorld> {
    let (timing, step) = actor::netenv::NetWorld::resco_timing(&resco::protocol(name).unwrap());
    let install = SumoInstall::locate(None).unwrap();
    actor::netenv::NetWorld::new(
        name,
        resco_scenario(name),
        install,
        integration_tests::config().sumo,
        timing,
        step,
        -1,
    )
    .unwrap()
}

#[test]
fn classical_controllers_run_a_resco_city_and_are_measured_by_rescos_delay() {
    use actor::netenv::{Controller, rollout};
    let world = resco_world("cologne1");
    let scheduled = world.scenario.routes.scheduled.len();
    let mut delays = Vec::new();
    for controller in [Controller::FixedTime, Controller::MaxPressure, Controller::Greedy] {
        let r = rollout(&world, controller, 3, None).unwrap();
        assert_eq!(r.controller, controller.name());
        // Every scheduled vehicle is counted: a trip SUMO wrote, or one never inserted.
        assert_eq!(r.vehicles, scheduled, "{r:?}");
        assert_eq!(r.trips + r.unfinished + r.never_inserted, scheduled);
        assert!(r.trips > scheduled * 9 / 10, "{r:?}");
        assert!(r.delay_s > 1.0 && r.delay_s < 200.0, "{r:?}");
        assert!(r.queue > 0.0 && r.waiting_to_enter >= 0.0);
        assert_eq!(r.teleports, 0, "no teleports with --time-to-teleport -1");
        delays.push(r.delay_s);
    }
    // Both adaptive rules beat the net's own fixed program on this one-light city, as in RESCO's
    // table (FIXED 56.5 s, MAXPRESSURE best 27.6 s, MAXWAVE 27.6 s).
    assert!(delays[1] < delays[0] && delays[2] < delays[0], "fixed, max-pressure, greedy: {delays:?}");
    // Same seed, same rollout.
    let again = rollout(&world, Controller::MaxPressure, 3, None).unwrap();
    let first = rollout(&world, Controller::MaxPressure, 3, None).unwrap();
    assert_eq!((again.delay_s, again.queue), (first.delay_s, first.queue));
}

#[test]
fn max_pressure_runs_a_hand_built_junction_and_a_bad_timing_is_refused() {
    use actor::netenv::{Controller, NetWorld, rollout};
    let dir = tempfile::tempdir().unwrap();
    let tee = integration_tests::hand_built(dir.path(), "tee", &[180.0, 0.0, 270.0], "incoming");
    let install = SumoInstall::locate(None).unwrap();
    let sumo = integration_tests::config().sumo;
    let world = NetWorld::new("tee", tee.clone(), install.clone(), sumo.clone(), grid_timing(), 10, -1).unwrap();
    assert_eq!(world.lights[0].movements.len(), 9, "the T's nine lane-to-lane connections (netconvert's)");
    assert!(world.lights[0].serves.iter().all(|s| s.iter().any(|&x| x)), "every phase serves a movement");
    let r = rollout(&world, Controller::MaxPressure, 1, None).unwrap();
    assert!(r.trips > 100, "{r:?}");
    let e = NetWorld::new("tee", tee, install, sumo, grid_timing(), 0, -1).unwrap_err().to_string();
    assert!(e.contains("decision step"), "{e}");
}

#[test]
fn an_approach_continues_upstream_past_a_short_incoming_lane_so_max_pressure_does_not_starve_it() {
    use actor::netenv::{Controller, approach, rollout};
    // ingolstadt7: gneJ143's approach from the north-west is a 0.92 m edge behind a priority
    // junction; the queue stands on the edge before it.
    let s = resco_scenario("ingolstadt7");
    let short = s.net.lane("10425609#1_1").unwrap();
    assert!(s.net.lanes[short].length < 1.0);
    let a = approach(&s.net, short, 200.0);
    let upstream = s.net.lane("10425609#0_1").unwrap();
    assert!(a.iter().any(|&(l, offset)| l == upstream && (offset - s.net.lanes[short].length).abs() < 1e-9), "{a:?}");
    assert_eq!(approach(&s.net, short, 0.5), vec![(short, 0.0)], "within its own length, the lane alone");
    // Seen only on the 0.92 m lane, that queue never won a phase: 270 of 3031 vehicles were never
    // inserted at its entry. Along the approach, under 1 % are.
    let world = resco_world("ingolstadt7");
    for controller in [Controller::MaxPressure, Controller::Greedy] {
        let r = rollout(&world, controller, 1, None).unwrap();
        assert!(r.never_inserted * 100 < r.vehicles, "{controller:?}: {r:?}");
    }
}

/// The record as its JSON line reads back, without its wall time (the one field that differs).
fn comparable(r: &plumbing::events::NetRolloutRecord) -> serde_json::Value {
    let mut v = serde_json::to_value(r).unwrap();
    v.as_object_mut().unwrap().remove("wall_s");
    serde_json::from_str(&v.to_string()).unwrap()
}

#[test]
fn libsumo_in_the_actors_process_gives_the_records_traci_gives() {
    use actor::netenv::{Controller, rollout};
    // In this process over TraCI (the tests' backend), in `actor network evaluate`'s own process
    // over libsumo: the same samples, so the same decisions, the same traffic, the same record.
    let world = resco_world("cologne3");
    for controller in [Controller::MaxPressure, Controller::Greedy] {
        let over_traci = rollout(&world, controller, 4, None).unwrap();
        let out = std::process::Command::new(integration_tests::binary("actor"))
            .current_dir(integration_tests::root())
            .args(["--backend", "libsumo", "network", "evaluate", "--resco", "cologne3", "--seeds", "4"])
            .args(["--controller", controller.name()])
            .output()
            .expect("actor network evaluate starts");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "actor network evaluate failed: {stderr}");
        let stdout = String::from_utf8_lossy(&out.stdout);
        let lines: Vec<&str> = stdout.lines().collect();
        assert_eq!(lines.len(), 1, "one JSON line and nothing else on stdout: {stdout}");
        let over_libsumo: plumbing::events::NetRolloutRecord = serde_json::from_str(lines[0]).unwrap();
        assert!(over_traci.trips > 1000, "{over_traci:?}");
        assert_eq!(comparable(&over_libsumo), comparable(&over_traci), "{}: the backends differ", controller.name());
    }
}

/// libsumo carries some of SUMO's state from one simulation to the next in a process: on
/// cologne1, max-pressure's seed 3 gave 26.676 s after seeds 1 and 2 in one process, 25.186 s
/// alone. `actor network evaluate` runs each rollout in a process of its own, so the last record
/// of `--seeds 1,2,3` is seed 3's alone, which TraCI (a new SUMO per rollout) gives too.
#[test]
fn a_libsumo_record_does_not_depend_on_the_rollouts_before_it() {
    use actor::netenv::{Controller, rollout};
    let world = resco_world("cologne1");
    let over_traci = rollout(&world, Controller::MaxPressure, 3, None).unwrap();
    let out = std::process::Command::new(integration_tests::binary("actor"))
        .current_dir(integration_tests::root())
        .args(["--backend", "libsumo", "network", "evaluate", "--resco", "cologne1"])
        .args(["--controller", "max-pressure", "--seeds", "1,2,3"])
        .output()
        .expect("actor network evaluate starts");
    assert!(out.status.success(), "actor network evaluate failed: {}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let records: Vec<plumbing::events::NetRolloutRecord> =
        stdout.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(records.iter().map(|r| r.seed).collect::<Vec<_>>(), [1, 2, 3], "{stdout}");
    assert!(over_traci.trips > 1000, "{over_traci:?}");
    assert_eq!(comparable(&records[2]), comparable(&over_traci), "seed 3 after seeds 1 and 2");
}

/// `actor network derive` on cologne1 with real duarouter: the groups' files carry their headers
/// and vehicle counts, load as scenarios of the same net, and run under SUMO; the same spec
/// writes the same files again; a spec with a bad step is refused naming the file and group.
#[test]
fn derived_demand_groups_are_written_reproducibly_and_run_under_sumo() {
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("groups.toml");
    std::fs::write(
        &spec,
        "[[group]]\nname = \"g0\"\nset = \"training\"\n\
         [[group]]\nname = \"g1-up\"\nset = \"training\"\nseed = 1\nsteps = [{ volume = { factor = 1.25 } }]\n\
         [[group]]\nname = \"e0\"\nset = \"evaluation\"\nseed = 2\n\
         steps = [{ compress = { factor = 0.6 } }, { reroute = { seed = 5, random_factor = 2.0 } }]\n",
    )
    .unwrap();
    let derive =
        |out: &std::path::Path, spec: &std::path::Path| integration_tests::derive_groups("cologne1", spec, out);
    let out = dir.path().join("a");
    let run = derive(&out, &spec);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let groups: Vec<actor::derive::DerivedGroup> =
        String::from_utf8_lossy(&run.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let names: Vec<&str> = groups.iter().map(|g| g.name.as_str()).collect();
    assert_eq!(names, ["g0", "g1-up", "e0"]);
    let original = resco_scenario("cologne1");
    assert_eq!(groups[0].vehicles, original.routes.vehicles, "group 0 is the scenario's routes");
    let ratio = groups[1].vehicles as f64 / groups[0].vehicles as f64;
    assert!((ratio - 1.25).abs() < 0.05, "{ratio}");
    assert_eq!(groups[2].vehicles, groups[0].vehicles, "compressing and rerouting keep every vehicle");
    let manifest = std::fs::read_to_string(out.join("groups.toml")).unwrap();
    assert!(manifest.contains("scenario = \"cologne1\"") && manifest.contains("set = \"evaluation\""), "{manifest}");
    for g in &groups {
        let text = std::fs::read_to_string(out.join(&g.file)).unwrap();
        assert!(text.contains(&format!("Demand group `{}`", g.name)), "{}", &text[..300]);
        assert!(text.contains(&format!("Vehicles: {} (", g.vehicles)), "{}", &text[..400]);
        // Each loads as a scenario of the same net (every edge its routes name exists) …
        let mut files = original.files.clone();
        files.routes = vec![out.join(&g.file)];
        let loaded = NetworkScenario::load(files).unwrap();
        assert_eq!(loaded.routes.vehicles, g.vehicles);
    }
    let rerouted = std::fs::read_to_string(out.join("e0.rou.xml")).unwrap();
    assert!(rerouted.contains("<route edges="), "duarouter wrote routes");
    assert!(rerouted.contains("rerouted by duarouter (weights.random-factor 2, seed 5)"));
    // … and runs: max-pressure on the rerouted, compressed group.
    let eval = std::process::Command::new(integration_tests::binary("actor"))
        .current_dir(integration_tests::root())
        .args([
            "network",
            "evaluate",
            "--controller",
            "max-pressure",
            "--seeds",
            "1",
            "--begin",
            "25200",
            "--end",
            "28800",
        ])
        .arg("--net")
        .arg(&original.files.net)
        .arg("--routes")
        .arg(out.join("e0.rou.xml"))
        .output()
        .unwrap();
    assert!(eval.status.success(), "{}", String::from_utf8_lossy(&eval.stderr));
    let record: plumbing::events::NetRolloutRecord =
        serde_json::from_str(String::from_utf8_lossy(&eval.stdout).lines().next().unwrap()).unwrap();
    assert!(record.trips > 1000, "{record:?}");
    // The same spec writes the same files.
    let again = dir.path().join("b");
    assert!(derive(&again, &spec).status.success());
    for g in &groups {
        assert_eq!(
            std::fs::read(out.join(&g.file)).unwrap(),
            std::fs::read(again.join(&g.file)).unwrap(),
            "{}",
            g.name
        );
    }
    // A bad step is refused before anything is written, naming the file and the group.
    std::fs::write(&spec, std::fs::read_to_string(&spec).unwrap().replace("0.6", "1.6")).unwrap();
    let bad = derive(&dir.path().join("c"), &spec);
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && stderr.contains("groups.toml: group e0: step"), "{stderr}");
    assert!(!dir.path().join("c").exists());
}

/// cologne1 under its departures compressed ×0.5 (the benchmark's evaluation group
/// `e2-peak-0.5`), max-pressure, SUMO seed 7: with RESCO's fixed 3 s clearance a left turner
/// waiting inside the junction for a gap is still there when the crossing stream gets green, the
/// two block each other on the junction's internal lanes and, with no teleports, the net stops
/// for good (over a thousand vehicles never get in). Holding the red on the links losing their
/// green until their vehicles are out (`--clearance-extension`) keeps it moving.
#[test]
fn holding_the_clearance_while_the_junction_is_occupied_prevents_cologne1s_junction_deadlock() {
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("groups.toml");
    std::fs::write(
        &spec,
        "[[group]]\nname = \"g0\"\nset = \"training\"\n\
         [[group]]\nname = \"e2-peak-0.5\"\nset = \"evaluation\"\nseed = 102\nsteps = [{ compress = { factor = 0.5 } }]\n",
    )
    .unwrap();
    let out = dir.path().join("groups");
    let derive = integration_tests::derive_groups("cologne1", &spec, &out);
    assert!(derive.status.success(), "{}", String::from_utf8_lossy(&derive.stderr));
    let evaluate = |extension: u32| -> plumbing::events::NetRolloutRecord {
        let run = std::process::Command::new(integration_tests::binary("actor"))
            .current_dir(integration_tests::root())
            .args(["network", "evaluate", "--resco", "cologne1", "--controller", "max-pressure", "--seeds", "7"])
            .arg("--routes")
            .arg(out.join("e2-peak-0.5.rou.xml"))
            .args(["--clearance-extension", &extension.to_string()])
            .output()
            .expect("actor network evaluate starts");
        assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
        serde_json::from_str(String::from_utf8_lossy(&run.stdout).lines().next().unwrap()).unwrap()
    };
    let fixed = evaluate(0);
    assert!(fixed.never_inserted > 1000 && fixed.delay_s > 1000.0, "the fixed clearance deadlocks: {fixed:?}");
    let held = evaluate(10);
    assert_eq!(held.never_inserted, 0, "{held:?}");
    assert_eq!(held.teleports, 0, "{held:?}");
    assert!(held.delay_s < fixed.delay_s / 2.0, "{held:?}");
    assert_eq!(held.vehicles, fixed.vehicles);
}
