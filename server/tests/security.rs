//! TLS, mutual TLS, bearer tokens and their scopes, the metrics listener, and what the server
//! leaves on disk or in `GetModel`, each tried the way a client, a scraper or an operator meets it.
//!
//! Certificates are made per run with rcgen: nothing expires in the repository and no private
//! key is committed.

mod common;

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use a4a_client::{Client, ConnectOptions};
use a4a_proto::v1 as pb;
use a4a_server::security::{AuthPolicy, SecurityOptions, TlsMaterial, TokenSet};
use a4a_server::{RunningServer, ServerOptions};
use common::{Double, limits, model, obs};
use metrics_exporter_prometheus::PrometheusHandle;
use rcgen::{BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair};
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio_rustls::rustls;
use tonic::Code;

const PREDICT_TOKEN: &str = "predict-AAAAAAAAAAAAAAAAAAAAAAAA";
const ADMIN_TOKEN: &str = "admin-BBBBBBBBBBBBBBBBBBBBBBBBBBBB";
const UNKNOWN_TOKEN: &str = "predict-CCCCCCCCCCCCCCCCCCCCCCCC";

/// A certificate authority made for one test.
struct Pki {
    ca_pem: String,
    issuer: Issuer<'static, KeyPair>,
}

/// A certificate with its key, PEM.
struct Leaf {
    cert: String,
    key: String,
}

impl Pki {
    fn new(name: &str) -> Pki {
        let key = KeyPair::generate().unwrap();
        let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
        params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        params.distinguished_name.push(DnType::CommonName, name);
        let ca = params.self_signed(&key).unwrap();
        Pki { ca_pem: ca.pem(), issuer: Issuer::new(params, key) }
    }

    /// A server certificate for `localhost` and 127.0.0.1.
    fn server(&self) -> Leaf {
        self.leaf(&["localhost", "127.0.0.1"], ExtendedKeyUsagePurpose::ServerAuth)
    }

    /// A client certificate.
    fn client(&self) -> Leaf {
        self.leaf(&["robot-7"], ExtendedKeyUsagePurpose::ClientAuth)
    }

    fn leaf(&self, names: &[&str], usage: ExtendedKeyUsagePurpose) -> Leaf {
        let key = KeyPair::generate().unwrap();
        let mut params = CertificateParams::new(names.iter().map(|n| n.to_string()).collect::<Vec<_>>()).unwrap();
        params.extended_key_usages = vec![usage];
        let cert = params.signed_by(&key, &self.issuer).unwrap();
        Leaf { cert: cert.pem(), key: key.serialize_pem() }
    }

    /// Server TLS material signed by this CA; `client_ca` makes it mutual.
    fn server_tls(&self, client_ca: Option<&Pki>) -> Arc<TlsMaterial> {
        let leaf = self.server();
        let ca = client_ca.map(|p| p.ca_pem.clone().into_bytes());
        Arc::new(TlsMaterial::from_pem(leaf.cert.into_bytes(), leaf.key.into_bytes(), ca).unwrap())
    }

    /// Client options trusting this CA, for a server reached by IP.
    fn trust(&self) -> ConnectOptions {
        ConnectOptions::new().ca_certificate(self.ca_pem.clone()).domain_name("localhost")
    }
}

fn tokens(open_health: bool, open_reflection: bool) -> Arc<AuthPolicy> {
    let text = format!("# test tokens\npredict {PREDICT_TOKEN}\nadmin {ADMIN_TOKEN}\n");
    let set = TokenSet::parse(&text, Path::new("tokens.txt")).unwrap();
    Arc::new(AuthPolicy::new(set, open_health, open_reflection).unwrap())
}

async fn start(security: SecurityOptions) -> RunningServer {
    let options = ServerOptions { addr: "127.0.0.1:0".parse().unwrap(), security, ..Default::default() };
    let models = vec![model("double", Arc::new(Double::action()), limits(4, 0, 16))];
    a4a_server::start(models, options).await.expect("server starts")
}

/// The process-wide recorder (installable once), shared by every test of this binary.
fn recorder() -> PrometheusHandle {
    static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();
    HANDLE.get_or_init(|| a4a_server::metrics::install().expect("recorder installs")).clone()
}

