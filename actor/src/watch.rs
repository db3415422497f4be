//! `actor watch`: one evaluation rollout shown in sumo-gui, so that what a user watches is what
//! the report measured.
//!
//! The rollout is [`evaluate::drive`]'s, in the same [`evaluation_world`] with the same demand,
//! seed, signal timing and decisions as `actor evaluate`; only the backend differs: sumo-gui
//! driven over TraCI instead of libsumo (the backends agree bit for bit, see the `backends`
//! test). Beside each intersection a point of interest carries its phase as text (sumo-gui draws
//! a POI's type), and one more above the grid names the controller, the policy version, the
//! group and the seed. A screenshot of the view can be saved at a chosen simulated second.
//!
//! `actor network watch` does the same for a scenario from files ([`watch_network`]): the
//! rollout of `actor network evaluate` (same seed, timing and decisions, so the same record),
//! each controlled light labelled with its green phase (the net's phase index) or the switch
//! under way.
//!
//! Closing sumo-gui's window ends the run: the next step finds the connection closed, the
//! rollout stops with [`Watched::Closed`] and the child is reaped, so no SUMO is left behind.

use std::cell::RefCell;
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use plumbing::events::{NetRolloutRecord, RolloutRecord};

use crate::demand::OdMatrix;
use crate::env::{EnvError, Environment, World};
use crate::evaluate::{self, EvaluateError, Evaluated, Rollout, evaluation_world};
use crate::netenv::{Driver, NetEnv, NetEnvError, NetWorld};
use crate::signal::Interval;
use crate::sim::{SimError, Simulation, SimulationCounts, TraciSimulation, VehicleSink};
use crate::traci::TraciError;

/// sumo-gui's one view.
pub const VIEW: &str = "View #0";

/// How to show the rollout.
#[derive(Debug, Clone)]
pub struct WatchOptions {
    /// Milliseconds sumo-gui waits between steps (its `--delay`); 0 runs as fast as it draws.
    pub delay_ms: u32,
    /// Save a screenshot of the view (PNG, or any format sumo-gui knows from the extension).
    pub screenshot: Option<PathBuf>,
    /// The simulated second the screenshot shows (default: the rollout's last).
    pub screenshot_at_s: Option<u64>,
    /// sumo-gui's window, pixels (width, height).
    pub window: (u32, u32),
    /// Size of the labels' text (sumo-gui's `poiType_size`, constant on the screen).
    pub label_size: f64,
}

impl Default for WatchOptions {
    fn default() -> Self {
        Self { delay_ms: 100, screenshot: None, screenshot_at_s: None, window: (1280, 960), label_size: 60.0 }
    }
}

