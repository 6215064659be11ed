//! TLS and mutual TLS for the gRPC listener (rustls with the ring provider, through tonic's
//! `tls-ring` feature).
//!
//! - Server TLS: a PEM certificate chain and its PEM private key (PKCS#8, PKCS#1 or SEC1).
//! - mTLS: additionally a PEM bundle of client CAs; every client must then present a
//!   certificate chain that verifies against one of them, or the handshake fails (no
//!   unauthenticated fallback).
//!
//! Only HTTP/2 is offered over ALPN (gRPC). The handshake is bounded by
//! [`TlsConfig::handshake_timeout`] so a client that opens a connection and stalls cannot hold
//! an accept slot forever. The Prometheus `/metrics` endpoint stays plaintext: it is meant for a
//! scraper inside the cluster / pod network.
//!
//! Health checks: with TLS on, plaintext gRPC probes (the kubelet's native ones) cannot reach
//! `grpc.health.v1.Health`; see `deploy/components/tls`.

use std::fmt;
use std::path::Path;
use std::time::Duration;

use tonic::transport::{Certificate, Identity, ServerTlsConfig};

use crate::error::{Error, Result};

/// Default bound on one TLS handshake.
pub const DEFAULT_HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// TLS settings of the gRPC listener (PEM bytes, already read).
#[derive(Clone)]
pub struct TlsConfig {
    /// Server certificate chain, PEM (leaf first).
    pub cert_pem: Vec<u8>,
    /// Private key of the leaf certificate, PEM.
    pub key_pem: Vec<u8>,
    /// CA bundle, PEM, that client certificates must chain to. `Some` turns on mTLS (client
    /// certificates required).
    pub client_ca_pem: Option<Vec<u8>>,
    /// Upper bound on one TLS handshake.
    pub handshake_timeout: Duration,
}

/// Never prints key material.
impl fmt::Debug for TlsConfig {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TlsConfig")
            .field("cert_pem", &format_args!("<{} bytes>", self.cert_pem.len()))
            .field("key_pem", &"<redacted>")
            .field(
                "client_ca_pem",
                &self
                    .client_ca_pem
                    .as_ref()
                    .map(|c| format!("<{} bytes>", c.len())),
            )
            .field("handshake_timeout", &self.handshake_timeout)
            .finish()
    }
}

fn has_pem_block(pem: &[u8], label_suffix: &str) -> bool {
    // "-----BEGIN <label>-----" where <label> ends with `label_suffix`
    // (e.g. "CERTIFICATE", "PRIVATE KEY" for PKCS#8 / "RSA PRIVATE KEY" / "EC PRIVATE KEY").
    let Ok(text) = std::str::from_utf8(pem) else {
        return false;
    };
    text.lines().any(|l| {
        let l = l.trim();
        l.strip_prefix("-----BEGIN ")
            .and_then(|r| r.strip_suffix("-----"))
            .is_some_and(|label| label.ends_with(label_suffix))
    })
}

fn read_pem(path: &Path, what: &str) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(format!("reading the {what} {}", path.display()), e))
}

impl TlsConfig {
    /// Server-only TLS from PEM bytes.
    pub fn from_pem(cert_pem: impl Into<Vec<u8>>, key_pem: impl Into<Vec<u8>>) -> Self {
        TlsConfig {
            cert_pem: cert_pem.into(),
            key_pem: key_pem.into(),
            client_ca_pem: None,
            handshake_timeout: DEFAULT_HANDSHAKE_TIMEOUT,
        }
    }

    /// Requires client certificates that chain to `ca_pem` (mTLS).
    pub fn with_client_ca(mut self, ca_pem: impl Into<Vec<u8>>) -> Self {
        self.client_ca_pem = Some(ca_pem.into());
        self
    }