/// The value of the `a4a_auth_refused_total` series of `reason` in a scrape (0 when absent).
fn refused(scrape: &str, reason: &str) -> f64 {
    let series = format!("a4a_auth_refused_total{{reason=\"{reason}\"}} ");
    scrape.lines().find_map(|l| l.strip_prefix(&series)).map_or(0.0, |v| v.trim().parse().unwrap())
}

fn code<T: std::fmt::Debug>(r: Result<T, a4a_client::ClientError>) -> Option<Code> {
    r.err().and_then(|e| e.code())
}

/// Whether a client with `options` can list the models of the server at `addr` (any failure,
/// at connect time or at the first call, counts as refused).
async fn can_list(addr: std::net::SocketAddr, options: &ConnectOptions) -> bool {
    match Client::connect_with(format!("https://{addr}"), options).await {
        Ok(client) => client.list_models().await.is_ok(),
        Err(_) => false,
    }
}

#[tokio::test]
async fn tls_round_trip() {
    let pki = Pki::new("a4a test CA");
    let server = start(SecurityOptions { tls: Some(pki.server_tls(None)), auth: None }).await;
    let addr = server.local_addr();

    let client = Client::connect_with(format!("https://{addr}"), &pki.trust()).await.expect("TLS connects");
    let models = client.list_models().await.unwrap();
    assert_eq!(models.iter().map(|m| m.name.as_str()).collect::<Vec<_>>(), ["double"]);
    let chunk = client.predict("double", obs("over tls", 9, [1.0, 2.0, 3.0])).await.unwrap();
    assert_eq!((chunk.steps, chunk.dim), (common::CHUNK, common::ACTION_DIM));
    // A bare host:port with TLS settings means https.
    let bare = Client::connect_with(addr.to_string(), &pki.trust()).await.unwrap();
    assert!(bare.list_models().await.is_ok());

    // A client that trusts another CA, or speaks plaintext, gets nothing.
    assert!(!can_list(addr, &Pki::new("other CA").trust()).await);
    let plain = match Client::connect(format!("http://{addr}")).await {
        Ok(c) => c.list_models().await.is_ok(),
        Err(_) => false,
    };
    assert!(!plain, "a plaintext client was served by a TLS listener");
    // TLS settings with an http:// endpoint are a mistake, not a silent downgrade.
    let e = Client::connect_with(format!("http://{addr}"), &pki.trust()).await.unwrap_err();
    assert!(e.to_string().contains("need an https:// endpoint"), "{e}");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn mutual_tls_refuses_clients_without_a_trusted_certificate() {
    let pki = Pki::new("a4a test CA");
    let robots = Pki::new("robot CA");
    let server = start(SecurityOptions { tls: Some(pki.server_tls(Some(&robots))), auth: None }).await;
    let addr = server.local_addr();

    assert!(!can_list(addr, &pki.trust()).await, "served a client without a certificate");
    let stranger = Pki::new("stranger CA").client();
    assert!(!can_list(addr, &pki.trust().client_identity(stranger.cert, stranger.key)).await);
    let robot = robots.client();
    let options = pki.trust().client_identity(robot.cert, robot.key);
    assert!(can_list(addr, &options).await, "refused a client with a certificate of the client CA");

    // The blocking client takes the same options.
    let blocking = tokio::task::spawn_blocking(move || {
        let client = a4a_client::blocking::Client::connect_with(format!("https://{addr}"), &options).unwrap();
        client.model_info("double").map(|m| m.name)
    });
    assert_eq!(blocking.await.unwrap().unwrap(), "double");
    server.shutdown().await.unwrap();
}

/// A unary call to `path`, which no generated client has (how a future admin RPC is reached).
async fn call_path(addr: std::net::SocketAddr, path: &'static str, token: Option<&str>) -> Result<(), tonic::Status> {
    let channel = common::channel(addr).await;
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready().await.map_err(|e| tonic::Status::unavailable(e.to_string()))?;
    let mut request = tonic::Request::new(pb::ListModelsRequest {});
    if let Some(t) = token {
        request.metadata_mut().insert("authorization", format!("Bearer {t}").parse().unwrap());
    }
    let codec = tonic_prost::ProstCodec::<pb::ListModelsRequest, pb::ListModelsResponse>::default();
    grpc.unary(request, tonic::codegen::http::uri::PathAndQuery::from_static(path), codec).await.map(|_| ())
}

async fn health(addr: std::net::SocketAddr) -> Result<i32, tonic::Status> {
    let mut client = tonic_health::pb::health_client::HealthClient::new(common::channel(addr).await);
    let request = tonic_health::pb::HealthCheckRequest { service: String::new() };
    client.check(request).await.map(|r| r.into_inner().status)
}

async fn reflection(addr: std::net::SocketAddr) -> Result<Vec<String>, tonic::Status> {
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1::{ServerReflectionRequest, ServerReflectionResponse};
    let mut client = ServerReflectionClient::new(common::channel(addr).await);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut stream = client.server_reflection_info(tokio_stream::once(request)).await?.into_inner();
    let Some(ServerReflectionResponse { message_response: Some(MessageResponse::ListServicesResponse(list)), .. }) =
        stream.message().await?
    else {
        panic!("no service list");
    };
    Ok(list.service.into_iter().map(|s| s.name).collect())
}

#[tokio::test]
async fn calls_without_the_right_token_are_refused_and_counted() {
    let scrape = recorder();
    let before = scrape.render();
    let server = start(SecurityOptions { tls: None, auth: Some(tokens(false, false)) }).await;
    let addr = server.local_addr();
    let url = format!("http://{addr}");

    let anonymous = Client::connect(&url).await.unwrap();
    assert_eq!(code(anonymous.list_models().await), Some(Code::Unauthenticated));
    assert_eq!(code(anonymous.predict("double", obs("x", 1, [0.0; 3])).await), Some(Code::Unauthenticated));
    let stranger = Client::connect_with(&url, &ConnectOptions::new().bearer_token(UNKNOWN_TOKEN)).await.unwrap();
    let e = stranger.model_info("double").await.unwrap_err();
    assert_eq!(e.code(), Some(Code::Unauthenticated));
    assert!(!e.to_string().contains(UNKNOWN_TOKEN), "the status echoes the token: {e}");
    let mut basic = tonic::Request::new(pb::ListModelsRequest {});
    basic.metadata_mut().insert("authorization", "Basic cm9ib3Q6cm9ib3Q=".parse().unwrap());
    let e = anonymous.raw().list_models(basic).await.unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);

    // Health and reflection are closed unless opened.
    assert_eq!(health(addr).await.unwrap_err().code(), Code::Unauthenticated);
    assert_eq!(reflection(addr).await.unwrap_err().code(), Code::Unauthenticated);

    // A predict token may call every policy RPC, and nothing outside them.
    let robot = Client::connect_with(&url, &ConnectOptions::new().bearer_token(PREDICT_TOKEN)).await.unwrap();
    assert_eq!(robot.list_models().await.unwrap().len(), 1);
    let chunk = robot.predict("double", obs("authorized", 3, [1.0, 0.0, 0.0])).await.unwrap();
    assert_eq!(chunk.values.len(), common::CHUNK * common::ACTION_DIM);
    let events = robot.predict_stream("double", obs("stream", 3, [0.0; 3]), &Default::default()).await.unwrap();
    assert_eq!(events.collect().await.unwrap().chunk.steps, common::CHUNK);
    let admin_rpc = "/a4a.v1.AdminService/Reload";
    let e = call_path(addr, admin_rpc, Some(PREDICT_TOKEN)).await.unwrap_err();
    assert_eq!(e.code(), Code::PermissionDenied, "{e:?}");
    assert!(e.message().contains("\"admin\""), "{e:?}");
    // An admin token passes the check; the path itself does not exist.
    assert_eq!(call_path(addr, admin_rpc, Some(ADMIN_TOKEN)).await.unwrap_err().code(), Code::Unimplemented);
    let admin = Client::connect_with(&url, &ConnectOptions::new().bearer_token(ADMIN_TOKEN)).await.unwrap();
    assert!(admin.model_info("double").await.is_ok());

    // Other tests of this binary refuse calls concurrently: the counts only grow by at least ours.
    let after = scrape.render();
    let grew = |reason: &str| refused(&after, reason) - refused(&before, reason);
    assert!(grew("missing") >= 4.0, "missing: {}", grew("missing"));
    assert!(grew("unknown") >= 1.0);
    assert!(grew("malformed") >= 1.0);
    assert!(grew("scope") >= 1.0);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn health_and_reflection_open_when_configured() {
    let server = start(SecurityOptions { tls: None, auth: Some(tokens(true, false)) }).await;
    let addr = server.local_addr();
    common::wait_serving(addr, "").await;
    assert_eq!(health(addr).await.unwrap(), tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
    assert_eq!(reflection(addr).await.unwrap_err().code(), Code::Unauthenticated);
    let anonymous = Client::connect(format!("http://{addr}")).await.unwrap();
    assert_eq!(code(anonymous.list_models().await), Some(Code::Unauthenticated));
    server.shutdown().await.unwrap();

    let server = start(SecurityOptions { tls: None, auth: Some(tokens(false, true)) }).await;
    let addr = server.local_addr();
    let services = reflection(addr).await.unwrap();
    assert!(services.iter().any(|s| s == "a4a.v1.PolicyService"), "{services:?}");
    assert_eq!(health(addr).await.unwrap_err().code(), Code::Unauthenticated);
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn tokens_and_tls_together() {
    let pki = Pki::new("a4a test CA");
    let server = start(SecurityOptions { tls: Some(pki.server_tls(None)), auth: Some(tokens(false, false)) }).await;
    let addr = server.local_addr();
    let url = format!("https://{addr}");
    let anonymous = Client::connect_with(&url, &pki.trust()).await.unwrap();
    assert_eq!(code(anonymous.list_models().await), Some(Code::Unauthenticated));
    let robot = Client::connect_with(&url, &pki.trust().bearer_token(PREDICT_TOKEN)).await.unwrap();
    assert!(robot.list_models().await.is_ok());
    server.shutdown().await.unwrap();
}

/// Sends one HTTP/1.1 request and returns the whole answer (empty when the peer hung up).
async fn http<IO: AsyncRead + AsyncWrite + Unpin>(mut io: IO, method: &str, path: &str) -> String {
    let request = format!("{method} {path} HTTP/1.1\r\nhost: localhost\r\nconnection: close\r\n\r\n");
    if io.write_all(request.as_bytes()).await.is_err() {
        return String::new();
    }
    let mut answer = Vec::new();
    let _ = tokio::time::timeout(common::PATIENCE, io.read_to_end(&mut answer)).await;
    String::from_utf8_lossy(&answer).into_owned()
}

async fn plain_http(addr: std::net::SocketAddr, method: &str, path: &str) -> String {
    http(tokio::net::TcpStream::connect(addr).await.unwrap(), method, path).await
}

async fn tls_http(addr: std::net::SocketAddr, pki: &Pki, identity: Option<Leaf>, path: &str) -> String {
    use rustls::pki_types::pem::PemObject;
    use rustls::pki_types::{CertificateDer, PrivateKeyDer, ServerName};
    let mut roots = rustls::RootCertStore::empty();
    roots.add(CertificateDer::from_pem_slice(pki.ca_pem.as_bytes()).unwrap()).unwrap();
    // The provider is the one the server installed (TlsMaterial took this test's certificate).
    let provider = rustls::crypto::CryptoProvider::get_default().unwrap().clone();
    let builder = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(roots);
    let config = match identity {
        None => builder.with_no_client_auth(),
        Some(leaf) => builder
            .with_client_auth_cert(
                vec![CertificateDer::from_pem_slice(leaf.cert.as_bytes()).unwrap()],
                PrivateKeyDer::from_pem_slice(leaf.key.as_bytes()).unwrap(),
            )
            .unwrap(),
    };
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let connector = tokio_rustls::TlsConnector::from(Arc::new(config));
    match connector.connect(ServerName::try_from("localhost").unwrap(), tcp).await {
        Ok(stream) => http(stream, "GET", path).await,
        Err(_) => String::new(),
    }
}

fn status_line(answer: &str) -> &str {
    answer.lines().next().unwrap_or("")
}

#[tokio::test]
async fn metrics_listener_serves_get_metrics_only() {
    let handle = recorder();
    let listener = a4a_server::exporter::serve("127.0.0.1:0".parse().unwrap(), handle, None).await.unwrap();
    let addr = listener.local_addr();

    // One refused call, so the scrape has the series whatever else runs.
    let server = start(SecurityOptions { tls: None, auth: Some(tokens(false, false)) }).await;
    let anonymous = Client::connect(format!("http://{}", server.local_addr())).await.unwrap();
    assert_eq!(code(anonymous.list_models().await), Some(Code::Unauthenticated));
    server.shutdown().await.unwrap();

    let ok = plain_http(addr, "GET", "/metrics").await;
    assert_eq!(status_line(&ok), "HTTP/1.1 200 OK", "{ok}");
    assert!(ok.contains("content-type: text/plain; version=0.0.4"), "{ok}");
    assert!(refused(&ok.replace("\r\n", "\n"), "missing") >= 1.0, "{ok}");
    assert_eq!(status_line(&plain_http(addr, "GET", "/").await), "HTTP/1.1 404 Not Found");
    assert_eq!(status_line(&plain_http(addr, "GET", "/admin/../metrics/x").await), "HTTP/1.1 404 Not Found");
    let post = plain_http(addr, "POST", "/metrics").await;
    assert_eq!(status_line(&post), "HTTP/1.1 405 Method Not Allowed");
    assert!(post.contains("allow: GET"), "{post}");
    assert_eq!(status_line(&plain_http(addr, "DELETE", "/metrics").await), "HTTP/1.1 405 Method Not Allowed");
}

#[tokio::test]
async fn metrics_listener_speaks_tls_when_configured() {
    let pki = Pki::new("a4a test CA");
    let tls = pki.server_tls(None);
    let listener = a4a_server::exporter::serve("127.0.0.1:0".parse().unwrap(), recorder(), Some(&tls)).await.unwrap();
    let addr = listener.local_addr();
    let ok = tls_http(addr, &pki, None, "/metrics").await;
    assert_eq!(status_line(&ok), "HTTP/1.1 200 OK", "{ok}");
    assert_eq!(status_line(&tls_http(addr, &pki, None, "/x").await), "HTTP/1.1 404 Not Found");
    assert!(!plain_http(addr, "GET", "/metrics").await.starts_with("HTTP/1.1 200"), "served plaintext");
    assert!(tls_http(addr, &Pki::new("other CA"), None, "/metrics").await.is_empty());

    // With a client CA, scrapers need a certificate too.
    let scrapers = Pki::new("scraper CA");
    let mutual = pki.server_tls(Some(&scrapers));
    let listener =
        a4a_server::exporter::serve("127.0.0.1:0".parse().unwrap(), recorder(), Some(&mutual)).await.unwrap();
    let addr = listener.local_addr();
    assert!(!tls_http(addr, &pki, None, "/metrics").await.starts_with("HTTP/1.1 200"));
    let ok = tls_http(addr, &pki, Some(scrapers.client()), "/metrics").await;
    assert_eq!(status_line(&ok), "HTTP/1.1 200 OK", "{ok}");
}

#[tokio::test]
async fn get_model_names_the_checkpoint_directory_not_its_path() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/pi0/pi0_tiny").canonicalize().unwrap();
    assert!(dir.is_absolute());
    let plan = vec![a4a_server::config::PlannedModel {
        name: "pi0".into(),
        source: a4a_server::config::ModelSource::Dir(dir.clone()),
        device: "cpu".into(),
        batching: limits(1, 0, 4),
        tokenizer: None,
        unnorm_key: None,
        dtype: "f32".into(),
    }];
    let models = a4a_server::config::load(&plan, None).expect("pi0_tiny loads");
    let options = ServerOptions { addr: "127.0.0.1:0".parse().unwrap(), ..Default::default() };
    let server = a4a_server::start(models, options).await.unwrap();
    let client = Client::connect(format!("http://{}", server.local_addr())).await.unwrap();
    let info = client.model_info("pi0").await.unwrap();
    assert_eq!(info.source, "pi0_tiny");
    let parent = dir.parent().unwrap().to_string_lossy().into_owned();
    for m in client.list_models().await.unwrap() {
        assert!(!m.source.contains('/') && !m.source.contains(&parent), "{:?}", m.source);
    }
    server.shutdown().await.unwrap();
}

/// A scratch directory removed on drop.
struct Scratch(PathBuf);

impl Scratch {
    fn new(name: &str) -> Scratch {
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos();
        let dir = std::env::temp_dir().join(format!("a4a-test-{name}-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        Scratch(dir)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

#[cfg(target_os = "linux")]
#[test]
fn embedded_checkpoints_are_private_and_outlive_no_dead_server() {
    use std::os::unix::fs::PermissionsExt;
    let scratch = Scratch::new("embedded");
    // What a SIGKILLed server leaves: its directory, named with its (now unused) pid.
    let mut child = std::process::Command::new("true").spawn().unwrap();
    let dead_pid = child.id();
    child.wait().unwrap();
    let stale = scratch.0.join(format!("a4a-embedded-{dead_pid}-1766300000000000000"));
    std::fs::create_dir_all(stale.join("pi0_tiny")).unwrap();
    std::fs::write(stale.join("pi0_tiny/model.safetensors"), b"weights").unwrap();
    // A running server's directory (this process) and files that merely look alike stay.
    let live = scratch.0.join(format!("a4a-embedded-{}-1", std::process::id()));
    std::fs::create_dir(&live).unwrap();
    let other = scratch.0.join("a4a-embedded-notes");
    std::fs::create_dir(&other).unwrap();

    let embedded = a4a_server::embedded::Materialized::create_in(&scratch.0).unwrap();
    assert!(!stale.exists(), "the dead server's directory is still there");
    assert!(live.exists() && other.exists());
    let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode(embedded.root()), 0o700);
    for (_, dir) in &embedded.models {
        assert_eq!(mode(dir), 0o700);
        assert!(dir.starts_with(embedded.root()));
    }
    let root = embedded.root().to_path_buf();
    drop(embedded);
    assert!(!root.exists(), "removed on drop");
}

#[test]
fn security_flags_load_files_and_refuse_half_configurations() {
    use clap::Parser;
    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        serve: a4a_server::config::ServeArgs,
    }
    let parse =
        |argv: &[&str]| Cli::try_parse_from(std::iter::once("serve").chain(argv.iter().copied())).unwrap().serve;
    let scratch = Scratch::new("flags");
    let pki = Pki::new("a4a test CA");
    let leaf = pki.server();
    let (cert, key, ca, toks) =
        (scratch.0.join("cert.pem"), scratch.0.join("key.pem"), scratch.0.join("ca.pem"), scratch.0.join("tokens"));
    std::fs::write(&cert, &leaf.cert).unwrap();
    std::fs::write(&key, &leaf.key).unwrap();
    std::fs::write(&ca, &pki.ca_pem).unwrap();
    std::fs::write(&toks, format!("predict {PREDICT_TOKEN}\n")).unwrap();
    let s = |p: &PathBuf| p.to_str().unwrap().to_string();

    let args = parse(&["--tls-cert", &s(&cert), "--tls-key", &s(&key), "--tls-client-ca", &s(&ca)]);
    let security = args.security_options().unwrap();
    assert!(security.tls.as_ref().unwrap().is_mutual());
    assert!(security.auth.is_none());
    let args = parse(&["--auth-token-file", &s(&toks), "--auth-tokens", &format!("admin {ADMIN_TOKEN}")]);
    assert!(args.security_options().unwrap().auth.is_some());
    assert!(!format!("{args:?}").contains(ADMIN_TOKEN), "Debug prints the token");

    let err = |argv: &[&str]| parse(argv).security_options().unwrap_err().to_string();
    assert!(err(&["--tls-cert", &s(&cert)]).contains("go together"));
    assert!(err(&["--tls-client-ca", &s(&ca)]).contains("needs --tls-cert"));
    assert!(err(&["--auth-open-health"]).contains("need tokens"));
    // A key that belongs to another certificate, and files that are not PEM, name the file.
    let other_key = scratch.0.join("other.key");
    std::fs::write(&other_key, pki.server().key).unwrap();
    let e = err(&["--tls-cert", &s(&cert), "--tls-key", &s(&other_key)]);
    assert!(e.starts_with(&s(&other_key)), "{e}");
    let e = err(&["--tls-cert", &s(&toks), "--tls-key", &s(&key)]);
    assert!(e.starts_with(&s(&toks)), "{e}");
    let missing = scratch.0.join("missing.pem");
    assert!(err(&["--auth-token-file", &s(&missing)]).starts_with(&s(&missing)));
}