/// Why a watched rollout could not run.
#[derive(Debug, thiserror::Error)]
pub enum WatchError {
    #[error(
        "no display for sumo-gui: DISPLAY is not set. Run it in a desktop session, or under a \
         virtual display: `xvfb-run -a actor watch …` (Debian's package `xvfb`)"
    )]
    NoDisplay,
    #[error("sumo-gui is not in the SUMO installation: {0} does not exist")]
    NoGui(PathBuf),
    #[error("the screenshot time {at_s} s is outside the rollout's 1..={seconds} s")]
    ScreenshotTime { at_s: u64, seconds: u64 },
    #[error("cannot write sumo-gui's view settings {path}: {source}")]
    Settings { path: PathBuf, source: std::io::Error },
    #[error("sumo-gui did not write the screenshot {path} within {seconds} s")]
    Screenshot { path: PathBuf, seconds: u64 },
    #[error(transparent)]
    Evaluate(#[from] EvaluateError),
    #[error(transparent)]
    Network(#[from] NetEnvError),
}

/// How a watched rollout ended.
#[derive(Debug)]
pub enum Watched {
    /// It ran to its end: the record, equal to `actor evaluate`'s for the same seed (but for
    /// the wall time).
    Finished(Box<RolloutRecord>),
    /// sumo-gui was closed at simulated second `at_s`; the run stopped there.
    Closed { at_s: f64 },
}

/// Runs one rollout of `evaluated` on `demand` in sumo-gui (see the module documentation).
pub fn watch(
    world: &Arc<World>,
    evaluated: &Evaluated,
    demand: OdMatrix,
    settings: Rollout,
    options: &WatchOptions,
) -> Result<Watched, WatchError> {
    let (gui, at_s) = gui_and_screenshot_time(&world.install, settings.seconds, options)?;
    let started = Instant::now();
    let world = gui_world(&evaluation_world(world));
    let view = ViewSettings::write(options)?;
    let extra = gui_args(options, view.path());
    let sim = TraciSimulation::start_binary(
        &world.install,
        &gui,
        &world.network.net_file,
        settings.seed,
        &world.config.sumo,
        &extra,
    )
    .map_err(|source| EvaluateError::Env(EnvError::Sim { time: 0.0, source }))?;
    let overlay = Rc::new(RefCell::new(Overlay::default()));
    let mut sim = GuiSimulation { inner: sim, overlay: overlay.clone() };
    sim.label_intersections(&world, &title(evaluated, &settings))
        .map_err(|source| EvaluateError::Env(EnvError::Sim { time: 0.0, source }))?;
    let env = Environment::with_simulation(world.clone(), Box::new(sim), demand, settings.seed)
        .map_err(EvaluateError::Env)?;

    let ids: Vec<String> = world.network.intersections.iter().map(|j| j.id.clone()).collect();
    let mut shown: Vec<String> = vec![String::new(); ids.len()];
    let screenshot = options.screenshot.as_ref().map(|p| absolute(p));
    if let Some(path) = &screenshot {
        let _ = std::fs::remove_file(path);
        // The first second's screenshot goes with the first step.
        if at_s == 1 {
            overlay.borrow_mut().screenshot = Some(path.display().to_string());
        }
    }
    let mut each_step = |env: &Environment| {
        let mut overlay = overlay.borrow_mut();
        for (j, signal) in env.signals().iter().enumerate() {
            let text = format!("{} {}", ids[j], describe(signal.interval()));
            if text != shown[j] {
                overlay.labels.push((label_id(&ids[j]), text.clone()));
                shown[j] = text;
            }
        }
        // Queued with the step that simulates second `at_s`, drawn once it has.
        let now = env.time().round() as u64;
        if let Some(path) = &screenshot
            && now + 1 == at_s
        {
            overlay.screenshot = Some(path.display().to_string());
        }
    };
    let result = evaluate::drive(&world, env, evaluated, settings, started, &mut each_step);
    match result {
        Ok(record) => {
            if let Some(path) = &screenshot {
                wait_for_file(path, Duration::from_secs(10))
                    .map_err(|()| WatchError::Screenshot { path: path.clone(), seconds: 10 })?;
            }
            Ok(Watched::Finished(Box::new(record)))
        }
        Err(EvaluateError::Env(EnvError::Sim { time, source: SimError::Traci(e) })) if gui_closed(&e) => {
            Ok(Watched::Closed { at_s: time })
        }
        Err(e) => Err(e.into()),
    }
}

/// How a watched rollout of a scenario from files ended.
#[derive(Debug)]
pub enum NetWatched {
    /// It ran to the window's end: the record, equal to `actor network evaluate`'s for the
    /// same seed (but for the wall time).
    Finished(Box<NetRolloutRecord>),
    /// sumo-gui was closed at simulated time `at_s`; the run stopped there.
    Closed { at_s: f64 },
}

/// Runs one rollout of `driver` on `world`'s window with `seed` in sumo-gui (see the module
/// documentation); `options.screenshot_at_s` counts seconds into the window.
pub fn watch_network(
    world: &Arc<NetWorld>,
    driver: &Driver,
    seed: u64,
    options: &WatchOptions,
) -> Result<NetWatched, WatchError> {
    let files = &world.scenario.files;
    let (begin, seconds) = (u64::from(files.begin_s), u64::from(files.end_s - files.begin_s));
    let (gui, at_s) = gui_and_screenshot_time(&world.install, seconds, options)?;
    let view = ViewSettings::write(options)?;
    let extra = gui_args(options, view.path());
    let mut sumo = world.sumo.clone();
    sumo.reply_timeout_s = 7.0 * 86_400.0;
    let overlay = Rc::new(RefCell::new(Overlay::default()));
    let screenshot = options.screenshot.as_ref().map(|p| absolute(p));
    if let Some(path) = &screenshot {
        let _ = std::fs::remove_file(path);
        if at_s == 1 {
            overlay.borrow_mut().screenshot = Some(path.display().to_string());
        }
    }
    let ids: Vec<String> = world.lights.iter().map(|l| l.id.clone()).collect();
    let title = format!("{} | {} | seed {seed}", driver.name(), world.name);
    let mut launch = |mut args: Vec<String>| -> Result<Box<dyn Simulation>, SimError> {
        args.extend(extra.iter().cloned());
        let inner = TraciSimulation::launch(&world.install, &gui, args, &sumo)?;
        let mut sim = GuiSimulation { inner, overlay: overlay.clone() };
        let at: Vec<(String, (f64, f64))> = world
            .scenario
            .controlled
            .iter()
            .map(|&k| {
                let light = &world.scenario.net.lights[k];
                (light.id.clone(), light.position)
            })
            .collect();
        sim.place_labels(&at, &title)?;
        Ok(Box::new(sim))
    };
    let mut shown: Vec<String> = vec![String::new(); ids.len()];
    let mut last_time = f64::from(files.begin_s);
    let mut each_step = |env: &NetEnv| {
        last_time = env.time();
        let mut overlay = overlay.borrow_mut();
        for (j, id) in ids.iter().enumerate() {
            let text = match env.signals().get(j).map(|s| s.interval()) {
                Some(interval) => format!("{id} {}", describe_net(interval, &world.scenario.green_phases[j])),
                None => format!("{id} own program"),
            };
            if text != shown[j] {
                overlay.labels.push((label_id(id), text.clone()));
                shown[j] = text;
            }
        }
        let now = (env.time().round() as u64).saturating_sub(begin);
        if let Some(path) = &screenshot
            && now + 1 == at_s
        {
            overlay.screenshot = Some(path.display().to_string());
        }
    };
    match crate::netenv::rollout_on(world, driver, seed, None, &mut launch, &mut each_step) {
        Ok(record) => {
            if let Some(path) = &screenshot {
                wait_for_file(path, Duration::from_secs(10))
                    .map_err(|()| WatchError::Screenshot { path: path.clone(), seconds: 10 })?;
            }
            Ok(NetWatched::Finished(Box::new(record)))
        }
        Err(NetEnvError::Sim(SimError::Traci(e))) if gui_closed(&e) => Ok(NetWatched::Closed { at_s: last_time }),
        Err(e) => Err(e.into()),
    }
}

/// What both watches need first: a display, `install`'s sumo-gui, and the second of a rollout of
/// `seconds` the screenshot shows (by default its last).
fn gui_and_screenshot_time(
    install: &crate::install::SumoInstall,
    seconds: u64,
    options: &WatchOptions,
) -> Result<(PathBuf, u64), WatchError> {
    if std::env::var_os("DISPLAY").is_none_or(|d| d.is_empty()) {
        return Err(WatchError::NoDisplay);
    }
    let gui = install.sumo_gui();
    if !gui.is_file() {
        return Err(WatchError::NoGui(gui));
    }
    let at_s = options.screenshot_at_s.unwrap_or(seconds);
    if options.screenshot.is_some() && !(1..=seconds).contains(&at_s) {
        return Err(WatchError::ScreenshotTime { at_s, seconds });
    }
    Ok((gui, at_s))
}

/// A light's label on a scenario from files: its green phase by the net's phase index, or the
/// switch under way.
fn describe_net(interval: Interval<usize>, net_index: &[usize]) -> String {
    let name = |p: usize| net_index.get(p).map_or_else(|| format!("action {p}"), |i| format!("phase {i}"));
    match interval {
        Interval::Green { phase, .. } => name(phase),
        Interval::Clearance { to, .. } => format!("clearance to {}", name(to)),
    }
}

/// `world` with a reply timeout long enough for a user who pauses the GUI.
fn gui_world(world: &Arc<World>) -> Arc<World> {
    world.with_config(|c| c.sumo.reply_timeout_s = 7.0 * 86_400.0)
}

/// sumo-gui's own options: start at once, quit when the client closes, the delay, the window
/// and the view settings.
fn gui_args(options: &WatchOptions, settings: &Path) -> Vec<String> {
    vec![
        "--start".into(),
        "--quit-on-end".into(),
        "--delay".into(),
        options.delay_ms.to_string(),
        "--window-size".into(),
        format!("{},{}", options.window.0, options.window.1),
        "--gui-settings-file".into(),
        settings.display().to_string(),
    ]
}

/// Whether a TraCI error means sumo-gui went away (its window was closed).
fn gui_closed(error: &TraciError) -> bool {
    matches!(error, TraciError::Closed { .. } | TraciError::Io(_))
}

/// The text beside an intersection: its phase, or the switch under way.
fn describe(interval: Interval) -> String {
    match interval {
        Interval::Green { phase, .. } => phase.name().to_owned(),
        Interval::Clearance { to, .. } => format!("clearance to {}", to.name()),
    }
}

/// The text above the grid: who decides, the policy version, the group and the seed.
fn title(evaluated: &Evaluated, settings: &Rollout) -> String {
    let who = match evaluated {
        Evaluated::Classical(_) => evaluated.label(),
        Evaluated::Policy { label, policy } => format!("{label} (policy version {})", policy.version()),
    };
    format!("{who} | group {} | seed {}", settings.group, settings.seed)
}

fn label_id(intersection: &str) -> String {
    format!("watch-{intersection}")
}

fn absolute(path: &Path) -> PathBuf {
    std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf())
}

