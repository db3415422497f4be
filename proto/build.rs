//! Generates the prost messages and tonic services of `proto/traffic/v1/service.proto` and
//! `proto/traffic/v1/scheduler.proto`, with the vendored protoc (no system protoc needed) and a
//! file descriptor set for gRPC reflection; and the messages of TensorBoard's event files
//! (`proto/tensorboard/event.proto`).

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    let mut config = tonic_prost_build::Config::new();
    config.protoc_executable(protoc_bin_vendored::protoc_bin_path()?);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out_dir.join("traffic_v1_descriptor.bin"))
        // Policy weights are handed on without a copy.
        .bytes(".traffic.v1.PolicySnapshot.weights")
        // Trajectory observations leave the receive buffer as slices of it, without a copy.
        .bytes(".traffic.v1.TrajectoryChunk.observations")
        .bytes(".traffic.v1.TrajectoryChunk.next_observations")
        .compile_with_config(
            config,
            &["proto/traffic/v1/service.proto", "proto/traffic/v1/scheduler.proto"],
            &["proto"],
        )?;
    // TensorBoard's event records (messages only, no service, no reflection).
    let mut config = tonic_prost_build::Config::new();
    config.protoc_executable(protoc_bin_vendored::protoc_bin_path()?);
    tonic_prost_build::configure().build_server(false).build_client(false).compile_with_config(
        config,
        &["proto/tensorboard/event.proto"],
        &["proto"],
    )?;
    println!("cargo:rerun-if-changed=proto");
    Ok(())
}
