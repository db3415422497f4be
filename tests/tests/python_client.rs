//! A client that did not build the project learns from the service what to send: a Python
//! script (`tests/python/describe_client.py`) generates its stubs from `proto/` with grpcio-tools,
//! lists the learner's services over reflection with grpcio-reflection (which asks v1alpha),
//! asks `Describe` for the layout of a phase-competition policy serving RESCO's cologne1, builds
//! an observation for the light from the feature names alone and gets a valid phase from `Act`.
//! The client tools come from `make deploy-tools` (deploy/ensure-pyclient.sh, pinned).

use std::process::Command;

use integration_tests::{Child, binary, root};

const TOKEN: &str = "test-token-python";

#[test]
fn a_python_client_generated_from_proto_learns_the_layout_from_describe_and_acts() {
    let python = root().join(".venv/bin/python");
    let has_tools = python.is_file()
        && Command::new(&python).args(["-c", "import grpc_tools, grpc_reflection"]).status().is_ok_and(|s| s.success());
    assert!(has_tools, "grpcio-tools and grpcio-reflection are missing from .venv: run `make deploy-tools` first");
    let dir = tempfile::tempdir().expect("a temporary directory");

    let describe = dir.path().join("cologne1.describe.json");
    let out = Command::new(binary("actor"))
        .current_dir(root())
        .args(["network", "describe", "--resco", "cologne1"])
        .output()
        .expect("actor network describe runs");
    assert!(out.status.success(), "describe: {}", String::from_utf8_lossy(&out.stderr));
    std::fs::write(&describe, &out.stdout).expect("written");
    let file: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");

    let mut command = Command::new(binary("learner"));
    command
        .current_dir(root())
        .args(["serve-train", "--listen", "127.0.0.1:0", "--config", "configs/network/learner.toml"])
        .arg("--checkpoint-dir")
        .arg(dir.path().join("checkpoints"))
        .arg("--describe")
        .arg(&describe)
        .env("LEARNER_TOKEN", TOKEN);
    let mut learner = Child::spawn(command);
    let addr = learner.wait_address("listening");

    let out = Command::new(&python)
        .arg(root().join("tests/python/describe_client.py"))
        .arg(&addr)
        .arg(root().join("proto/proto"))
        .arg(dir.path().join("stubs"))
        .env("LEARNER_TOKEN", TOKEN)
        .output()
        .expect("python runs");
    assert!(out.status.success(), "the Python client failed: {}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let v: serde_json::Value = serde_json::from_str(stdout.lines().last().expect("a line")).expect("JSON");

    // Reflection (v1alpha) lists the policy service beside health and reflection.
    let services: Vec<&str> = v["services"].as_array().expect("services").iter().filter_map(|s| s.as_str()).collect();
    assert!(services.contains(&"traffic.v1.LivePolicy"), "{services:?}");
    // Describe gives the layout of configs/network/learner.toml and a name for every feature.
    assert_eq!(v["architecture"], "phase-competition");
    assert_eq!((v["obs_dim"].as_u64(), v["action_count"].as_u64()), (Some(592), Some(8)));
    assert_eq!(v["feature_count"], v["obs_dim"]);
    // The light is the description file's, with its phases' served movements.
    let light = &file["lights"][0];
    assert_eq!(v["scenario"], "cologne1");
    assert_eq!(v["light"], light["id"]);
    assert_eq!(v["movements"].as_u64(), light["movements"].as_array().map(|m| m.len() as u64));
    let phases = v["phases"].as_array().expect("phases");
    assert_eq!(phases.len(), 4, "{v}");
    for (phase, in_file) in phases.iter().zip(light["phases"].as_array().expect("file phases")) {
        assert_eq!(phase["net_phase_index"], in_file["net_phase_index"], "{v}");
        assert_eq!(phase["serves"], in_file["serves"], "{v}");
        assert!(!phase["serves"].as_array().expect("serves").is_empty(), "a green phase serves a movement: {v}");
    }
    // Act answers with one of the light's four phases; the padded ones have probability 0.
    let probabilities: Vec<f64> =
        v["probabilities"].as_array().expect("probabilities").iter().filter_map(|p| p.as_f64()).collect();
    assert_eq!(probabilities.len(), 8);
    assert!(v["action"].as_u64().is_some_and(|a| a < 4), "{v}");
    assert!(probabilities[4..].iter().all(|&p| p == 0.0), "{probabilities:?}");
    assert!((probabilities.iter().sum::<f64>() - 1.0).abs() < 1e-5, "{probabilities:?}");
    drop(learner);
}
