//! Finding the SUMO installation: `sumo.home` from config, then `SUMO_HOME`, then a `sumo` on
//! `PATH`, then the project's own `.venv` (where `make` installs the pinned `eclipse-sumo`).
//!
//! The `sumo` on a virtual environment's `PATH` is a Python wrapper; we always run the real
//! binaries in `<home>/bin`, which saves a Python start-up per simulation.

use std::path::{Path, PathBuf};

/// Where SUMO's binaries are.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SumoInstall {
    /// SUMO's home: the folder holding `bin/`, `data/` and, for the wheel, `lib64/`.
    pub home: PathBuf,
}

#[derive(Debug, thiserror::Error)]
#[error(
    "SUMO not found: set sumo.home or SUMO_HOME, put `sumo` on PATH, or run `make` to install the \
     pinned eclipse-sumo into .venv (looked in: {searched})"
)]
pub struct NotFound {
    pub searched: String,
}

impl SumoInstall {
    pub fn sumo(&self) -> PathBuf {
        self.home.join("bin").join("sumo")
    }

    /// SUMO's GUI (in the pinned wheel beside `sumo`).
    pub fn sumo_gui(&self) -> PathBuf {
        self.home.join("bin").join("sumo-gui")
    }

    pub fn netconvert(&self) -> PathBuf {
        self.home.join("bin").join("netconvert")
    }

    /// The database of PROJ (the geo-projection library SUMO links), when the installation
    /// ships it (the wheel does, under `data/proj`): without `PROJ_LIB` naming it, SUMO prints
    /// "Cannot find proj.db" for every net with a projection, RESCO's cities among them.
    pub fn proj_data(&self) -> Option<PathBuf> {
        let dir = self.home.join("data").join("proj");
        dir.join("proj.db").is_file().then_some(dir)
    }

    /// Finds SUMO as described in the module documentation.
    pub fn locate(configured: Option<&Path>) -> Result<Self, NotFound> {
        let mut searched = Vec::new();
        let mut candidates: Vec<PathBuf> = Vec::new();
        candidates.extend(configured.map(Path::to_path_buf));
        candidates.extend(std::env::var_os("SUMO_HOME").map(PathBuf::from));
        if let Some(path) = std::env::var_os("PATH") {
            for dir in std::env::split_paths(&path) {
                let exe = dir.join("sumo");
                if exe.is_file() {
                    // A venv wrapper lives next to site-packages/sumo; a system install has ../share/sumo.
                    if let Some(home) = venv_home(dir.parent().unwrap_or(&dir)) {
                        candidates.push(home);
                    }
                    candidates.push(dir.parent().unwrap_or(&dir).join("share").join("sumo"));
                    candidates.push(dir.parent().unwrap_or(&dir).to_path_buf());
                }
            }
        }
        for start in [std::env::current_dir().ok(), std::env::current_exe().ok()].into_iter().flatten() {
            for dir in start.ancestors() {
                if let Some(home) = venv_home(&dir.join(".venv")) {
                    candidates.push(home);
                }
            }
        }
        for home in candidates {
            let install = SumoInstall { home: home.clone() };
            if install.sumo().is_file() && install.netconvert().is_file() {
                return Ok(install);
            }
            searched.push(home.display().to_string());
        }
        Err(NotFound { searched: searched.join(", ") })
    }
}

/// `<venv>/lib/python3.*/site-packages/sumo`, if the venv has eclipse-sumo installed.
fn venv_home(venv: &Path) -> Option<PathBuf> {
    let lib = std::fs::read_dir(venv.join("lib")).ok()?;
    lib.flatten().map(|e| e.path().join("site-packages").join("sumo")).find(|p| p.join("bin").join("sumo").is_file())
}
