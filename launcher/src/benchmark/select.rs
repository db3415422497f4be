//! `launcher benchmark --select-blend N`: DR-MARL's blend weight chosen on the training groups
//! (issue 29), by a rule fixed before any evaluation group is run.
//!
//! The grid's rule evaluates the fine-tuned weights blended halfway back to `marl`'s
//! ([`super::robust::BLEND`]). On RESCO's cities that one weight helps some scenarios and damages
//! others (`docs/resco-shift`). Here each candidate weight α of [`ALPHAS`] (0 is `marl` itself,
//! 1 the fine-tuned weights) is written as `baseline + α (tuned − baseline)` into
//! `DIR/train/<scenario>.dr-marl/candidates/<α>/` and run on every **training** group (group 0
//! among them) with the selection seeds `1001..=1000+N`, apart from the evaluation's `1..=N`.
//! The chosen α is the one with the lowest J_worst of RESCO's delay over the training groups,
//! the objective the CB-WCE's mixtures stand for; a tie goes to the smaller α (nearer `marl`).
//! The evaluation groups are never run here. The choice is `selection.json`, its rollouts
//! `selection/<α>@<group>.jsonl` (resumable per rollout), and the evaluated policy `selected/`.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use plumbing::events::NetRolloutRecord;
use serde::{Deserialize, Serialize};

use super::robust::DR_MARL;
use super::shift::{self, Group};
use super::train::Training;
use super::{BenchmarkError, Job};

/// The candidate blend weights, in the order ties are broken.
pub const ALPHAS: [f64; 5] = [0.0, 0.25, 0.5, 0.75, 1.0];
/// Selection seeds are `SEED_BASE + 1 ..= SEED_BASE + N`, never an evaluation seed.
pub const SEED_BASE: u64 = 1000;

/// One candidate's result on the training groups.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    pub alpha: f64,
    /// Mean delay over the training groups' group means, s.
    pub j_avg_s: f64,
    /// The worst training group's mean delay, s, and which group.
    pub j_worst_s: f64,
    pub worst_group: String,
}

/// `selection.json`: the candidates and the chosen weight.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Selection {
    pub scenario: String,
    pub seeds: Vec<u64>,
    pub groups: Vec<String>,
    pub candidates: Vec<Candidate>,
    pub alpha: f64,
}

fn fail(scenario: &str, message: String) -> BenchmarkError {
    BenchmarkError::Training { scenario: scenario.to_owned(), controller: DR_MARL.to_owned(), message }
}

/// A candidate's folder name: `0.25`, `1`.
fn label(alpha: f64) -> String {
    format!("{alpha}")
}

/// A candidate's rollouts on one training group.
fn runs_file(runs: &std::path::Path, alpha: f64, group: &Group) -> PathBuf {
    runs.join(format!("{}@{}.jsonl", label(alpha), group.name))
}

/// The lowest J_worst, the first of equals (candidates come in [`ALPHAS`]' order).
pub fn choose(candidates: &[Candidate]) -> Option<&Candidate> {
    candidates.iter().fold(None, |best: Option<&Candidate>, c| match best {
        Some(b) if b.j_worst_s <= c.j_worst_s => Some(b),
        _ => Some(c),
    })
}

/// Each candidate's J_avg and J_worst over `groups` from its records (`records[k]`: candidate
/// `alphas[k]`'s); a candidate without a record on some group is left out.
pub fn candidates(alphas: &[f64], records: &[Vec<NetRolloutRecord>], groups: &[Group]) -> Vec<Candidate> {
    let mut out = Vec::new();
    for (alpha, rs) in alphas.iter().zip(records) {
        let mut by_group: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
        for r in rs {
            by_group.entry(r.group.as_deref().unwrap_or_default()).or_default().push(r.delay_s);
        }
        let means: Option<Vec<f64>> = groups
            .iter()
            .map(|g| {
                by_group.get(g.name.as_str()).filter(|d| !d.is_empty()).map(|d| d.iter().sum::<f64>() / d.len() as f64)
            })
            .collect();
        let Some(means) = means else { continue };
        let Some(a) = crate::evaluation::aggregate_by(&means, false, shift::CVAR_ALPHA) else { continue };
        out.push(Candidate {
            alpha: *alpha,
            j_avg_s: a.j_avg,
            j_worst_s: a.j_worst,
            worst_group: groups[a.worst].name.clone(),
        });
    }
    out
}

