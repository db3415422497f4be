//! The deployment files are valid for their tools, and the checks would catch a wrong field:
//! - `deploy/k8s/*.yaml` against the Kubernetes JSON schemas (strict: unknown fields are errors),
//!   with kubernetes-validate from `.venv` (`make deploy-tools`, run by `make test`, installs the
//!   pinned version from deploy/requirements-validate.txt);
//! - `deploy/compose.yaml` with the compose tool (`config`) and Docker Swarm's loader
//!   (`docker stack config`), when they are installed.
//!
//! Each check also runs on a copy with one mistake, which must fail naming the field.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use integration_tests::root;

/// The Kubernetes version the manifests target (grpc probes are GA since 1.27).
const KUBERNETES: &str = "1.32.0";

fn validator() -> PathBuf {
    let path = root().join(".venv/bin/kubernetes-validate");
    assert!(
        path.is_file(),
        "{} is missing: run `make deploy-tools` (deploy/ensure-validator.sh .venv) first",
        path.display()
    );
    path
}

fn validate(files: &[PathBuf]) -> Output {
    Command::new(validator())
        .args(["--strict", "-k", KUBERNETES])
        .args(files)
        .output()
        .expect("kubernetes-validate runs")
}

fn both(output: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&output.stdout), String::from_utf8_lossy(&output.stderr))
}

