//! `launcher pipeline --config FILE` where FILE has a `[network]` table: the paper's three
//! stages on a network from files (a RESCO scenario) instead of the grid, then the evaluation
//! under demand shift (issue 29, Deliver 3).
//!
//! The stages are the benchmark's ([`crate::benchmark`]), each through the real service:
//! `marl` (PPO from scratch on the scenario's own routes), the CB-WCE trained on the windows of
//! `marl` run frozen over the scenario's derived training groups, and DR-MARL (`marl` fine-tuned
//! under the frozen CB-WCE, evaluated as the blend with `marl` the config names). The evaluation
//! runs every controller on group 0, every training group and every evaluation group. This file
//! is the config: one table per stage, every field checked, the error naming it; the run is
//! `launcher benchmark --under-shift` with those values, resumable in the same way.
//!
//! ```toml
//! [network]
//! scenario = "cologne8"
//! [baseline]
//! episodes = 100
//! [estimator]
//! iterations = 32
//! [dr_marl]
//! episodes = 40
//! blend = "select"        # or a weight in [0, 1], 0.5 the grid's rule
//! [evaluation]
//! seeds = 10
//! ```

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use serde::{Deserialize, Serialize};

use super::PipelineError;
use crate::benchmark::{self, BenchmarkArgs, BenchmarkError, CLASSICAL, RESCO, robust, train};

/// A pipeline file for a network from files.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetworkPipeline {
    pub network: Network,
    #[serde(default)]
    pub run: Run,
    pub baseline: Baseline,
    pub estimator: Estimator,
    pub dr_marl: DrMarl,
    pub evaluation: Evaluation,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Network {
    /// A scenario of the RESCO suite (`actor network check --resco NAME` runs it).
    pub scenario: String,
    /// The demand groups' spec (`actor network derive --spec`): training and evaluation sets.
    #[serde(default = "default_groups_spec")]
    pub groups_spec: PathBuf,
}

fn default_groups_spec() -> PathBuf {
    "configs/network/groups.toml".into()
}

fn default_learner_config() -> PathBuf {
    "configs/network/learner.toml".into()
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Run {
    /// Actors (SUMO instances) of every training stage.
    #[serde(default = "default_actors")]
    pub actors: usize,
    /// The learner's seed and the first actor's.
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// The learner's base configuration (`[service]`, `[model]`, `[ppo]`).
    #[serde(default = "default_learner_config")]
    pub learner_config: PathBuf,
    /// κ_b of the training reward, the weight of the vehicles waiting to enter (`launcher
    /// benchmark --kappa-backlog`); 0, the paper's reward, by default. Not written when 0, so
    /// that a folder's `pipeline.toml` from before the option still matches its configuration.
    #[serde(default, skip_serializing_if = "is_paper_reward")]
    pub kappa_backlog: f64,
    /// Seconds the red may be held past the yellow while the junction still holds a vehicle of
    /// a link losing its green (`launcher benchmark --clearance-extension`); 0, RESCO's fixed
    /// clearance, by default and then not written.
    #[serde(default, skip_serializing_if = "is_fixed_clearance")]
    pub clearance_extension_s: u32,
}

fn is_fixed_clearance(seconds: &u32) -> bool {
    *seconds == 0
}

fn is_paper_reward(kappa_backlog: &f64) -> bool {
    *kappa_backlog == 0.0
}

fn default_actors() -> usize {
    2
}

fn default_seed() -> u64 {
    1
}

impl Default for Run {
    fn default() -> Self {
        Run {
            actors: default_actors(),
            seed: default_seed(),
            learner_config: default_learner_config(),
            kappa_backlog: 0.0,
            clearance_extension_s: 0,
        }
    }
}

/// Stage 1: `marl`, PPO from scratch on the scenario's own routes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Baseline {
    /// Training episodes (whole windows of the scenario); RESCO's IDQN budget is 100.
    pub episodes: u64,
}

/// Stage 2: the CB-WCE.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Estimator {
    /// Iterations (each the windows of 4 episodes).
    pub iterations: u64,
}

