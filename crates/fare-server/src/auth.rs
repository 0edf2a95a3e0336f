//! Optional API-key authentication for `fare.v1.WorldActionService` (health and reflection
//! stay open so probes and `grpcurl list` work without a key).
//!
//! A request carries the key as `authorization: Bearer <key>`, `authorization: Api-Key <key>`
//! (the scheme in any case, as openpi's clients send it) or `x-api-key: <key>`.
//! A missing or wrong key is UNAUTHENTICATED. Keys are compared as SHA-256 digests in
//! constant time, so neither the position of a difference nor the key's length shows in
//! the time a check takes.

use std::net::SocketAddr;

use sha2::{Digest, Sha256};
use tonic::metadata::MetadataMap;
use tonic::{Request, Status};

use crate::error::ServerError;

/// Schemes of the `authorization` header value that carry the key (case-insensitive).
const SCHEMES: [&str; 2] = ["bearer", "api-key"];

/// Checks requests against one API key.
#[derive(Clone)]
pub struct ApiKeyAuth {
    /// SHA-256 of the key (the key itself is not kept).
    key: Option<[u8; 32]>,
}

impl std::fmt::Debug for ApiKeyAuth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never print the key.
        f.debug_struct("ApiKeyAuth")
            .field("enabled", &self.key.is_some())
            .finish()
    }
}

fn digest(key: &[u8]) -> [u8; 32] {
    Sha256::digest(key).into()
}

/// Equality of two digests whose time does not depend on where they differ.
fn digests_eq(a: &[u8; 32], b: &[u8; 32]) -> bool {
    let diff = a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y));
    std::hint::black_box(diff) == 0
}

/// The key in an `authorization` value: `<scheme> <key>` with a scheme of [`SCHEMES`] in
/// any case; None for any other value.
fn key_of_authorization(value: &str) -> Option<&str> {
    let (scheme, rest) = value.trim().split_once([' ', '\t'])?;
    SCHEMES
        .iter()
        .any(|s| scheme.eq_ignore_ascii_case(s))
        .then(|| rest.trim())
}

/// What the server logs at start-up about how it is exposed: a warning for each risk
/// (beyond loopback without an API key; an API key in the clear beyond loopback).
pub fn exposure_warnings(bind: SocketAddr, auth: bool, tls: bool) -> Vec<String> {
    let mut w = Vec::new();
    if bind.ip().is_loopback() {
        return w;
    }
    if !auth {
        w.push(format!(
            "listening on {bind}, beyond loopback, without an API key: anyone who reaches this \
             address can drive the model (set the variable named by server.api_key_env)"
        ));
    } else if !tls {
        w.push(format!(
            "listening on {bind}, beyond loopback, without TLS: the API key travels in the \
             clear (set server.tls.cert and server.tls.key, or put a TLS proxy in front)"
        ));
    }
    w
}

impl ApiKeyAuth {
    /// Auth with `key`; `None` or an empty key turns auth off. The key is trimmed, as a
    /// presented key is (a key read from a file with its trailing newline still works).
    pub fn new(key: Option<String>) -> Self {
        Self {
            key: key
                .map(|k| k.trim().to_owned())
                .filter(|k| !k.is_empty())
                .map(|k| digest(k.as_bytes())),
        }
    }

    /// From the environment variable named in the config (`server.api_key_env`).
    pub fn from_env(var: &str) -> Self {
        Self::new(std::env::var(var).ok())
    }

    /// Whether calls need a key.
    pub fn enabled(&self) -> bool {
        self.key.is_some()
    }

    /// Checks one request's metadata.
    pub fn check(&self, md: &MetadataMap) -> Result<(), ServerError> {
        let Some(key) = &self.key else {
            return Ok(());
        };
        let given = md
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(key_of_authorization)
            .or_else(|| {
                md.get("x-api-key")
                    .and_then(|v| v.to_str().ok())
                    .map(str::trim)
            });
        match given {
            Some(g) if digests_eq(&digest(g.as_bytes()), key) => Ok(()),
            Some(_) => {
                metrics::counter!("fare_rejected_total", "reason" => "unauthenticated")
                    .increment(1);
                Err(ServerError::Unauthenticated("invalid API key".into()))
            }
            None => {
                metrics::counter!("fare_rejected_total", "reason" => "unauthenticated")
                    .increment(1);
                Err(ServerError::Unauthenticated(
                    "missing API key: send `authorization: Bearer <key>`, `authorization: Api-Key <key>` or `x-api-key: <key>`"
                        .into(),
                ))
            }
        }
    }

