//! Bearer tokens with scopes, checked by a tower layer in front of every gRPC service.
//!
//! Token file (and `A4A_AUTH_TOKENS`): one token per line, `SCOPES TOKEN`, where `SCOPES` is
//! `predict`, `admin` or `predict,admin`; blank lines and lines starting with `#` are skipped;
//! in the environment variable `;` also separates entries. A token is at least
//! [`MIN_TOKEN_LEN`] characters of RFC 6750's token alphabet (letters, digits, `-._~+/=`).
//!
//! Which call needs which scope ([`AuthPolicy::required_scope`]): every `a4a.v1.PolicyService`
//! RPC needs `predict`; health and reflection need `predict` unless opened by flag; any other
//! path needs `admin`, which includes `predict`: `a4a.v1.AdminService` (hot reload), and any
//! service added later, is closed to robot tokens by default.
//!
//! Tokens are kept only as SHA-256 digests and a presented token is compared with every one of
//! them in constant time ([`TokenSet::scopes_of`]), so neither the timing nor the error tells
//! how close a guess came, which entry it matched, or how long the tokens are. Tokens are
//! never logged nor echoed in a status.

use std::fmt;
use std::path::Path;
use std::sync::Arc;
use std::task::{Context, Poll};

use sha2::{Digest, Sha256};
use subtle::{ConditionallySelectable, ConstantTimeEq};
use tonic::Status;
use tonic::codegen::{BoxFuture, http};

use super::SecurityError;
use crate::metrics;

/// Environment variable holding tokens in the token-file format (`;` may separate entries).
pub const TOKENS_ENV: &str = "A4A_AUTH_TOKENS";
/// Shortest token accepted: 16 characters of a random base64 string carry 96 bits.
pub const MIN_TOKEN_LEN: usize = 16;

/// Path prefix of the policy service's RPCs.
const POLICY_PREFIX: &str = "/a4a.v1.PolicyService/";
/// Path prefix of `grpc.health.v1`.
const HEALTH_PREFIX: &str = "/grpc.health.v1.Health/";
/// Path prefixes of reflection, v1 and v1alpha.
const REFLECTION_PREFIXES: &[&str] =
    &["/grpc.reflection.v1.ServerReflection/", "/grpc.reflection.v1alpha.ServerReflection/"];

/// What a token may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// Every `a4a.v1.PolicyService` RPC (and health and reflection, unless they are open).
    Predict,
    /// Everything, including RPCs outside the policy service.
    Admin,
}

impl Scope {
    /// The scope's name in token files and messages.
    pub fn name(self) -> &'static str {
        match self {
            Scope::Predict => "predict",
            Scope::Admin => "admin",
        }
    }

    fn parse(s: &str) -> Option<Scope> {
        match s {
            "predict" => Some(Scope::Predict),
            "admin" => Some(Scope::Admin),
            _ => None,
        }
    }

    /// The scope bits a token of this scope holds: `admin` includes `predict`.
    fn grants(self) -> u8 {
        match self {
            Scope::Predict => PREDICT_BIT,
            Scope::Admin => PREDICT_BIT | ADMIN_BIT,
        }
    }

    fn bit(self) -> u8 {
        match self {
            Scope::Predict => PREDICT_BIT,
            Scope::Admin => ADMIN_BIT,
        }
    }
}

const PREDICT_BIT: u8 = 1;
const ADMIN_BIT: u8 = 2;

#[derive(Clone)]
struct Entry {
    digest: [u8; 32],
    scopes: u8,
}

/// The configured tokens, as digests with their scope bits.
#[derive(Clone, Default)]
pub struct TokenSet {
    entries: Vec<Entry>,
}

impl fmt::Debug for TokenSet {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "TokenSet({} tokens)", self.entries.len())
    }
}

fn digest(token: &[u8]) -> [u8; 32] {
    Sha256::digest(token).into()
}

impl TokenSet {
    /// Parses the token-file format (module docs); `source` names the file in errors.
    pub fn parse(text: &str, source: &Path) -> Result<Self, SecurityError> {
        let mut set = TokenSet::default();
        set.add(text.split('\n'), source, "line")?;
        Ok(set)
    }