impl Training {
    /// The selection of `scenario`'s DR-MARL blend (`selection.json`), if it finished.
    pub fn selection(&self, scenario: &str) -> Result<Option<Selection>, BenchmarkError> {
        super::train::read_done(&self.dir(scenario, DR_MARL).join("selection.json"))
    }

    /// Runs what the selection of `scenario`'s blend still needs, chooses, and writes the
    /// evaluated policy `selected/`. `seeds`: selection rollouts per training group and candidate.
    pub fn select_blend(
        &self,
        scenario: &str,
        seeds: u64,
        jobs: usize,
        stop: &AtomicBool,
    ) -> Result<Selection, BenchmarkError> {
        let dir = self.dir(scenario, DR_MARL);
        let wanted: Vec<u64> = (SEED_BASE + 1..=SEED_BASE + seeds).collect();
        if let Some(done) = self.selection(scenario)? {
            if done.seeds != wanted {
                return Err(fail(
                    scenario,
                    format!(
                        "{} chose its blend with seeds {:?}, not {wanted:?}; use another --out",
                        dir.join("selection.json").display(),
                        done.seeds
                    ),
                ));
            }
            self.write_selected(scenario, done.alpha)?;
            return Ok(done);
        }
        let tuned_root = dir.join("checkpoints");
        let tuned = policy::checkpoint::resolve(&tuned_root).map_err(|e| fail(scenario, format!("{e}")))?;
        let marl = self.dir(scenario, "marl").join("checkpoints");
        let groups: Vec<Group> =
            shift::groups(self, scenario)?.into_iter().filter(|g| g.set == shift::TRAINING).collect();
        let runs = dir.join("selection");
        std::fs::create_dir_all(&runs).map_err(|e| BenchmarkError::Io { path: runs.clone(), source: e })?;
        let mut todo = Vec::new();
        for alpha in ALPHAS {
            let policy =
                crate::pipeline::blend_policies(&marl, &tuned, alpha, &dir.join("candidates").join(label(alpha)))
                    .map_err(|e| fail(scenario, format!("blend {alpha}: {e}")))?;
            for group in &groups {
                let file = runs_file(&runs, alpha, group);
                let done: Vec<u64> = super::read_records(&file)?.iter().map(|r| r.seed).collect();
                let missing: Vec<u64> = wanted.iter().copied().filter(|s| !done.contains(s)).collect();
                if !missing.is_empty() {
                    todo.push(Job {
                        scenario: scenario.to_owned(),
                        controller: format!("{DR_MARL}@{}", label(alpha)),
                        group: group.clone(),
                        seeds: missing,
                        file,
                        policy: Some(policy.clone()),
                        clearance_extension: self.clearance_extension,
                    });
                }
            }
        }
        eprintln!(
            "[benchmark] {scenario} dr-marl: {} selection rollouts ({} blends × {} training groups × {seeds} seeds left)",
            todo.iter().map(|j| j.seeds.len()).sum::<usize>(),
            ALPHAS.len(),
            groups.len()
        );
        super::run_jobs(&self.bin_dir, todo, &runs.join("logs"), jobs, stop)?;
        let mut records = Vec::new();
        for alpha in ALPHAS {
            let mut rs = Vec::new();
            for group in &groups {
                let file = runs_file(&runs, alpha, group);
                for mut r in super::read_records(&file)? {
                    if wanted.contains(&r.seed) {
                        r.group = Some(group.name.clone());
                        rs.push(r);
                    }
                }
            }
            records.push(rs);
        }
        let candidates = candidates(&ALPHAS, &records, &groups);
        let alpha = choose(&candidates)
            .ok_or_else(|| fail(scenario, "no candidate blend has a rollout on every training group".into()))?
            .alpha;
        let selection = Selection {
            scenario: scenario.to_owned(),
            seeds: wanted,
            groups: groups.iter().map(|g| g.name.clone()).collect(),
            candidates,
            alpha,
        };
        self.write_selected(scenario, alpha)?;
        let path = dir.join("selection.json");
        let text = serde_json::to_string_pretty(&selection).map_err(|e| BenchmarkError::Published(e.to_string()))?;
        std::fs::write(&path, text).map_err(|e| BenchmarkError::Io { path, source: e })?;
        eprintln!("[benchmark] {scenario} dr-marl: blend {alpha} chosen on the training groups");
        Ok(selection)
    }