/// Stage 3: DR-MARL.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DrMarl {
    /// Fine-tuning episodes after the baseline's.
    pub episodes: u64,
    /// The constant learning rate of the fine-tuning (default: the learner config's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learning_rate: Option<f64>,
    /// The KL anchor to the baseline's policy (`ppo.anchor_coef`; default 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub anchor: Option<f64>,
    /// The evaluated policy: `baseline + blend (fine-tuned − baseline)`. A weight in [0, 1]
    /// (0.5, the grid's rule, is the only one the benchmark fixes) or `"select"`: chosen on the
    /// training groups with `select_seeds` seeds ([`crate::benchmark::select`]).
    #[serde(default = "default_blend")]
    pub blend: Blend,
    #[serde(default = "default_select_seeds")]
    pub select_seeds: u64,
}

fn default_blend() -> Blend {
    Blend::Weight(robust::BLEND)
}

fn default_select_seeds() -> u64 {
    3
}

/// How the evaluated DR-MARL is made from the fine-tuned weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Blend {
    Weight(f64),
    Rule(String),
}

/// The evaluation under shift.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Evaluation {
    /// SUMO seeds 1..=N per controller and group (paired across controllers).
    pub seeds: u64,
    /// Rollouts at once.
    #[serde(default = "default_jobs")]
    pub jobs: usize,
    /// The classical controllers judged beside `marl` and `dr-marl`.
    #[serde(default = "default_classical")]
    pub classical: Vec<String>,
}

fn default_jobs() -> usize {
    1
}

fn default_classical() -> Vec<String> {
    CLASSICAL.iter().map(|c| c.to_string()).collect()
}

/// Whether the TOML text is a network pipeline (has a top-level `[network]` table).
pub fn is_network(text: &str) -> bool {
    toml::from_str::<toml::Table>(text).is_ok_and(|t| t.contains_key("network"))
}

impl NetworkPipeline {
    /// Reads and checks a file; an error names the file and the field (or its line).
    pub fn load(path: &Path) -> Result<Self, PipelineError> {
        let text = std::fs::read_to_string(path).map_err(|e| PipelineError::io(path, e))?;
        Self::parse(&text).map_err(|message| PipelineError::Config { path: path.to_path_buf(), message })
    }

    pub fn parse(text: &str) -> Result<Self, String> {
        let config: NetworkPipeline = toml::from_str(text).map_err(|e| {
            let line = e.span().map(|s| text[..s.start].lines().count().max(1));
            match line {
                Some(line) => format!("line {line}: {}", e.message()),
                None => e.message().to_owned(),
            }
        })?;
        config.validate()?;
        Ok(config)
    }

    /// Checks every value; the error names the field.
    pub fn validate(&self) -> Result<(), String> {
        if !RESCO.contains(&self.network.scenario.as_str()) {
            return Err(format!(
                "network.scenario: `{}` is not a RESCO scenario (known: {})",
                self.network.scenario,
                RESCO.join(", ")
            ));
        }
        for (field, value) in [
            ("run.actors", self.run.actors as u64),
            ("baseline.episodes", self.baseline.episodes),
            ("estimator.iterations", self.estimator.iterations),
            ("dr_marl.episodes", self.dr_marl.episodes),
            ("dr_marl.select_seeds", self.dr_marl.select_seeds),
            ("evaluation.seeds", self.evaluation.seeds),
            ("evaluation.jobs", self.evaluation.jobs as u64),
        ] {
            if value == 0 {
                return Err(format!("{field} must be at least 1"));
            }
        }
        match &self.dr_marl.blend {
            Blend::Weight(w) if !(0.0..=1.0).contains(w) => {
                return Err(format!("dr_marl.blend: {w} is not a weight in [0, 1] nor \"select\""));
            }
            Blend::Weight(w) if *w != robust::BLEND => {
                return Err(format!(
                    "dr_marl.blend: {w}: the benchmark evaluates the grid's rule {} or \"select\"",
                    robust::BLEND
                ));
            }
            Blend::Rule(r) if r != "select" => {
                return Err(format!("dr_marl.blend: `{r}` is neither a weight nor \"select\""));
            }
            _ => {}
        }
        if !(self.run.kappa_backlog >= 0.0 && self.run.kappa_backlog.is_finite()) {
            return Err(format!("run.kappa_backlog: {} is not a finite weight of at least 0", self.run.kappa_backlog));
        }
        if let Some(lr) = self.dr_marl.learning_rate
            && !(lr > 0.0 && lr.is_finite())
        {
            return Err(format!("dr_marl.learning_rate: {lr} is not a positive rate"));
        }
        if let Some(a) = self.dr_marl.anchor
            && !(a >= 0.0 && a.is_finite())
        {
            return Err(format!("dr_marl.anchor: {a} is not a non-negative weight"));
        }
        if let Some(bad) = self.evaluation.classical.iter().find(|c| !CLASSICAL.contains(&c.as_str())) {
            return Err(format!("evaluation.classical: `{bad}` is not one of {}", CLASSICAL.join(", ")));
        }
        Ok(())
    }