fn manifests() -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(root().join("deploy/k8s"))
        .expect("deploy/k8s exists")
        .map(|e| e.expect("a directory entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "yaml"))
        .collect();
    files.sort();
    files
}

/// A copy of `file` with `from` replaced by `to` (which must occur), in a temp folder.
fn broken(file: &Path, from: &str, to: &str, tag: &str) -> PathBuf {
    let text = std::fs::read_to_string(file).expect("the file reads");
    assert!(text.contains(from), "{} has no `{from}` to break", file.display());
    let dir = std::env::temp_dir().join(format!("manifests-{}-{tag}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let path = dir.join(file.file_name().expect("a file name"));
    std::fs::write(&path, text.replacen(from, to, 1)).expect("the copy writes");
    path
}

#[test]
fn kubernetes_manifests_match_the_schemas_and_hold_every_part() {
    let files = manifests();
    let output = validate(&files);
    let report = both(&output);
    assert!(output.status.success(), "the manifests do not validate:\n{report}");
    for resource in [
        "namespace/traffic",
        "secret/learner-token",
        "service/learner",
        "statefulset/learner",
        "service/scheduler",
        "deployment/scheduler",
        "deployment/actor",
    ] {
        assert!(
            report.contains(&format!("passed for resource {resource} against version 1.32")),
            "{resource} is missing or was not validated:\n{report}"
        );
    }
    let learner = std::fs::read_to_string(root().join("deploy/k8s/learner.yaml")).expect("learner.yaml");
    assert!(learner.contains("volumeClaimTemplates:"), "the learner keeps its checkpoints on a PersistentVolumeClaim");
    assert!(learner.contains("clusterIP: None") && learner.contains("serviceName: learner"));
    // Every pod reads the token from the Secret, mounted where --token-file points.
    for name in ["learner.yaml", "scheduler.yaml", "actors.yaml"] {
        let text = std::fs::read_to_string(root().join("deploy/k8s").join(name)).expect("a manifest");
        assert!(text.contains("secretName: learner-token"), "{name} mounts the token Secret");
        assert!(text.contains("--token-file=/run/secrets/traffic/token"), "{name} reads the token file");
        assert!(text.contains("mountPath: /run/secrets/traffic"), "{name} mounts it at /run/secrets/traffic");
    }
    println!("manifests: {}", report.lines().count());
}

#[test]
fn a_wrong_field_or_type_in_a_manifest_is_refused_naming_it() {
    let k8s = root().join("deploy/k8s");
    let cases = [
        (k8s.join("actors.yaml"), "  replicas: 3", "  replica: 3", "'replica' was unexpected"),
        (
            k8s.join("scheduler.yaml"),
            "containerPort: 50061",
            "containerPort: \"grpc-port\"",
            "is not of type 'integer'",
        ),
        (
            k8s.join("learner.yaml"),
            "imagePullPolicy: IfNotPresent",
            "imagePullpolicy: IfNotPresent",
            "'imagePullpolicy' was unexpected",
        ),
        (
            k8s.join("learner.yaml"),
            "          grpc:\n              port: 50051\n              service",
            "          grpc:\n              port: \"50051\"\n              service",
            "is not of type 'integer'",
        ),
    ];
    for (i, (file, from, to, expected)) in cases.iter().enumerate() {
        let bad = broken(file, from, to, &format!("k8s{i}"));
        let output = validate(std::slice::from_ref(&bad));
        let report = both(&output);
        assert!(!output.status.success(), "`{to}` in {} passed:\n{report}", file.display());
        assert!(report.contains(expected), "`{to}`: the error should say {expected:?}:\n{report}");
        let _ = std::fs::remove_dir_all(bad.parent().expect("a folder"));
    }
}

/// The compose tool's command, if one is installed.
fn compose_tool() -> Option<Vec<&'static str>> {
    let answers =
        |args: &[&str]| Command::new(args[0]).args(&args[1..]).output().map(|o| o.status.success()).unwrap_or(false);
    if answers(&["docker", "compose", "version"]) {
        Some(vec!["docker", "compose"])
    } else if answers(&["docker-compose", "version"]) {
        Some(vec!["docker-compose"])
    } else {
        None
    }
}

fn compose_config(tool: &[&str], file: &Path, token: Option<&str>) -> Output {
    let mut command = Command::new(tool[0]);
    command.args(&tool[1..]).arg("-f").arg(file).args(["config", "-q"]).env_remove("LEARNER_TOKEN");
    if let Some(token) = token {
        command.env("LEARNER_TOKEN", token);
    }
    command.output().expect("the compose tool runs")
}

fn stack_config(file: &Path) -> Output {
    Command::new("docker")
        .args(["stack", "config", "-c"])
        .arg(file)
        .env("LEARNER_TOKEN", "t")
        .output()
        .expect("docker runs")
}

#[test]
fn the_compose_file_loads_for_compose_and_swarm_and_a_wrong_key_is_refused() {
    let file = root().join("deploy/compose.yaml");
    let Some(tool) = compose_tool() else {
        integration_tests::unavailable("manifests", "neither `docker compose` nor `docker-compose` is installed");
        return;
    };
    let ok = compose_config(&tool, &file, Some("t"));
    assert!(ok.status.success(), "compose config:\n{}", both(&ok));
    let no_token = compose_config(&tool, &file, None);
    assert!(!no_token.status.success(), "compose config passes without LEARNER_TOKEN");
    assert!(both(&no_token).contains("set LEARNER_TOKEN"), "{}", both(&no_token));
    let bad = broken(&file, "stop_grace_period: 60s", "stop_grace_perod: 60s", "compose");
    let refused = compose_config(&tool, &bad, Some("t"));
    assert!(!refused.status.success(), "a misspelt key passed compose config");
    assert!(both(&refused).contains("stop_grace_perod"), "{}", both(&refused));

    // Swarm reads the same file (its loader is in the docker CLI; no swarm needs to be active).
    let stack = stack_config(&file);
    if both(&stack).contains("unknown command") || both(&stack).contains("is not a docker command") {
        integration_tests::unavailable("manifests", "this docker CLI has no `stack config`");
        return;
    }
    assert!(stack.status.success(), "docker stack config:\n{}", both(&stack));
    let swarm = String::from_utf8_lossy(&stack.stdout).into_owned();
    assert!(swarm.contains("replicas: 2") && swarm.contains("condition: on-failure"), "{swarm}");
    let refused = stack_config(&bad);
    assert!(!refused.status.success(), "a misspelt key passed docker stack config");
    assert!(both(&refused).contains("stop_grace_perod"), "{}", both(&refused));
    let _ = std::fs::remove_dir_all(bad.parent().expect("a folder"));
}
