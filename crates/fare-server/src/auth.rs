//! Optional API-key authentication for `fare.v1.WorldActionService` (health and reflection
//! stay open so probes and `grpcurl list` work without a key).
//!
//! A request carries the key as `authorization: Bearer <key>` or `x-api-key: <key>`.
//! A missing or wrong key is UNAUTHENTICATED. Keys are compared in constant time.

use tonic::metadata::MetadataMap;
use tonic::{Request, Status};

use crate::error::ServerError;

/// Prefix of the `authorization` header value.
const BEARER: &str = "Bearer ";

/// Checks requests against one API key.
#[derive(Clone)]
pub struct ApiKeyAuth {
    key: Option<String>,
}

impl std::fmt::Debug for ApiKeyAuth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never print the key.
        f.debug_struct("ApiKeyAuth")
            .field("enabled", &self.key.is_some())
            .finish()
    }
}

/// Equality whose time does not depend on where the inputs differ.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

impl ApiKeyAuth {
    /// Auth with `key`; `None` or an empty key turns auth off.
    pub fn new(key: Option<String>) -> Self {
        Self {
            key: key.filter(|k| !k.is_empty()),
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
            .and_then(|v| v.strip_prefix(BEARER))
            .or_else(|| md.get("x-api-key").and_then(|v| v.to_str().ok()));
        match given {
            Some(g) if constant_time_eq(g.as_bytes(), key.as_bytes()) => Ok(()),
            Some(_) => {
                metrics::counter!("fare_rejected_total", "reason" => "unauthenticated")
                    .increment(1);
                Err(ServerError::Unauthenticated("invalid API key".into()))
            }
            None => {
                metrics::counter!("fare_rejected_total", "reason" => "unauthenticated")
                    .increment(1);
                Err(ServerError::Unauthenticated(
                    "missing API key: send `authorization: Bearer <key>` or `x-api-key: <key>`"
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
}