    /// The benchmark run these values make.
    pub fn benchmark_args(&self, out: &Path, bin_dir: Option<PathBuf>) -> BenchmarkArgs {
        let mut controllers = self.evaluation.classical.clone();
        controllers.extend(["marl".to_owned(), robust::DR_MARL.to_owned()]);
        BenchmarkArgs {
            suite: "resco".into(),
            scenarios: vec![self.network.scenario.clone()],
            controllers,
            budget: if self.baseline.episodes == train::Budget::Quick.episodes() {
                train::Budget::Quick
            } else {
                train::Budget::Full
            },
            episodes: Some(self.baseline.episodes),
            actors: self.run.actors,
            kappa_backlog: self.run.kappa_backlog,
            clearance_extension: self.run.clearance_extension_s,
            groups_spec: self.network.groups_spec.clone(),
            estimator_iterations: Some(self.estimator.iterations),
            fine_tune_episodes: Some(self.dr_marl.episodes),
            fine_tune_learning_rate: self.dr_marl.learning_rate,
            fine_tune_anchor: self.dr_marl.anchor,
            select_blend: matches!(self.dr_marl.blend, Blend::Rule(_)).then_some(self.dr_marl.select_seeds),
            under_shift: true,
            learner_config: self.run.learner_config.clone(),
            transfer_to: benchmark::DEFAULT_TRANSFER_TO.into(),
            train_seed: self.run.seed,
            seeds: self.evaluation.seeds,
            out: out.to_path_buf(),
            jobs: self.evaluation.jobs,
            bin_dir,
        }
    }
}

