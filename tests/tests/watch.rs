//! `actor watch` in a real sumo-gui under a virtual display (Xvfb): the watched rollout's record
//! equals `actor evaluate`'s for the same seed, its screenshot is a real picture of the grid,
//! closing the GUI ends the run cleanly with no SUMO left behind, and without a display it says
//! so; `actor network watch` on a RESCO city likewise equals `actor network evaluate`. Needs
//! `xvfb-run` (Debian's `xvfb`, which `make test` installs where it can).

use integration_tests::{binary, root, unavailable};
use plumbing::events::RolloutRecord;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The record as its JSON line reads back, without its wall time.
fn comparable(line: &str) -> serde_json::Value {
    let record: RolloutRecord = serde_json::from_str(line).expect("a rollout record");
    let mut v: serde_json::Value = serde_json::from_str(&serde_json::to_string(&record).unwrap()).unwrap();
    v.as_object_mut().unwrap().remove("wall_s");
    v
}

fn xvfb_available() -> bool {
    Command::new("xvfb-run").arg("--help").stdout(Stdio::null()).stderr(Stdio::null()).status().is_ok()
}

/// `xvfb-run -a` with a screen deep enough for sumo-gui's OpenGL view, then `actor ARGS`.
fn under_xvfb(args: &[&str]) -> Command {
    let mut c = Command::new("xvfb-run");
    c.current_dir(root()).args(["-a", "-s", "-screen 0 1280x1024x24"]).arg(binary("actor")).args(args);
    c
}

/// Width, height and the share of the most common colour of a PNG.
fn picture(path: &Path) -> (u32, u32, f64, usize) {
    let bytes = std::fs::read(path).expect("the screenshot exists");
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "not a PNG: {}", path.display());
    let mut reader = png::Decoder::new(std::io::Cursor::new(bytes)).read_info().expect("a readable PNG");
    let mut pixels = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut pixels).expect("one frame");
    let channels = info.color_type.samples();
    let mut counts = std::collections::HashMap::<&[u8], usize>::new();
    let data = &pixels[..info.buffer_size()];
    for px in data.chunks(channels) {
        *counts.entry(px).or_default() += 1;
    }
    let total = data.len() / channels;
    let top = counts.values().copied().max().unwrap_or(0);
    (info.width, info.height, top as f64 / total as f64, counts.len())
}

/// Child processes of `pid` (from /proc).
fn children(pid: u32) -> Vec<(u32, String)> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(child) = entry.file_name().to_string_lossy().parse::<u32>() else { continue };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{child}/stat")) else { continue };
        // pid (comm) state ppid …; comm may hold spaces, so split after the last ')'.
        let Some((head, rest)) = stat.rsplit_once(')') else { continue };
        let comm = head.split_once('(').map_or("", |(_, c)| c).to_owned();
        if rest.split_whitespace().nth(1).and_then(|p| p.parse::<u32>().ok()) == Some(pid) {
            out.push((child, comm));
        }
    }
    out
}

/// Every process below `pid`, depth first.
fn descendants(pid: u32) -> Vec<(u32, String)> {
    let mut all = Vec::new();
    for (child, comm) in children(pid) {
        all.push((child, comm));
        all.extend(descendants(child));
    }
    all
}

#[test]
fn watch_shows_the_rollout_evaluate_measures_and_saves_a_real_screenshot() {
    if !xvfb_available() {
        return unavailable("watch", "xvfb-run is not installed (Debian's package `xvfb`)");
    }
    let dir = tempfile::tempdir().unwrap();
    let shot = dir.path().join("max-pressure-g0.png");
    let shot_arg = shot.display().to_string();
    let started = Instant::now();
    let out = under_xvfb(&[
        "watch",
        "--controller",
        "max-pressure",
        "--group",
        "0",
        "--seconds",
        "120",
        "--seed",
        "3",
        "--delay",
        "0",
        "--screenshot",
        &shot_arg,
    ])
    .output()
    .expect("xvfb-run starts");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "actor watch failed: {stderr}");
    eprintln!("actor watch: 120 s in sumo-gui in {:.1} s wall", started.elapsed().as_secs_f64());
    let watched = String::from_utf8_lossy(&out.stdout);
    let watched = watched.lines().last().expect("watch prints the record");

    let out = Command::new(binary("actor"))
        .current_dir(root())
        .args(["--backend", "libsumo", "evaluate", "--controller", "max-pressure", "--group", "0"])
        .args(["--rollouts", "1", "--seconds", "120", "--seed", "3"])
        .output()
        .expect("actor evaluate starts");
    assert!(out.status.success(), "actor evaluate failed: {}", String::from_utf8_lossy(&out.stderr));
    let evaluated = String::from_utf8_lossy(&out.stdout);
    let (watched, evaluated) = (comparable(watched), comparable(evaluated.lines().next().unwrap()));
    assert!(watched["throughput"].as_u64().unwrap() > 0, "traffic moved in 120 s: {watched}");
    assert_eq!(watched, evaluated, "the watched rollout differs from the evaluated one");

    let (width, height, top_share, colours) = picture(&shot);
    eprintln!("screenshot {width}x{height}: {colours} colours, the commonest covers {:.1} %", 100.0 * top_share);
    assert!(width >= 400 && height >= 300, "a screenshot of the view, not a thumbnail: {width}x{height}");
    assert!(colours >= 8 && top_share < 0.98, "the screenshot is not one colour: {colours} colours, {top_share}");
}