    /// Reads a token file. Warns when others than the owner may read it.
    pub fn read(path: &Path) -> Result<Self, SecurityError> {
        let text = std::fs::read_to_string(path).map_err(|source| SecurityError::Read { path: path.into(), source })?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            if let Ok(meta) = std::fs::metadata(path)
                && meta.permissions().mode() & 0o077 != 0
            {
                tracing::warn!(file = %path.display(), "the token file is readable by other users; chmod 600 it");
            }
        }
        Self::parse(&text, path)
    }

    /// Adds the entries of [`TOKENS_ENV`]'s value: the file format, `;` also separating.
    pub fn extend_from_env(&mut self, value: &str) -> Result<(), SecurityError> {
        self.add(value.split(['\n', ';']), Path::new(TOKENS_ENV), "entry")
    }

    fn add<'a>(
        &mut self,
        entries: impl Iterator<Item = &'a str>,
        source: &Path,
        unit: &str,
    ) -> Result<(), SecurityError> {
        let invalid = |n: usize, reason: String| SecurityError::Invalid {
            path: source.to_path_buf(),
            reason: format!("{unit} {n}: {reason}"),
        };
        for (i, raw) in entries.enumerate() {
            let line = raw.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let mut fields = line.split_ascii_whitespace();
            let (Some(scopes), Some(token), None) = (fields.next(), fields.next(), fields.next()) else {
                return Err(invalid(i + 1, "expected `SCOPES TOKEN`, e.g. `predict 3q2+7w...`".into()));
            };
            let mut bits = 0;
            for name in scopes.split(',') {
                let scope = Scope::parse(name)
                    .ok_or_else(|| invalid(i + 1, format!("unknown scope {name:?} (expected predict, admin)")))?;
                bits |= scope.grants();
            }
            check_token(token).map_err(|reason| invalid(i + 1, reason))?;
            let digest = digest(token.as_bytes());
            if self.entries.iter().any(|e| e.digest == digest) {
                return Err(invalid(i + 1, "a token listed twice".into()));
            }
            self.entries.push(Entry { digest, scopes: bits });
        }
        Ok(())
    }

    /// Number of tokens.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether there are no tokens.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The scope bits of `token`, 0 when unknown. Compares with every entry, in constant time.
    fn scopes_of(&self, token: &[u8]) -> u8 {
        let presented = digest(token);
        let mut scopes = 0u8;
        for e in &self.entries {
            let matched = e.digest.ct_eq(&presented);
            scopes |= u8::conditional_select(&0, &e.scopes, matched);
        }
        scopes
    }
}

fn check_token(token: &str) -> Result<(), String> {
    if token.len() < MIN_TOKEN_LEN {
        return Err(format!("the token is shorter than {MIN_TOKEN_LEN} characters"));
    }
    if !token.bytes().all(|b| b.is_ascii_alphanumeric() || b"-._~+/=".contains(&b)) {
        return Err("the token has characters outside letters, digits and -._~+/=".into());
    }
    Ok(())
}

/// Why a call was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// No `authorization` header.
    Missing,
    /// An `authorization` header that is not `Bearer <token>`.
    Malformed,
    /// A token that is not configured.
    Unknown,
    /// A known token without the scope the call needs.
    Scope(Scope),
}

impl Refusal {
    /// Label value of `a4a_auth_refused_total{reason}`.
    pub fn reason(self) -> &'static str {
        match self {
            Refusal::Missing => "missing",
            Refusal::Malformed => "malformed",
            Refusal::Unknown => "unknown",
            Refusal::Scope(_) => "scope",
        }
    }

    /// The status the caller gets.
    pub fn status(self) -> Status {
        match self {
            Refusal::Missing => Status::unauthenticated("authorization: missing; send `authorization: Bearer <token>`"),
            Refusal::Malformed => Status::unauthenticated("authorization: expected `Bearer <token>`"),
            Refusal::Unknown => Status::unauthenticated("authorization: unknown bearer token"),
            Refusal::Scope(s) => Status::permission_denied(format!(
                "authorization: the token lacks scope {:?} this call needs",
                s.name()
            )),
        }
    }
}

/// The tokens and which services are open to calls without one.
#[derive(Debug, Clone)]
pub struct AuthPolicy {
    tokens: TokenSet,
    open_health: bool,
    open_reflection: bool,
}

impl AuthPolicy {
    /// A policy over `tokens` (at least one); `open_health` / `open_reflection` admit those
    /// services without a token (Kubernetes gRPC probes send none).
    pub fn new(tokens: TokenSet, open_health: bool, open_reflection: bool) -> Result<Self, SecurityError> {
        if tokens.is_empty() {
            return Err(SecurityError::Flags("the token file and A4A_AUTH_TOKENS hold no token".into()));
        }
        Ok(AuthPolicy { tokens, open_health, open_reflection })
    }

