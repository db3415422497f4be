//! The bearer token of the write and control RPCs, read from a file or an environment variable,
//! and the interceptor that checks it.

use std::path::Path;
use std::sync::Arc;

use tonic::{Request, Status};

/// The environment variable the token is read from when no file is given.
pub const TOKEN_ENV: &str = "LEARNER_TOKEN";

/// Why no token could be loaded.
#[derive(Debug, thiserror::Error)]
pub enum TokenError {
    /// The token file cannot be read.
    #[error("cannot read the token file {path}: {source}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The error.
        #[source]
        source: std::io::Error,
    },
    /// Neither a file nor the variable gave a token.
    #[error("no token: pass --token-file or set {TOKEN_ENV}")]
    Missing,
    /// The token is empty or has characters that cannot appear in a header.
    #[error("the token must be non-empty printable ASCII without spaces")]
    Invalid,
}

/// A shared secret.
#[derive(Clone)]
pub struct Token(Arc<str>);

impl std::fmt::Debug for Token {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Token(…)")
    }
}

impl Token {
    /// Wraps a token, checking it can travel in a header.
    pub fn new(text: &str) -> Result<Self, TokenError> {
        let text = text.trim();
        if text.is_empty() || !text.bytes().all(|b| b.is_ascii_graphic()) {
            return Err(TokenError::Invalid);
        }
        Ok(Self(Arc::from(text)))
    }

    /// Reads the token from `file` when given, else from [`TOKEN_ENV`].
    pub fn load(file: Option<&Path>) -> Result<Self, TokenError> {
        match file {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .map_err(|source| TokenError::Io { path: path.to_path_buf(), source })?;
                Self::new(&text)
            }
            None => Self::new(&std::env::var(TOKEN_ENV).map_err(|_| TokenError::Missing)?),
        }
    }

    /// The `authorization` header value for clients.
    pub fn header_value(&self) -> String {
        format!("Bearer {}", self.0)
    }

    /// Compares in time independent of where the strings differ.
    fn matches(&self, presented: &str) -> bool {
        let (a, b) = (self.0.as_bytes(), presented.as_bytes());
        a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
    }
}

/// Checks `authorization: Bearer <token>` on every call of the service it wraps.
pub fn check(token: &Token, request: &Request<()>) -> Result<(), Status> {
    let presented = request
        .metadata()
        .get(proto::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .ok_or_else(|| Status::unauthenticated("missing `authorization: Bearer <token>` metadata"))?;
    if token.matches(presented) { Ok(()) } else { Err(Status::unauthenticated("invalid bearer token")) }
}

/// The client side: an interceptor that adds `authorization: Bearer <token>` to every request.
#[derive(Clone)]
pub struct BearerAuth(tonic::metadata::MetadataValue<tonic::metadata::Ascii>);

impl tonic::service::Interceptor for BearerAuth {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        request.metadata_mut().insert(proto::AUTHORIZATION, self.0.clone());
        Ok(request)
    }
}

/// The client interceptor for `token`.
pub fn client_interceptor(token: Token) -> BearerAuth {
    // `Token::new` admits only printable ASCII, which is a valid header value.
    BearerAuth(token.header_value().parse().expect("printable ASCII is a valid header value"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_right_token_passes() {
        let token = Token::new("s3cret").expect("valid token");
        let mut request = Request::new(());
        assert_eq!(check(&token, &request).expect_err("no header").code(), tonic::Code::Unauthenticated);
        request.metadata_mut().insert("authorization", "Bearer wrong!".parse().expect("ascii"));
        assert_eq!(check(&token, &request).expect_err("wrong").code(), tonic::Code::Unauthenticated);
        request.metadata_mut().insert("authorization", "Bearer s3cret".parse().expect("ascii"));
        assert!(check(&token, &request).is_ok());
        assert!(Token::new(" ").is_err());
    }
}