fn wait_for_file(path: &Path, timeout: Duration) -> Result<(), ()> {
    let deadline = Instant::now() + timeout;
    loop {
        // sumo-gui writes the file in place: wait until its size stops changing.
        if let Ok(a) = std::fs::metadata(path).map(|m| m.len())
            && a > 0
        {
            std::thread::sleep(Duration::from_millis(200));
            if std::fs::metadata(path).map(|m| m.len()).ok() == Some(a) {
                return Ok(());
            }
        }
        if Instant::now() > deadline {
            return Err(());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// What the rollout asks sumo-gui to show, sent with the next step.
#[derive(Default)]
struct Overlay {
    /// (POI id, new text).
    labels: Vec<(String, String)>,
    /// A screenshot file to save once the next step is drawn.
    screenshot: Option<String>,
}

/// sumo-gui over TraCI, with the watch's labels and screenshots sent along with each step.
struct GuiSimulation {
    inner: TraciSimulation,
    overlay: Rc<RefCell<Overlay>>,
}

impl GuiSimulation {
    /// One POI beside each intersection (its phase as text) and one above the grid (`title`).
    fn label_intersections(&mut self, world: &World, title: &str) -> Result<(), SimError> {
        let mut positions = Vec::new();
        for j in &world.network.intersections {
            let p = self.inner.client().junction_position(&j.id).map_err(|e| self.inner.explain(e))?;
            positions.push(p);
        }
        let at: Vec<(String, (f64, f64))> =
            world.network.intersections.iter().map(|j| j.id.clone()).zip(positions).collect();
        self.place_labels(&at, title)
    }

    /// One POI beside each `(id, position)` (its text set by the steps) and `title` above them all.
    fn place_labels(&mut self, at: &[(String, (f64, f64))], title: &str) -> Result<(), SimError> {
        let (min_x, max_y) = at.iter().fold((f64::MAX, f64::MIN), |(x, y), (_, p)| (x.min(p.0), y.max(p.1)));
        let client = self.inner.client();
        for (id, (x, y)) in at {
            // East of the junction, between the roads of the rotated grid.
            client.queue_poi_add(&label_id(id), (x + 24.0, y - 4.0), [0, 0, 0, 0], id, 100);
        }
        client.queue_poi_add("watch-title", (min_x, max_y + 80.0), [0, 0, 0, 0], title, 100);
        client.flush().map_err(|e| self.inner.explain(e).into())
    }
}

impl Simulation for GuiSimulation {
    fn add_route(&mut self, id: &str, edges: &[&str]) -> Result<(), SimError> {
        self.inner.add_route(id, edges)
    }

    fn add_vehicle(&mut self, id: &str, route: &str) -> Result<(), SimError> {
        self.inner.add_vehicle(id, route)
    }

    fn add_departure(&mut self, departure: &crate::sim::Departure<'_>) -> Result<(), SimError> {
        self.inner.add_departure(departure)
    }

    fn follow_route_files(&mut self) -> Result<(), SimError> {
        self.inner.follow_route_files()
    }

    fn set_signal_state(&mut self, tls: &str, state: &str) -> Result<(), SimError> {
        self.inner.set_signal_state(tls, state)
    }

    fn step(&mut self, sink: &mut dyn VehicleSink) -> Result<SimulationCounts, SimError> {
        let mut overlay = self.overlay.borrow_mut();
        let client = self.inner.client();
        for (id, text) in overlay.labels.drain(..) {
            client.queue_poi_type(&id, &text);
        }
        if let Some(file) = overlay.screenshot.take() {
            client.queue_screenshot(VIEW, &file, -1, -1);
        }
        drop(overlay);
        self.inner.step(sink)
    }

    fn signal_state(&mut self, tls: &str) -> Result<String, SimError> {
        self.inner.signal_state(tls)
    }

    fn close(self: Box<Self>) -> Result<(), SimError> {
        Box::new(self.inner).close()
    }

    fn describe(&self) -> String {
        format!("sumo-gui, {}", self.inner.describe())
    }

    fn pid(&self) -> Option<u32> {
        self.inner.pid()
    }
}

/// sumo-gui's view settings for the watch, in a file removed when dropped: a white
/// background, vehicles drawn 2.5 times their size (queues show at the whole grid's zoom) and
/// the POIs' types drawn as text on white.
struct ViewSettings(PathBuf);

impl ViewSettings {
    fn write(options: &WatchOptions) -> Result<Self, WatchError> {
        let path = std::env::temp_dir().join(format!("actor-watch-{}.view.xml", std::process::id()));
        // Text of a constant size on the screen, white behind it.
        let text = format!(
            "<viewsettings>\n    <scheme name=\"actor watch\">\n        <background backgroundColor=\"white\" \
             showGrid=\"0\"/>\n        <vehicles vehicleExaggeration=\"2.5\" minVehicleSize=\"1.00\"/>\n        <pois poi_minSize=\"0.00\" poi_exaggeration=\"1.00\" poi_constantSize=\"0\" \
             poiName_show=\"0\" poiType_show=\"1\" poiType_size=\"{}\" poiType_color=\"black\" \
             poiType_bgColor=\"255,255,255,220\" poiType_constantSize=\"1\"/>\n    </scheme>\n    \
             <delay value=\"{}\"/>\n</viewsettings>\n",
            options.label_size, options.delay_ms
        );
        std::fs::write(&path, text).map_err(|source| WatchError::Settings { path: path.clone(), source })?;
        Ok(Self(path))
    }

    fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for ViewSettings {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::signal::Phase;

    #[test]
    fn gui_closing_is_told_from_other_failures() {
        assert!(gui_closed(&TraciError::Closed { status: String::new() }));
        assert!(gui_closed(&TraciError::Io(std::io::Error::from(std::io::ErrorKind::ConnectionReset))));
        assert!(!gui_closed(&TraciError::Timeout { seconds: 1.0 }));
        assert!(!gui_closed(&TraciError::Rejected { command: 0xc7, message: "no".into() }));
    }

    #[test]
    fn the_gui_starts_at_once_quits_with_the_client_and_reads_the_view_settings() {
        let options = WatchOptions { delay_ms: 20, ..WatchOptions::default() };
        let args = gui_args(&options, Path::new("/tmp/v.xml"));
        let joined = args.join(" ");
        assert!(joined.starts_with("--start --quit-on-end --delay 20 "), "{joined}");
        assert!(joined.ends_with("--window-size 1280,960 --gui-settings-file /tmp/v.xml"), "{joined}");
        let settings = ViewSettings::write(&options).unwrap();
        let text = std::fs::read_to_string(settings.path()).unwrap();
        assert!(text.contains("poiType_show=\"1\"") && text.contains("<delay value=\"20\"/>"), "{text}");
        let path = settings.path().to_path_buf();
        drop(settings);
        assert!(!path.exists());
    }

    #[test]
    fn labels_name_the_phase_and_the_switch_under_way() {
        let green = Interval::Green { phase: Phase::NorthSouthLeft, elapsed: 3 };
        assert_eq!(describe(green), "N-S left");
        let switching = Interval::Clearance { from: Phase::North, to: Phase::EastWestStraightRight, elapsed: 1 };
        assert_eq!(describe(switching), "clearance to E-W straight");
        let names: std::collections::BTreeSet<_> = Phase::ALL.iter().map(|p| p.name()).collect();
        assert_eq!(names.len(), 8, "every phase has its own name");
    }
}