#[test]
fn closing_the_gui_ends_the_run_cleanly_with_no_sumo_left() {
    if !xvfb_available() {
        return unavailable("watch", "xvfb-run is not installed (Debian's package `xvfb`)");
    }
    let mut child = under_xvfb(&["watch", "--controller", "fixed-time", "--group", "0", "--seconds", "3600"])
        .args(["--delay", "20"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("xvfb-run starts");
    // Find sumo-gui under xvfb-run → actor, once it runs.
    let deadline = Instant::now() + Duration::from_secs(60);
    let gui = loop {
        if let Some((pid, _)) = descendants(child.id()).into_iter().find(|(_, comm)| comm.starts_with("sumo-gui")) {
            break pid;
        }
        assert!(Instant::now() < deadline, "no sumo-gui under actor watch within 60 s");
        std::thread::sleep(Duration::from_millis(100));
    };
    std::thread::sleep(Duration::from_secs(3));
    let actor = descendants(child.id()).into_iter().find(|(_, comm)| comm == "actor").map(|(p, _)| p);
    // The window going away: sumo-gui ends, as when its window is closed.
    unsafe { libc::kill(gui as i32, libc::SIGTERM) };
    let deadline = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        assert!(Instant::now() < deadline, "actor watch did not end within 30 s of sumo-gui closing");
        std::thread::sleep(Duration::from_millis(100));
    };
    let mut stderr = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(status.success(), "actor watch should end cleanly when the GUI closes: {status}; {stderr}");
    assert!(stderr.contains("sumo-gui was closed at t ="), "{stderr}");
    assert!(!Path::new(&format!("/proc/{gui}")).exists(), "sumo-gui {gui} is still there");
    if let Some(actor) = actor {
        assert!(!Path::new(&format!("/proc/{actor}")).exists(), "actor {actor} is still there");
    }
}

#[test]
fn without_a_display_watch_says_so() {
    let out = Command::new(binary("actor"))
        .current_dir(root())
        .env_remove("DISPLAY")
        .args(["watch", "--controller", "max-pressure", "--group", "0", "--seconds", "10"])
        .output()
        .expect("actor starts");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "watch without a display must fail");
    assert!(stderr.contains("no display") && stderr.contains("xvfb-run -a"), "{stderr}");
}

#[test]
fn network_watch_shows_a_resco_city_as_network_evaluate_measures_it() {
    if !xvfb_available() {
        return unavailable("watch", "xvfb-run is not installed (Debian's package `xvfb`)");
    }
    let dir = tempfile::tempdir().unwrap();
    let shot = dir.path().join("cologne3.png");
    let shot_arg = shot.display().to_string();
    let started = Instant::now();
    let out = under_xvfb(&["network", "watch", "--resco", "cologne3", "--controller", "max-pressure"])
        .args(["--seed", "4", "--delay", "0", "--screenshot", &shot_arg, "--screenshot-at", "1203"])
        .output()
        .expect("xvfb-run starts");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "actor network watch failed: {stderr}");
    eprintln!("actor network watch: cologne3's hour in sumo-gui in {:.1} s wall", started.elapsed().as_secs_f64());
    let watched = String::from_utf8_lossy(&out.stdout);
    let watched = watched.lines().last().expect("watch prints the record");

    let out = Command::new(binary("actor"))
        .current_dir(root())
        .args(["network", "evaluate", "--resco", "cologne3", "--controller", "max-pressure", "--seeds", "4"])
        .output()
        .expect("actor network evaluate starts");
    assert!(out.status.success(), "actor network evaluate failed: {}", String::from_utf8_lossy(&out.stderr));
    let evaluated = String::from_utf8_lossy(&out.stdout);
    let strip = |line: &str| {
        let record: plumbing::events::NetRolloutRecord = serde_json::from_str(line).expect("a rollout record");
        let mut v: serde_json::Value = serde_json::from_str(&serde_json::to_string(&record).unwrap()).unwrap();
        v.as_object_mut().unwrap().remove("wall_s");
        v
    };
    let (watched, evaluated) = (strip(watched), strip(evaluated.lines().next().unwrap()));
    assert!(watched["trips"].as_u64().unwrap() > 1000, "traffic moved: {watched}");
    assert_eq!(watched, evaluated, "the watched rollout differs from the evaluated one");

    let (width, height, top_share, colours) = picture(&shot);
    eprintln!("screenshot {width}x{height}: {colours} colours, the commonest covers {:.1} %", 100.0 * top_share);
    assert!(width >= 400 && height >= 300, "a screenshot of the view, not a thumbnail: {width}x{height}");
    assert!(colours >= 8 && top_share < 0.98, "the screenshot is not one colour: {colours} colours, {top_share}");
}