    /// The scope a call to gRPC `path` (`/package.Service/Method`) needs; `None` when open.
    pub fn required_scope(&self, path: &str) -> Option<Scope> {
        if path.starts_with(POLICY_PREFIX) {
            Some(Scope::Predict)
        } else if path.starts_with(HEALTH_PREFIX) {
            (!self.open_health).then_some(Scope::Predict)
        } else if REFLECTION_PREFIXES.iter().any(|p| path.starts_with(p)) {
            (!self.open_reflection).then_some(Scope::Predict)
        } else {
            Some(Scope::Admin)
        }
    }

    /// Admits or refuses a call to `path` with request `headers`.
    pub fn check(&self, path: &str, headers: &http::HeaderMap) -> Result<(), Refusal> {
        let Some(needed) = self.required_scope(path) else {
            return Ok(());
        };
        let value = headers.get(http::header::AUTHORIZATION).ok_or(Refusal::Missing)?;
        let token = bearer_token(value.as_bytes()).ok_or(Refusal::Malformed)?;
        match self.tokens.scopes_of(token) {
            0 => Err(Refusal::Unknown),
            bits if bits & needed.bit() == 0 => Err(Refusal::Scope(needed)),
            _ => Ok(()),
        }
    }
}

/// The token of an `authorization: Bearer <token>` value (the scheme is case-insensitive).
fn bearer_token(value: &[u8]) -> Option<&[u8]> {
    const SCHEME: &[u8] = b"bearer ";
    let (scheme, rest) = value.split_at_checked(SCHEME.len())?;
    if !scheme.eq_ignore_ascii_case(SCHEME) {
        return None;
    }
    let token = rest.trim_ascii();
    (!token.is_empty()).then_some(token)
}

/// Tower layer that checks tokens on every call; with no policy it admits everything.
#[derive(Debug, Clone, Default)]
pub struct AuthLayer {
    policy: Option<Arc<AuthPolicy>>,
}

impl AuthLayer {
    /// A layer enforcing `policy` (`None`: no tokens configured).
    pub fn new(policy: Option<Arc<AuthPolicy>>) -> Self {
        AuthLayer { policy }
    }
}

impl<S> tower::Layer<S> for AuthLayer {
    type Service = Auth<S>;

    fn layer(&self, inner: S) -> Auth<S> {
        Auth { inner, policy: self.policy.clone() }
    }
}

/// The service [`AuthLayer`] wraps around the gRPC routes.
#[derive(Debug, Clone)]
pub struct Auth<S> {
    inner: S,
    policy: Option<Arc<AuthPolicy>>,
}

