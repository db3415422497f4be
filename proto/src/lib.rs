//! The wire contract between actors, the learner and live-policy callers (protobuf + tonic).
//!
//! - [`v1`]: the generated messages and services of `proto/traffic/v1/service.proto` (actors ↔
//!   learner) and `proto/traffic/v1/scheduler.proto` (actors ↔ scheduler), which document every
//!   RPC's kind and semantics and every field's unit.
//! - [`MAX_MESSAGE_BYTES`]: the message size limit every server and client sets on purpose.
//! - [`FILE_DESCRIPTOR_SET`]: the encoded descriptors for gRPC reflection.
//! - [`shm`]: the flat frame a trajectory chunk travels in over iceoryx2 shared memory.
//! - [`tensorboard`]: the `Event` and `Summary` records of TensorBoard's event files.
//!
//! This is the only crate that knows wire types: every other crate converts to and from its own
//! domain types at its edge (the learner's `service::convert`), and no domain type is a prost type.

/// Generated code of package `traffic.v1`.
pub mod v1 {
    #![allow(missing_docs, clippy::all)]
    tonic::include_proto!("traffic.v1");
}

pub mod shm;

/// Generated code of `proto/tensorboard/event.proto`: the scalar summaries of TensorBoard's
/// event files (a file format, not an RPC; `plumbing::tensorboard` frames and writes them).
pub mod tensorboard {
    #![allow(missing_docs, clippy::all)]
    tonic::include_proto!("tensorboard");
}

/// The encoded file descriptor set of `traffic.v1`, for tonic-reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("traffic_v1_descriptor");

/// Largest message a server or client of this contract encodes or decodes: 16 MiB.
///
/// A 600 s × 9-agent chunk is ~1.7 MB and a whole 900 s episode ~2.6 MB; tonic's 4 MiB default
/// would already cut a 1 400-step chunk. Anything above this bound is refused by tonic's codec
/// with `OUT_OF_RANGE` (decode side) or `RESOURCE_EXHAUSTED` (encode side).
pub const MAX_MESSAGE_BYTES: usize = 16 * 1024 * 1024;

/// The values of a little-endian f32 array field (`TrajectoryChunk.observations` and
/// `next_observations`); none when its length is not a multiple of 4.
pub fn f32s_from_le(bytes: &[u8]) -> Option<Vec<f32>> {
    if !bytes.len().is_multiple_of(4) {
        return None;
    }
    Some(bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
}

/// The little-endian bytes of `values`, for a `bytes` f32 array field.
pub fn f32s_to_le(values: &[f32]) -> prost::bytes::Bytes {
    let mut out = Vec::with_capacity(4 * values.len());
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out.into()
}

/// The metadata key of the bearer token.
pub const AUTHORIZATION: &str = "authorization";
