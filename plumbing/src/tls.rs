//! TLS (rustls, ring) for the project's gRPC servers and the actors' clients, and the one
//! place where client endpoints are built.
//!
//! - Servers (`learner serve-train`, `learner serve`, `scheduler serve`) speak TLS only when
//!   `--tls-cert` and `--tls-key` (PEM files) are both given; otherwise plain HTTP/2.
//! - Clients (`actor train-worker`, `actor replay`) speak TLS when the URL is `https://`. They
//!   trust the CA certificate of `--tls-ca` when given, else the system's roots;
//!   `--tls-domain` overrides the name the certificate must carry (default: the URL's host).
//!
//! The metrics endpoints stay plain HTTP: they carry counters, not trajectories or tokens.

use std::path::{Path, PathBuf};
use std::time::Duration;

use clap::Args;
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity, Server, ServerTlsConfig};

/// How long a client waits for a TCP connection (and handshake) before retrying.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(2);
/// HTTP/2 flow-control window of one stream, both ways: a whole 600 s chunk (~1.7 MB) fits, so
/// a chunk is not held up by WINDOW_UPDATE round trips (h2's default is 64 KiB).
pub const STREAM_WINDOW_BYTES: u32 = 8 << 20;
/// HTTP/2 flow-control window of one connection.
pub const CONNECTION_WINDOW_BYTES: u32 = 16 << 20;
/// Largest HTTP/2 frame we accept (h2's default is 16 KiB): fewer frames per chunk.
pub const MAX_FRAME_BYTES: u32 = 1 << 20;

/// Why TLS could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// A PEM file cannot be read.
    #[error("cannot read {what} {path}: {source}")]
    Read {
        /// Which file it is (`--tls-cert`, …).
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// The error.
        #[source]
        source: std::io::Error,
    },
    /// The certificate and key do not make a server identity.
    #[error("TLS identity from {cert} and {key}: {message}")]
    Identity {
        /// The certificate file.
        cert: PathBuf,
        /// The key file.
        key: PathBuf,
        /// rustls' reason.
        message: String,
    },
    /// The URL cannot be a gRPC endpoint, or its TLS settings are refused.
    #[error("endpoint {url}: {message}")]
    Endpoint {
        /// The URL.
        url: String,
        /// Why.
        message: String,
    },
}

/// A server's TLS options.
#[derive(Debug, Clone, Default, Args)]
pub struct ServerTlsArgs {
    /// PEM certificate chain of this server; with `--tls-key`, the server speaks TLS only.
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of `--tls-cert`.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
}

/// A client's TLS options (used when the URL is `https://`).
#[derive(Debug, Clone, Default, Args)]
pub struct ClientTlsArgs {
    /// PEM certificate of the CA that signed the servers' certificates (default: the system's
    /// roots). Needs `https://` URLs.
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
    /// Name the servers' certificates must carry, when it is not the URL's host.
    #[arg(long)]
    pub tls_domain: Option<String>,
}

fn read(what: &'static str, path: &Path) -> Result<Vec<u8>, TlsError> {
    std::fs::read(path).map_err(|source| TlsError::Read { what, path: path.to_path_buf(), source })
}

/// A server builder with the HTTP/2 windows and frame size above, and TLS when both files are
/// given. Unreadable files and a certificate
/// that does not match its key are errors here, before anything listens.
pub fn server_builder(tls: &ServerTlsArgs) -> Result<Server, TlsError> {
    let builder = Server::builder()
        .initial_stream_window_size(STREAM_WINDOW_BYTES)
        .initial_connection_window_size(CONNECTION_WINDOW_BYTES)
        .max_frame_size(MAX_FRAME_BYTES);
    let (Some(cert), Some(key)) = (&tls.tls_cert, &tls.tls_key) else { return Ok(builder) };
    let identity = Identity::from_pem(read("--tls-cert", cert)?, read("--tls-key", key)?);
    let builder = builder.tls_config(ServerTlsConfig::new().identity(identity)).map_err(|e| TlsError::Identity {
        cert: cert.clone(),
        key: key.clone(),
        message: error_chain(&e),
    })?;
    tracing::info!(cert = %cert.display(), "TLS on");
    Ok(builder)
}

/// The endpoint of `url` with the project's client settings (connect timeout, no Nagle, the
/// HTTP/2 windows and frame size above), and
/// TLS when the URL is `https://`. Nothing is connected yet.
pub fn endpoint(url: &str, tls: &ClientTlsArgs) -> Result<Endpoint, TlsError> {
    let fail = |message: String| TlsError::Endpoint { url: url.to_owned(), message };
    let endpoint = Endpoint::from_shared(url.to_owned())
        .map_err(|e| fail(format!("not a URL ({})", error_chain(&e))))?
        .connect_timeout(CONNECT_TIMEOUT)
        .tcp_nodelay(true)
        .initial_stream_window_size(STREAM_WINDOW_BYTES)
        .initial_connection_window_size(CONNECTION_WINDOW_BYTES)
        .max_frame_size(MAX_FRAME_BYTES);
    let https = endpoint.uri().scheme_str() == Some("https");
    if !https {
        if tls.tls_ca.is_some() || tls.tls_domain.is_some() {
            return Err(fail("--tls-ca and --tls-domain need an https:// URL".to_owned()));
        }
        return Ok(endpoint);
    }
    let mut config = ClientTlsConfig::new();
    config = match &tls.tls_ca {
        Some(path) => config.ca_certificate(Certificate::from_pem(read("--tls-ca", path)?)),
        None => config.with_native_roots(),
    };
    if let Some(domain) = &tls.tls_domain {
        config = config.domain_name(domain.clone());
    }
    endpoint.tls_config(config).map_err(|e| fail(error_chain(&e)))
}

/// An error and its sources, joined by ": " (tonic's transport errors hide the cause otherwise).
pub fn error_chain(error: &dyn std::error::Error) -> String {
    let mut text = error.to_string();
    let mut source = error.source();
    while let Some(cause) = source {
        text.push_str(": ");
        text.push_str(&cause.to_string());
        source = cause.source();
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_urls_refuse_tls_options_and_bad_files_are_named() {
        let none = ClientTlsArgs::default();
        assert!(endpoint("http://127.0.0.1:1", &none).is_ok());
        let ca = ClientTlsArgs { tls_ca: Some("/nonexistent/ca.pem".into()), tls_domain: None };
        let error = endpoint("http://127.0.0.1:1", &ca).expect_err("CA on a plain URL");
        assert!(error.to_string().contains("need an https:// URL"), "{error}");
        let error = endpoint("https://127.0.0.1:1", &ca).expect_err("missing CA file");
        assert!(error.to_string().contains("--tls-ca /nonexistent/ca.pem"), "{error}");
        let error = endpoint("not a url", &none).expect_err("bad URL");
        assert!(error.to_string().contains("endpoint not a url"), "{error}");

        let dir_guard = tempfile::tempdir().expect("a temporary directory");
        let dir = dir_guard.path().to_path_buf();
        std::fs::create_dir_all(&dir).expect("temp dir");
        let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
        std::fs::write(&cert, "not a certificate").expect("write");
        std::fs::write(&key, "not a key").expect("write");
        let files = ServerTlsArgs { tls_cert: Some(cert), tls_key: Some(key) };
        let error = server_builder(&files).expect_err("garbage PEM");
        assert!(error.to_string().starts_with("TLS identity from "), "{error}");
    }
}