    /// The tonic interceptor.
    pub fn intercept(&self, req: Request<()>) -> Result<Request<()>, Status> {
        self.check(req.metadata()).map_err(Status::from)?;
        Ok(req)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_server_key_is_trimmed_like_the_presented_one() {
        // A key read from a file keeps its trailing newline.
        let a = ApiKeyAuth::new(Some("k3y\n".into()));
        assert!(a.enabled());
        a.check(&md(&[("x-api-key", "k3y")])).unwrap();
        a.check(&md(&[("authorization", "Bearer k3y")])).unwrap();
        assert!(a.check(&md(&[("x-api-key", "k3y2")])).is_err());
        assert!(!ApiKeyAuth::new(Some(" \n".into())).enabled());
    }

    fn md(pairs: &[(&'static str, &str)]) -> MetadataMap {
        let mut m = MetadataMap::new();
        for (k, v) in pairs {
            m.insert(*k, v.parse().unwrap());
        }
        m
    }

    #[test]
    fn keys() {
        let off = ApiKeyAuth::new(Some(String::new()));
        assert!(!off.enabled());
        assert!(off.check(&md(&[])).is_ok());
        let on = ApiKeyAuth::new(Some("s3cret".into()));
        assert!(on.check(&md(&[("authorization", "Bearer s3cret")])).is_ok());
        assert!(on.check(&md(&[("x-api-key", "s3cret")])).is_ok());
        let e = on.check(&md(&[("x-api-key", "s3cres")])).unwrap_err();
        assert_eq!(Status::from(e).code(), tonic::Code::Unauthenticated);
        let e = on.check(&md(&[])).unwrap_err();
        assert!(e.to_string().starts_with("missing API key"));
        assert!(on.check(&md(&[("authorization", "s3cret")])).is_err());
        assert!(!format!("{on:?}").contains("s3cret"));
    }

    #[test]
    fn the_scheme_is_case_insensitive_and_api_key_is_accepted() {
        let on = ApiKeyAuth::new(Some("s3cret".into()));
        for v in [
            "Bearer s3cret",
            "bearer s3cret",
            "BEARER s3cret",
            "Api-Key s3cret",
            "api-key s3cret",
            "API-KEY s3cret",
            "  Bearer   s3cret  ",
        ] {
            assert!(on.check(&md(&[("authorization", v)])).is_ok(), "{v:?}");
        }
        for v in [
            "Basic s3cret",
            "Bearers3cret",
            "Bearer",
            "Bearer s3cre",
            "Api-Key s3cret2",
            "Token s3cret",
        ] {
            let e = on.check(&md(&[("authorization", v)])).unwrap_err();
            assert_eq!(
                Status::from(e).code(),
                tonic::Code::Unauthenticated,
                "{v:?}"
            );
        }
    }

    #[test]
    fn keys_are_compared_as_digests_whatever_their_length() {
        let on = ApiKeyAuth::new(Some("s3cret".into()));
        // The key is not kept, only its digest.
        assert_eq!(on.key, Some(digest(b"s3cret")));
        // Prefixes, extensions and empty keys are all wrong, with no early length exit.
        for g in ["", "s", "s3cre", "s3cre t", "s3cretX", &"s".repeat(10_000)] {
            assert!(on.check(&md(&[("x-api-key", g)])).is_err(), "{g:?}");
        }
        assert!(digests_eq(&digest(b"a"), &digest(b"a")));
        assert!(!digests_eq(&digest(b"a"), &digest(b"b")));
        let mut flipped = digest(b"a");
        flipped[31] ^= 1;
        assert!(!digests_eq(&digest(b"a"), &flipped));
    }

    #[test]
    fn a_warning_when_exposed_beyond_loopback() {
        let lo: SocketAddr = "127.0.0.1:50051".parse().unwrap();
        let lo6: SocketAddr = "[::1]:50051".parse().unwrap();
        let any: SocketAddr = "0.0.0.0:50051".parse().unwrap();
        let lan: SocketAddr = "192.168.1.5:50051".parse().unwrap();
        assert!(exposure_warnings(lo, false, false).is_empty());
        assert!(exposure_warnings(lo6, false, false).is_empty());
        for a in [any, lan] {
            let w = exposure_warnings(a, false, true);
            assert_eq!(w.len(), 1);
            assert!(w[0].contains("without an API key"), "{w:?}");
            let w = exposure_warnings(a, true, false);
            assert!(w[0].contains("without TLS"), "{w:?}");
            assert!(exposure_warnings(a, true, true).is_empty());
        }
    }
}
