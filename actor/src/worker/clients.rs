//! The gRPC clients of the worker, with the token and the size limits every call needs.

use plumbing::auth::{BearerAuth, Token, client_interceptor};
use proto::MAX_MESSAGE_BYTES;
use proto::v1::trainer_client::TrainerClient;
use tonic::transport::Channel;

/// A `Trainer` client whose requests carry the token.
pub type AuthedTrainerClient = TrainerClient<tonic::service::interceptor::InterceptedService<Channel, BearerAuth>>;

/// A client of the learner's `Trainer` service carrying the token and the size limits.
pub fn trainer_client(channel: Channel, token: Token) -> AuthedTrainerClient {
    TrainerClient::with_interceptor(channel, client_interceptor(token))
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}