    /// `selected/`: the chosen candidate's weights (written once).
    fn write_selected(&self, scenario: &str, alpha: f64) -> Result<PathBuf, BenchmarkError> {
        let dir = self.dir(scenario, DR_MARL);
        let tuned =
            policy::checkpoint::resolve(&dir.join("checkpoints")).map_err(|e| fail(scenario, format!("{e}")))?;
        crate::pipeline::blend_policies(
            &self.dir(scenario, "marl").join("checkpoints"),
            &tuned,
            alpha,
            &dir.join(SELECTED),
        )
        .map_err(|e| fail(scenario, format!("blend {alpha}: {e}")))
    }
}

/// The folder of the evaluated DR-MARL when its blend is selected.
pub const SELECTED: &str = "selected";

/// The report's section: per scenario the candidates' J_avg and J_worst over the training
/// groups on the selection seeds, and the chosen weight.
pub fn markdown(training: &Training, scenarios: &[String]) -> Result<String, BenchmarkError> {
    let mut rows = String::new();
    let mut seeds: Option<Vec<u64>> = None;
    for scenario in scenarios {
        let Some(s) = training.selection(scenario)? else { continue };
        let cells: Vec<String> = ALPHAS
            .iter()
            .map(|a| match s.candidates.iter().find(|c| c.alpha == *a) {
                Some(c) if c.alpha == s.alpha => format!("**{:.1} / {:.1}**", c.j_avg_s, c.j_worst_s),
                Some(c) => format!("{:.1} / {:.1}", c.j_avg_s, c.j_worst_s),
                None => "–".to_owned(),
            })
            .collect();
        let worst = s.candidates.iter().find(|c| c.alpha == s.alpha).map_or("", |c| c.worst_group.as_str());
        rows += &format!("| {scenario} | {} | {} | {worst} |\n", cells.join(" | "), s.alpha);
        seeds.get_or_insert(s.seeds);
    }
    let Some(seeds) = seeds else { return Ok(String::new()) };
    let header: Vec<String> = ALPHAS.iter().map(|a| format!("α = {a}")).collect();
    Ok(format!(
        "## DR-MARL's blend, chosen on the training groups\n\n\
         Each candidate `marl + α (fine-tuned − marl)` ran on every training group (group 0 among them) with the \
         selection seeds {seeds:?}, never an evaluation seed, and on no evaluation group. The chosen α has the \
         lowest J_worst over the training groups (a tie: the smaller α). Cells: J_avg / J_worst of delay, s; the \
         chosen one in bold.\n\n\
         | scenario | {} | chosen α | its worst training group |\n|---|{}---:|---|\n{rows}\n",
        header.join(" | "),
        "---:|".repeat(ALPHAS.len()),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn group(name: &str) -> Group {
        Group { name: name.into(), set: shift::TRAINING.into(), routes: None }
    }

    fn record(group: &str, seed: u64, delay: f64) -> NetRolloutRecord {
        let mut r = super::super::tests::record("cologne1", "dr-marl", seed, delay);
        r.group = Some(group.into());
        r
    }

    #[test]
    fn the_candidate_with_the_lowest_worst_training_group_is_chosen_and_a_tie_goes_to_the_smaller_weight() {
        let groups = [group("g0"), group("g1")];
        let records = vec![
            // α = 0: g1 is its worst, 30.
            vec![
                record("g0", 1001, 10.0),
                record("g0", 1002, 12.0),
                record("g1", 1001, 30.0),
                record("g1", 1002, 30.0),
            ],
            // α = 0.5: worst 20 (g0).
            vec![record("g0", 1001, 20.0), record("g1", 1001, 18.0)],
            // α = 1: worst 20 too, a tie with 0.5.
            vec![record("g0", 1001, 19.0), record("g1", 1001, 20.0)],
            // α = 0.75: no record on g1, left out.
            vec![record("g0", 1001, 1.0)],
        ];
        let c = candidates(&[0.0, 0.5, 1.0, 0.75], &records, &groups);
        assert_eq!(c.len(), 3);
        assert_eq!((c[0].j_avg_s, c[0].j_worst_s, c[0].worst_group.as_str()), (20.5, 30.0, "g1"));
        assert_eq!(choose(&c).map(|c| c.alpha), Some(0.5));
        assert_eq!(choose(&[]), None);
    }
}