impl<S, B> tower::Service<http::Request<B>> for Auth<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<tonic::body::Body>>,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
{
    type Response = http::Response<tonic::body::Body>;
    type Error = S::Error;
    type Future = BoxFuture<Self::Response, Self::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<B>) -> Self::Future {
        if let Some(policy) = &self.policy
            && let Err(refusal) = policy.check(request.uri().path(), request.headers())
        {
            ::metrics::counter!(metrics::AUTH_REFUSED, "reason" => refusal.reason()).increment(1);
            tracing::debug!(reason = refusal.reason(), "call refused");
            return Box::pin(std::future::ready(Ok(refusal.status().into_http())));
        }
        Box::pin(self.inner.call(request))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PREDICT: &str = "predict-token-0123456789";
    const ADMIN: &str = "admin-token-0123456789ab";

    fn policy(open_health: bool, open_reflection: bool) -> AuthPolicy {
        let text = format!("# comment\n\npredict {PREDICT}\nadmin {ADMIN}\n");
        AuthPolicy::new(TokenSet::parse(&text, Path::new("tokens")).unwrap(), open_health, open_reflection).unwrap()
    }

    fn headers(value: &str) -> http::HeaderMap {
        let mut h = http::HeaderMap::new();
        h.insert(http::header::AUTHORIZATION, value.parse().unwrap());
        h
    }

    #[test]
    fn scopes_follow_the_documented_table() {
        let p = policy(false, false);
        assert_eq!(p.required_scope("/a4a.v1.PolicyService/Predict"), Some(Scope::Predict));
        assert_eq!(p.required_scope("/grpc.health.v1.Health/Check"), Some(Scope::Predict));
        assert_eq!(
            p.required_scope("/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo"),
            Some(Scope::Predict)
        );
        assert_eq!(p.required_scope("/a4a.v1.Admin/Reload"), Some(Scope::Admin));
        assert_eq!(p.required_scope("/"), Some(Scope::Admin));
        let open = policy(true, true);
        assert_eq!(open.required_scope("/grpc.health.v1.Health/Watch"), None);
        assert_eq!(open.required_scope("/grpc.reflection.v1.ServerReflection/ServerReflectionInfo"), None);
        assert_eq!(open.required_scope("/a4a.v1.PolicyService/GetModel"), Some(Scope::Predict));
    }

    #[test]
    fn prefixes_match_the_generated_service_names() {
        use tonic::server::NamedService;
        type Policy = a4a_proto::v1::policy_service_server::PolicyServiceServer<crate::service::PolicyApi>;
        type Health = tonic_health::pb::health_server::HealthServer<tonic_health::server::HealthService>;
        assert_eq!(POLICY_PREFIX, format!("/{}/", <Policy as NamedService>::NAME));
        assert_eq!(HEALTH_PREFIX, format!("/{}/", <Health as NamedService>::NAME));
    }

    #[test]
    fn tokens_are_checked_by_scope() {
        let p = policy(false, false);
        let predict = "/a4a.v1.PolicyService/Predict";
        let admin = "/a4a.v1.Admin/Reload";
        assert_eq!(p.check(predict, &http::HeaderMap::new()), Err(Refusal::Missing));
        assert_eq!(p.check(predict, &headers(PREDICT)), Err(Refusal::Malformed));
        assert_eq!(p.check(predict, &headers("Basic dXNlcjpwdw==")), Err(Refusal::Malformed));
        assert_eq!(p.check(predict, &headers("Bearer ")), Err(Refusal::Malformed));
        assert_eq!(p.check(predict, &headers("Bearer predict-token-012345678")), Err(Refusal::Unknown));
        assert_eq!(p.check(predict, &headers(&format!("Bearer {PREDICT}x"))), Err(Refusal::Unknown));
        assert_eq!(p.check(predict, &headers(&format!("Bearer {PREDICT}"))), Ok(()));
        assert_eq!(p.check(predict, &headers(&format!("bearer {PREDICT}"))), Ok(()));
        assert_eq!(p.check(predict, &headers(&format!("Bearer {ADMIN}"))), Ok(()));
        assert_eq!(p.check(admin, &headers(&format!("Bearer {PREDICT}"))), Err(Refusal::Scope(Scope::Admin)));
        assert_eq!(p.check(admin, &headers(&format!("Bearer {ADMIN}"))), Ok(()));
    }

    #[test]
    fn token_files_are_checked_without_echoing_tokens() {
        let parse = |text: &str| TokenSet::parse(text, Path::new("tokens.txt"));
        let mut set = parse("predict,admin aaaaaaaaaaaaaaaa\n").unwrap();
        set.extend_from_env("predict bbbbbbbbbbbbbbbb; admin cccccccccccccccc").unwrap();
        assert_eq!(set.len(), 3);
        let e = set.extend_from_env("predict dddddddddddddddd;predict aaaaaaaaaaaaaaaa").unwrap_err().to_string();
        assert_eq!(e, "A4A_AUTH_TOKENS: entry 2: a token listed twice");
        for (text, needle) in [
            ("predict short", "shorter than 16"),
            ("root aaaaaaaaaaaaaaaa", "unknown scope \"root\""),
            ("predict aaaaaaaaaaaaaaaa extra", "expected `SCOPES TOKEN`"),
            ("aaaaaaaaaaaaaaaa", "expected `SCOPES TOKEN`"),
            ("predict aaaaaaaaaaaaaaa\u{e9}", "characters outside"),
            ("predict aaaaaaaaaaaaaaaa\nadmin aaaaaaaaaaaaaaaa", "line 2: a token listed twice"),
        ] {
            let e = parse(text).unwrap_err().to_string();
            assert!(e.starts_with("tokens.txt: line "), "{e}");
            assert!(e.contains(needle), "{e}");
            assert!(!e.contains("aaaaaaaa"), "{e}");
        }
        assert!(AuthPolicy::new(parse("# nothing\n").unwrap(), false, false).is_err());
        assert_eq!(format!("{:?}", parse("predict aaaaaaaaaaaaaaaa").unwrap()), "TokenSet(1 tokens)");
    }
}