/// Runs the network pipeline of `config` into `out`; returns the report's path. A second run
/// into the same folder with other values is refused (`OUT/pipeline.toml` keeps the first's).
pub fn run(
    config: &NetworkPipeline,
    path: &Path,
    out: &Path,
    bin_dir: Option<PathBuf>,
    stop: &AtomicBool,
) -> Result<PathBuf, PipelineError> {
    std::fs::create_dir_all(out).map_err(|e| PipelineError::io(out, e))?;
    let resolved = out.join("pipeline.toml");
    let text = toml::to_string_pretty(config).map_err(|e| PipelineError::Report(e.to_string()))?;
    match std::fs::read_to_string(&resolved) {
        Ok(before) if before != text => {
            let message = format!(
                "{} was made with another configuration ({}); use another --out",
                out.display(),
                resolved.display()
            );
            return Err(PipelineError::Config { path: path.to_path_buf(), message });
        }
        Ok(_) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            std::fs::write(&resolved, &text).map_err(|e| PipelineError::io(&resolved, e))?;
        }
        Err(e) => return Err(PipelineError::io(&resolved, e)),
    }
    eprintln!(
        "[pipeline] {}: marl ({} episodes), the CB-WCE ({} iterations), dr-marl ({} episodes), then the evaluation under shift",
        config.network.scenario, config.baseline.episodes, config.estimator.iterations, config.dr_marl.episodes
    );
    benchmark::run(config.benchmark_args(out, bin_dir), stop).map_err(|e| match e {
        BenchmarkError::Stopped => PipelineError::Stopped,
        e => PipelineError::Benchmark(e.to_string()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = "[network]\nscenario = \"cologne1\"\n[baseline]\nepisodes = 4\n[estimator]\niterations = 2\n\
                           [dr_marl]\nepisodes = 2\n[evaluation]\nseeds = 2\n";

    #[test]
    fn a_network_file_becomes_the_benchmark_under_shift_on_its_scenario() {
        assert!(is_network(MINIMAL));
        assert!(!is_network("[run]\nactors = 2\n"));
        let c = NetworkPipeline::parse(MINIMAL).expect("valid");
        let args = c.benchmark_args(Path::new("out"), None);
        assert_eq!(args.scenarios, ["cologne1"]);
        assert_eq!(args.controllers, ["fixed-time", "max-pressure", "greedy", "marl", "dr-marl"]);
        assert_eq!((args.episodes, args.estimator_iterations, args.fine_tune_episodes), (Some(4), Some(2), Some(2)));
        assert!(args.under_shift);
        assert_eq!(args.select_blend, None);
        let select = MINIMAL.replace("episodes = 2\n", "episodes = 2\nblend = \"select\"\nselect_seeds = 4\n");
        assert_eq!(
            NetworkPipeline::parse(&select).expect("valid").benchmark_args(Path::new("o"), None).select_blend,
            Some(4)
        );
    }

    #[test]
    fn a_bad_value_names_its_field_and_an_unknown_key_its_line() {
        let bad = |from: &str, to: &str| NetworkPipeline::parse(&MINIMAL.replace(from, to)).expect_err("invalid");
        assert!(bad("cologne1", "athens").starts_with("network.scenario: `athens`"));
        assert_eq!(bad("seeds = 2", "seeds = 0"), "evaluation.seeds must be at least 1");
        assert!(
            bad("[dr_marl]\nepisodes = 2", "[dr_marl]\nepisodes = 2\nblend = 1.5").starts_with("dr_marl.blend: 1.5")
        );
        assert!(
            bad("[dr_marl]\nepisodes = 2", "[dr_marl]\nepisodes = 2\nblend = \"best\"")
                .starts_with("dr_marl.blend: `best`")
        );
        assert!(bad("[baseline]", "[run]\nkappa_backlog = -1.0\n[baseline]").starts_with("run.kappa_backlog: -1"));
        let backlog = MINIMAL.replace("[baseline]", "[run]\nkappa_backlog = 1.5\n[baseline]");
        let args = NetworkPipeline::parse(&backlog).expect("valid").benchmark_args(Path::new("o"), None);
        assert_eq!((args.kappa_backlog, args.actors), (1.5, 2), "the reward option reaches the benchmark");
        let held = MINIMAL.replace("[baseline]", "[run]\nclearance_extension_s = 10\n[baseline]");
        let held_args = NetworkPipeline::parse(&held).unwrap().benchmark_args(Path::new("out"), None);
        assert_eq!(held_args.clearance_extension, 10, "the clearance option reaches the benchmark");
        assert!(
            !toml::to_string_pretty(&NetworkPipeline::parse(MINIMAL).unwrap()).unwrap().contains("clearance_extension"),
            "0 is not written"
        );
        // The paper's reward leaves the resolved file as it was before the option existed.
        let resolved = toml::to_string_pretty(&NetworkPipeline::parse(MINIMAL).expect("valid")).unwrap();
        assert!(!resolved.contains("kappa_backlog"), "{resolved}");
        assert!(
            toml::to_string_pretty(&NetworkPipeline::parse(&backlog).unwrap()).unwrap().contains("kappa_backlog = 1.5")
        );
        let unknown = bad("iterations = 2", "iterations = 2\nrounds = 3");
        assert!(unknown.starts_with("line 6: unknown field `rounds`"), "{unknown}");
        assert!(
            bad("[evaluation]\nseeds = 2", "[evaluation]\nseeds = 2\nclassical = [\"webster\"]").contains("webster")
        );
    }
}