    /// Reads the PEM files (`client_ca`: mTLS) and checks that they hold what they should.
    pub fn from_files(cert: &Path, key: &Path, client_ca: Option<&Path>) -> Result<Self> {
        let mut cfg = TlsConfig::from_pem(
            read_pem(cert, "TLS certificate")?,
            read_pem(key, "TLS private key")?,
        );
        if let Some(ca) = client_ca {
            cfg.client_ca_pem = Some(read_pem(ca, "TLS client CA bundle")?);
        }
        cfg.validate()?;
        Ok(cfg)
    }

    /// Whether client certificates are required.
    pub fn mtls(&self) -> bool {
        self.client_ca_pem.is_some()
    }

    /// Cheap structural checks with clear messages (rustls checks the contents when the
    /// listener is configured: key / certificate mismatch, unparsable DER, empty CA bundle).
    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str| Error::Internal(format!("TLS configuration: {what}"));
        if !has_pem_block(&self.cert_pem, "CERTIFICATE") {
            return Err(bad(
                "the certificate file has no PEM `-----BEGIN CERTIFICATE-----` block",
            ));
        }
        if !has_pem_block(&self.key_pem, "PRIVATE KEY") {
            return Err(bad(
                "the key file has no PEM `-----BEGIN ... PRIVATE KEY-----` block",
            ));
        }
        if let Some(ca) = &self.client_ca_pem
            && !has_pem_block(ca, "CERTIFICATE")
        {
            return Err(bad(
                "the client CA file has no PEM `-----BEGIN CERTIFICATE-----` block",
            ));
        }
        if self.handshake_timeout.is_zero() {
            return Err(bad("the handshake timeout must be > 0"));
        }
        Ok(())
    }

    /// tonic's server TLS settings.
    pub fn server_tls_config(&self) -> Result<ServerTlsConfig> {
        self.validate()?;
        let mut tls = ServerTlsConfig::new()
            .identity(Identity::from_pem(&self.cert_pem, &self.key_pem))
            .timeout(self.handshake_timeout);
        if let Some(ca) = &self.client_ca_pem {
            tls = tls
                .client_ca_root(Certificate::from_pem(ca))
                .client_auth_optional(false);
        }
        Ok(tls)
    }

    /// Applies these settings to a tonic server builder; bad key material fails here, at
    /// start-up, not on the first connection.
    pub fn apply<L>(
        &self,
        builder: tonic::transport::Server<L>,
    ) -> Result<tonic::transport::Server<L>> {
        builder
            .tls_config(self.server_tls_config()?)
            .map_err(|e| Error::Internal(format!("TLS configuration: {}", error_chain(&e))))
    }
}

/// `e: cause: cause ...` (tonic's transport errors hide the rustls reason in `source()`).
fn error_chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cur = c.source();
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pem_blocks_are_recognised() {
        assert!(has_pem_block(
            b"-----BEGIN CERTIFICATE-----\nAAAA\n-----END CERTIFICATE-----\n",
            "CERTIFICATE"
        ));
        assert!(has_pem_block(
            b"junk\n-----BEGIN EC PRIVATE KEY-----\n",
            "PRIVATE KEY"
        ));
        assert!(!has_pem_block(
            b"-----BEGIN PUBLIC KEY-----\n",
            "PRIVATE KEY"
        ));
        assert!(!has_pem_block(b"\xff\xfe", "CERTIFICATE"));
    }

    #[test]
    fn structural_problems_are_reported_and_keys_never_printed() {
        let cfg = TlsConfig::from_pem("not a cert", "-----BEGIN PRIVATE KEY-----\nsecret\n");
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("certificate"), "{err}");
        let dbg = format!("{cfg:?}");
        assert!(!dbg.contains("secret") && dbg.contains("redacted"), "{dbg}");
        let cfg = TlsConfig::from_pem("-----BEGIN CERTIFICATE-----\n", "nope")
            .with_client_ca("-----BEGIN CERTIFICATE-----\n");
        assert!(cfg.mtls());
        assert!(cfg.validate().unwrap_err().to_string().contains("key"));
    }
}
