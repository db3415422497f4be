//! `launcher`: parse arguments, install the SIGINT/SIGTERM stop flag, and call the library.
//! Without a subcommand it starts a cluster on this host ([`launcher::launch`]); `pipeline`,
//! `report` and `ablate` run the paper's pipeline, rebuild its report, or run the ablation.

use std::io::Write;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use plumbing::events::{Event, PathEvent};
use tracing_subscriber::EnvFilter;

/// Starts the system's processes on this host: a training cluster, or the paper's pipeline.
#[derive(Debug, Parser)]
#[command(name = "launcher", version, about, args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    launch: launcher::launch::LaunchArgs,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The paper's three stages (baseline, CB-WCE, DR-MARL), the evaluation and the report,
    /// resumable stage by stage from the output folder.
    Pipeline(launcher::pipeline::PipelineArgs),
    /// A benchmark suite (RESCO's eight scenarios): the classical controllers over ≥ 10 SUMO
    /// seeds each by RESCO's delay, into DIR/results.csv and DIR/report.md beside RESCO's
    /// published figures; resumable.
    Benchmark(Box<launcher::benchmark::BenchmarkArgs>),
    /// Rebuild the report of a pipeline run from its output folder.
    Report(launcher::pipeline::ReportArgs),
    /// The traffic ablation: one row per change against a base pipeline configuration, each
    /// trained and evaluated on a shortened budget; writes a table and a figure.
    Ablate(launcher::pipeline::ablate::AblateArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")))
        .with_writer(std::io::stderr)
        .init();
    match run(cli) {
        Ok(code) => code,
        Err(error) => {
            eprintln!("launcher: {error:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    let stop = plumbing::process::stop_on_signals().context("installing the SIGINT/SIGTERM handler")?;
    // Not locked for the whole run: the launcher's output threads print children's lines on it.
    let mut out = std::io::stdout();
    match cli.command {
        None => return launcher::launch::run(cli.launch, &stop),
        Some(Command::Pipeline(args)) => {
            let partial = args.until.is_some();
            let path = launcher::pipeline::run(args, &stop)?;
            if partial {
                eprintln!("[pipeline] stopped after the stage in {}", path.display());
            } else {
                writeln!(out, "{}", Event::Report(PathEvent { path }).to_line())?;
            }
        }
        Some(Command::Ablate(args)) => {
            let table = launcher::pipeline::ablate::run(args, &stop)?;
            writeln!(out, "{}", Event::Ablation(PathEvent { path: table }).to_line())?;
        }
        Some(Command::Benchmark(args)) => {
            let report = launcher::benchmark::run(*args, &stop)?;
            writeln!(out, "{}", Event::Report(PathEvent { path: report }).to_line())?;
        }
        Some(Command::Report(args)) => {
            let report = launcher::pipeline::rebuild_report(args)?;
            writeln!(out, "{}", Event::Report(PathEvent { path: report }).to_line())?;
        }
    }
    Ok(ExitCode::SUCCESS)
}
