//! The bridge's TLS material: the CA, its own certificate and key, and the name of the one
//! peer it accepts, read and checked before Zenoh starts, and handed to Zenoh as the settings
//! of a mutually authenticated TLS link (or, with `--insecure`, of plain TCP).
//!
//! # What Zenoh checks, and what this module adds
//!
//! Zenoh's TLS link (rustls, TLS 1.3 with `enable_mtls`) refuses, in the handshake, a peer
//! without a certificate, with one that does not chain to `--tls-ca`, or one that is expired
//! or not yet valid. It cannot pin one identity among the certificates of that CA; Zenoh's
//! access control can, by the certificate's subject common name (the first CN attribute, the
//! only identity Zenoh's TLS link exposes), so [`zenoh_settings`] makes every message to or
//! from a peer whose CN is not `--tls-peer-name` denied (`access_control`, default deny), and
//! limits the bridge to one session (`transport/unicast/max_sessions = 1`).
//!
//! The files are read here once, bounded and checked (a regular file, at most
//! [`MAX_PEM_BYTES`], a private key not readable by group or others, the key belongs to the
//! certificate, the certificate chains to the CA and is valid now), and Zenoh gets those exact
//! bytes inline (`*_base64`), never the paths: what was checked is what is used.

use std::fmt;
use std::fs::File;
use std::io::{self, Read};
use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
use std::path::{Path, PathBuf};
use std::time::Duration;

use base64::Engine;
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer, UnixTime};

/// Largest certificate or key file accepted. A CA bundle of a few dozen certificates is
/// ~100 KB; a file larger than this is a mistake (a log, an image), not a PEM file.
pub const MAX_PEM_BYTES: u64 = 1 << 20;

/// A warning (not an error) when the bridge's own certificate ends within this.
pub const EXPIRY_WARNING: Duration = Duration::from_secs(30 * 86_400);

/// Longest `--tls-peer-name` (the X.509 upper bound of a common name).
pub const MAX_NAME_LEN: usize = 64;

/// The signatures a chain may use: those rustls (ring) verifies in Zenoh's handshake.
const SIGNATURE_ALGORITHMS: &[&dyn rustls::pki_types::SignatureVerificationAlgorithm] = &[
    webpki::ring::ECDSA_P256_SHA256,
    webpki::ring::ECDSA_P256_SHA384,
    webpki::ring::ECDSA_P384_SHA256,
    webpki::ring::ECDSA_P384_SHA384,
    webpki::ring::ED25519,
    webpki::ring::RSA_PKCS1_2048_8192_SHA256,
    webpki::ring::RSA_PKCS1_2048_8192_SHA384,
    webpki::ring::RSA_PKCS1_2048_8192_SHA512,
    webpki::ring::RSA_PSS_2048_8192_SHA256_LEGACY_KEY,
    webpki::ring::RSA_PSS_2048_8192_SHA384_LEGACY_KEY,
    webpki::ring::RSA_PSS_2048_8192_SHA512_LEGACY_KEY,
];

/// Why the TLS material cannot be used. Every variant names the option it came from.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    #[error("{option} {}: {source}", path.display())]
    Io { option: &'static str, path: PathBuf, source: io::Error },
    #[error("{option} {}: is a {kind}, not a regular file (give the PEM file itself)", path.display())]
    NotAFile { option: &'static str, path: PathBuf, kind: &'static str },
    #[error("{option} {}: {size} bytes, more than the {MAX_PEM_BYTES} a PEM file of certificates or a key can need", path.display())]
    TooLarge { option: &'static str, path: PathBuf, size: u64 },
    #[error("{option} {}: readable by group or others (mode {mode:04o}); a private key must be 0600 and owned by the bridge's user (chmod 600 {})", path.display(), path.display())]
    KeyPermissions { option: &'static str, path: PathBuf, mode: u32 },
    #[error("{option} {}: {what}", path.display())]
    Invalid { option: &'static str, path: PathBuf, what: String },
    #[error("--tls-peer-name: {0}")]
    PeerName(String),
}

fn invalid(option: &'static str, path: &Path, what: impl Into<String>) -> TlsError {
    TlsError::Invalid { option, path: path.to_path_buf(), what: what.into() }
}

/// Where the material is (the four `--tls-*` options).
#[derive(Debug, Clone)]
pub struct TlsPaths {
    pub ca: PathBuf,
    pub cert: PathBuf,
    pub key: PathBuf,
    pub peer_name: String,
}

/// What the bridge's own certificate is used for: the usages it must allow.
#[derive(Debug, Clone, Copy)]
pub struct Uses {
    pub listen: bool,
    pub connect: bool,
}

/// How much of the bridge's own certificate is checked. `Full` always, except for the tests'
/// rogue peers, which must be able to present an expired or a foreign certificate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OwnChecks {
    Full,
    /// Key and certificate are parsed and must match; chain and validity are not checked.
    SkipChainAndValidity,
}

/// A certificate as the operator needs to recognise it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CertInfo {
    /// The subject's first common name: the identity the peer pins.
    pub common_name: Option<String>,
    /// Seconds since the Unix epoch.
    pub not_after_unix: i64,
    /// SHA-256 of the DER certificate, as `AA:BB:...` (what `openssl x509 -fingerprint
    /// -sha256` prints).
    pub sha256: String,
}

/// The checked material, as it will be handed to Zenoh.
pub struct TlsMaterial {
    ca_pem: Vec<u8>,
    cert_pem: Vec<u8>,
    key_pem: Vec<u8>,
    /// Trust anchors in the CA file.
    pub anchors: usize,
    pub own: CertInfo,
    pub peer_name: String,
    /// Things the operator should know (own certificate ends soon, own CN is the peer's).
    pub warnings: Vec<String>,
}

impl fmt::Debug for TlsMaterial {
    // never the key
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TlsMaterial").field("anchors", &self.anchors).field("own", &self.own).field("peer_name", &self.peer_name).finish()
    }
}

/// Reads a PEM file named by `option`: a regular file of at most [`MAX_PEM_BYTES`]; with
/// `private`, not readable by group or others. Never blocks: a FIFO is opened non-blocking
/// and refused, a device is refused before any read.
pub fn read_pem_file(option: &'static str, path: &Path, private: bool) -> Result<Vec<u8>, TlsError> {
    let io_err = |source| TlsError::Io { option, path: path.to_path_buf(), source };
    if path.as_os_str().is_empty() {
        return Err(invalid(option, path, "empty path"));
    }
    let f = File::options().read(true).custom_flags(libc::O_NONBLOCK | libc::O_NOCTTY).open(path).map_err(io_err)?;
    let md = f.metadata().map_err(io_err)?;
    if !md.file_type().is_file() {
        return Err(TlsError::NotAFile { option, path: path.to_path_buf(), kind: runtime::files::file_kind(&md.file_type()) });
    }
    if md.len() > MAX_PEM_BYTES {
        return Err(TlsError::TooLarge { option, path: path.to_path_buf(), size: md.len() });
    }
    if private && md.mode() & 0o077 != 0 {
        return Err(TlsError::KeyPermissions { option, path: path.to_path_buf(), mode: md.mode() & 0o7777 });
    }
    let mut bytes = Vec::with_capacity(md.len() as usize);
    // bounded even if the file grows (or is a /proc file whose size reads 0)
    f.take(MAX_PEM_BYTES + 1).read_to_end(&mut bytes).map_err(io_err)?;
    if bytes.len() as u64 > MAX_PEM_BYTES {
        return Err(TlsError::TooLarge { option, path: path.to_path_buf(), size: bytes.len() as u64 });
    }
    if bytes.is_empty() {
        return Err(invalid(option, path, "empty file"));
    }
    Ok(bytes)
}

/// The certificates of a PEM file (at least one).
fn certificates(option: &'static str, path: &Path, pem: &[u8]) -> Result<Vec<CertificateDer<'static>>, TlsError> {
    let certs = CertificateDer::pem_slice_iter(pem)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| invalid(option, path, format!("not a PEM certificate file: {e}")))?;
    if certs.is_empty() {
        return Err(invalid(option, path, "no CERTIFICATE block in it"));
    }
    Ok(certs)
}

/// SHA-256 fingerprint of a DER certificate, `AA:BB:...`.
pub fn sha256_fingerprint(der: &[u8]) -> String {
    let d = ring::digest::digest(&ring::digest::SHA256, der);
    d.as_ref().iter().map(|b| format!("{b:02X}")).collect::<Vec<_>>().join(":")
}

/// Subject CN, validity end and fingerprint of a DER certificate.
pub fn inspect(der: &[u8]) -> Result<(CertInfo, Vec<u8>), String> {
    let (_, cert) = x509_parser::parse_x509_certificate(der).map_err(|e| format!("not an X.509 certificate: {e}"))?;
    let common_name = cert.subject().iter_common_name().next().and_then(|cn| cn.as_str().ok()).map(str::to_string);
    let info = CertInfo { common_name, not_after_unix: cert.validity().not_after.timestamp(), sha256: sha256_fingerprint(der) };
    Ok((info, cert.public_key().raw.to_vec()))
}

/// A Unix time as `YYYY-MM-DD HH:MM:SS UTC`.
pub fn utc(unix: i64) -> String {
    match time::OffsetDateTime::from_unix_timestamp(unix) {
        Ok(t) => format!("{:04}-{:02}-{:02} {:02}:{:02}:{:02} UTC", t.year(), t.month() as u8, t.day(), t.hour(), t.minute(), t.second()),
        Err(_) => format!("{unix} s after the Unix epoch"),
    }
}

/// Checks a peer name: what `--tls-peer-name` may be (the CN the peer's certificate must have).
pub fn check_peer_name(name: &str) -> Result<(), TlsError> {
    if name.is_empty() {
        return Err(TlsError::PeerName("empty: give the common name of the other bridge's certificate".into()));
    }
    if name.len() > MAX_NAME_LEN {
        return Err(TlsError::PeerName(format!("{} bytes, a certificate's common name has at most {MAX_NAME_LEN}", name.len())));
    }
    if name.chars().any(|c| c.is_control()) || name.trim() != name {
        return Err(TlsError::PeerName(format!("{name:?}: no control characters, no leading or trailing spaces")));
    }
    Ok(())
}

/// Reads and checks the material. `now` is the wall-clock time the validity is judged at.
pub fn load(paths: &TlsPaths, uses: Uses, checks: OwnChecks, now: std::time::SystemTime) -> Result<TlsMaterial, TlsError> {
    check_peer_name(&paths.peer_name)?;
    let ca_pem = read_pem_file("--tls-ca", &paths.ca, false)?;
    let cert_pem = read_pem_file("--tls-cert", &paths.cert, false)?;
    let key_pem = read_pem_file("--tls-key", &paths.key, true)?;

    let ca_certs = certificates("--tls-ca", &paths.ca, &ca_pem)?;
    let anchors = ca_certs
        .iter()
        .map(|c| webpki::anchor_from_trusted_cert(c).map(|a| a.to_owned()))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| invalid("--tls-ca", &paths.ca, format!("a certificate in it cannot be a trust anchor: {e}")))?;

    let chain = certificates("--tls-cert", &paths.cert, &cert_pem)?;
    let (own, own_spki) = inspect(&chain[0]).map_err(|e| invalid("--tls-cert", &paths.cert, e))?;
    if own.common_name.as_deref().is_none_or(str::is_empty) {
        return Err(invalid("--tls-cert", &paths.cert, "has no subject common name, and the peer identifies this bridge by it (make it with `bridge gen-certs`)"));
    }

    let key = PrivateKeyDer::from_pem_slice(&key_pem).map_err(|e| {
        invalid("--tls-key", &paths.key, format!("no unencrypted private key (PKCS#8, PKCS#1 or SEC1 PEM) in it: {e}"))
    })?;
    let signing = rustls::crypto::ring::sign::any_supported_type(&key).map_err(|e| invalid("--tls-key", &paths.key, format!("unusable key: {e}")))?;
    match signing.public_key() {
        Some(spki) if spki.as_ref() == own_spki.as_slice() => {}
        Some(_) => {
            return Err(invalid("--tls-key", &paths.key, format!("is not the key of --tls-cert {} (its public key differs)", paths.cert.display())));
        }
        None => return Err(invalid("--tls-key", &paths.key, "its public key cannot be derived to compare with --tls-cert")),
    }

    let since_epoch = now.duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
    if checks == OwnChecks::Full {
        let ee = webpki::EndEntityCert::try_from(&chain[0]).map_err(|e| invalid("--tls-cert", &paths.cert, format!("not a usable certificate: {e}")))?;
        let algs = SIGNATURE_ALGORITHMS;
        let mut usages = Vec::new();
        if uses.listen {
            usages.push(("TLS server (--listen)", webpki::KeyUsage::server_auth()));
        }
        if uses.connect {
            usages.push(("TLS client (--connect)", webpki::KeyUsage::client_auth()));
        }
        for (what, usage) in usages {
            ee.verify_for_usage(algs, &anchors, &chain[1..], UnixTime::since_unix_epoch(since_epoch), usage, None, None).map_err(|e| {
                let why = match e {
                    webpki::Error::CertExpired { .. } => format!("expired on {} (renew it: deploy/two-host/README.md, *Rotation*)", utc(own.not_after_unix)),
                    webpki::Error::CertNotValidYet { .. } => "not valid yet (is this host's clock right?)".to_string(),
                    webpki::Error::UnknownIssuer => format!("not signed by (a CA in) --tls-ca {}", paths.ca.display()),
                    webpki::Error::RequiredEkuNotFoundContext(_) => format!("not allowed for use as a {what}"),
                    other => format!("does not verify against --tls-ca {}: {other}", paths.ca.display()),
                };
                invalid("--tls-cert", &paths.cert, why)
            })?;
        }
    }

    let mut warnings = Vec::new();
    let left = own.not_after_unix - since_epoch.as_secs() as i64;
    if checks == OwnChecks::Full && left < EXPIRY_WARNING.as_secs() as i64 {
        warnings.push(format!("--tls-cert {} expires on {} (in {} days): renew it (deploy/two-host/README.md, *Rotation*)", paths.cert.display(), utc(own.not_after_unix), left / 86_400));
    }
    if own.common_name.as_deref() == Some(paths.peer_name.as_str()) {
        warnings.push(format!(
            "--tls-peer-name {:?} is this bridge's own common name: both hosts share one identity, so either key can stand in for the other host",
            paths.peer_name
        ));
    }
    Ok(TlsMaterial { ca_pem, cert_pem, key_pem, anchors: anchors.len(), own, peer_name: paths.peer_name.clone(), warnings })
}

/// How the bridge's Zenoh link is secured.
pub enum Link<'a> {
    /// Mutually authenticated TLS, one peer named by its certificate's CN.
    Tls {
        material: &'a TlsMaterial,
        /// The key expressions the peer may use: `<key base>/**`.
        key_base: &'a str,
        /// Testing only: connect without presenting a certificate.
        no_client_certificate: bool,
    },
    /// Plain TCP: no encryption, no authentication (`--insecure`).
    Insecure,
}

/// The Zenoh configuration keys (and JSON5 values) that secure the link; they replace
/// whatever a `--zenoh-config` file said about the same keys.
pub fn zenoh_settings(link: &Link<'_>) -> Vec<(&'static str, String)> {
    let json = |v: serde_json::Value| v.to_string();
    let b64 = |bytes: &[u8]| json(serde_json::Value::String(base64::engine::general_purpose::STANDARD.encode(bytes)));
    // One session: a second peer (even one with a valid certificate) is refused while one is
    // attached, and one link per session.
    let mut s: Vec<(&'static str, String)> = vec![("transport/unicast/max_sessions", "1".into()), ("transport/unicast/max_links", "1".into())];
    match link {
        Link::Insecure => s.push(("access_control", json(serde_json::json!({"enabled": false})))),
        Link::Tls { material: m, key_base, no_client_certificate } => {
            // the bytes that were checked, not the paths (which could change in between);
            // the path variants are cleared, Zenoh refuses to have both
            for (path_key, inline_key, bytes) in [
                ("transport/link/tls/root_ca_certificate", "transport/link/tls/root_ca_certificate_base64", &m.ca_pem),
                ("transport/link/tls/listen_certificate", "transport/link/tls/listen_certificate_base64", &m.cert_pem),
                ("transport/link/tls/listen_private_key", "transport/link/tls/listen_private_key_base64", &m.key_pem),
                ("transport/link/tls/connect_certificate", "transport/link/tls/connect_certificate_base64", &m.cert_pem),
                ("transport/link/tls/connect_private_key", "transport/link/tls/connect_private_key_base64", &m.key_pem),
            ] {
                s.push((path_key, "null".into()));
                s.push((inline_key, b64(bytes)));
            }
            s.push(("transport/link/tls/enable_mtls", (!no_client_certificate).to_string()));
            // The identity is the pinned CN (below), not the address: the listener's
            // certificate need not name the address it is reached at.
            s.push(("transport/link/tls/verify_name_on_connect", "false".into()));
            // a link whose peer certificate expires while it runs is closed then
            s.push(("transport/link/tls/close_link_on_expiration", "true".into()));
            s.push((
                "access_control",
                json(serde_json::json!({
                    "enabled": true,
                    "default_permission": "deny",
                    "rules": [{
                        "id": "loop",
                        "messages": ["put", "declare_subscriber", "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
                        "flows": ["ingress", "egress"],
                        "key_exprs": [format!("{key_base}/**")],
                        "permission": "allow",
                    }],
                    "subjects": [{"id": "peer", "cert_common_names": [m.peer_name], "link_protocols": ["tls"]}],
                    "policies": [{"id": "peer-loop", "rules": ["loop"], "subjects": ["peer"]}],
                })),
            ));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::certs::{self, Ca, Validity};
    use crate::local::Side;
    use std::os::unix::fs::PermissionsExt;
    use std::time::SystemTime;

    /// A scratch directory with a CA and the two bridges' certificates of loop "t".
    struct Dir(PathBuf);

    impl Dir {
        fn new(tag: &str) -> Dir {
            let p = std::env::temp_dir().join(format!("bridge-tls-{tag}-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&p);
            certs::generate(&certs::Request { out: p.clone(), name: "t".into(), days: 20, ca_days: 30, ca: None }).unwrap();
            Dir(p)
        }
        fn p(&self, f: &str) -> PathBuf {
            self.0.join(f)
        }
        fn paths(&self, side: &str) -> TlsPaths {
            let other = if side == "plant-side" { "controller-side" } else { "plant-side" };
            TlsPaths { ca: self.p("ca.pem"), cert: self.p(&format!("{side}.pem")), key: self.p(&format!("{side}.key")), peer_name: format!("labmate-t-{other}") }
        }
        fn write(&self, f: &str, bytes: &[u8], mode: u32) -> PathBuf {
            let p = self.p(f);
            certs::write_new(&p, bytes, mode).unwrap();
            p
        }
    }

    impl Drop for Dir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    const BOTH: Uses = Uses { listen: true, connect: true };

    fn err(paths: &TlsPaths) -> String {
        load(paths, BOTH, OwnChecks::Full, SystemTime::now()).unwrap_err().to_string()
    }

    #[test]
    fn gen_certs_material_loads_with_its_names_and_modes() {
        let d = Dir::new("ok");
        let m = load(&d.paths("plant-side"), BOTH, OwnChecks::Full, SystemTime::now()).unwrap();
        assert_eq!(m.own.common_name.as_deref(), Some("labmate-t-plant-side"));
        assert_eq!(m.peer_name, "labmate-t-controller-side");
        assert_eq!(m.anchors, 1);
        assert!(m.warnings.iter().any(|w| w.contains("expires")), "20 days of validity is within the warning: {:?}", m.warnings);
        assert_eq!(m.own.sha256.len(), 32 * 3 - 1);
        for (f, mode) in [("ca.key", 0o600), ("plant-side.key", 0o600), ("controller-side.key", 0o600), ("ca.pem", 0o644)] {
            let got = std::fs::metadata(d.p(f)).unwrap().permissions().mode() & 0o777;
            // the umask can only take bits away
            assert_eq!(got & !mode, 0, "{f}: {got:o}");
            if mode == 0o600 {
                assert_eq!(got, 0o600, "{f}");
            }
        }
    }

    #[test]
    fn gen_certs_never_overwrites() {
        let d = Dir::new("again");
        let before = std::fs::read(d.p("ca.key")).unwrap();
        let e = certs::generate(&certs::Request { out: d.0.clone(), name: "t".into(), days: 30, ca_days: 30, ca: None }).unwrap_err();
        assert!(matches!(e, certs::CertError::Exists(_)), "{e}");
        assert_eq!(std::fs::read(d.p("ca.key")).unwrap(), before);
    }

    #[test]
    fn bad_files_are_refused_naming_the_option() {
        let d = Dir::new("bad");
        let mut p = d.paths("plant-side");
        // missing
        p.ca = d.p("nope.pem");
        assert!(err(&p).starts_with("--tls-ca ") && err(&p).contains("No such file"), "{}", err(&p));
        // a device and a directory
        p.ca = "/dev/zero".into();
        assert!(err(&p).contains("--tls-ca /dev/zero: is a character device"), "{}", err(&p));
        p.ca = d.0.clone();
        assert!(err(&p).contains("is a directory"), "{}", err(&p));
        // a FIFO: refused at once, not read (which would block)
        let fifo = d.p("fifo");
        testkit::mkfifo(&fifo);
        p.ca = fifo;
        let t0 = std::time::Instant::now();
        assert!(err(&p).contains("is a FIFO"), "{}", err(&p));
        assert!(t0.elapsed() < Duration::from_secs(1));
        // huge
        p.ca = d.write("huge.pem", &vec![b'A'; MAX_PEM_BYTES as usize + 1], 0o644);
        assert!(err(&p).contains("more than the"), "{}", err(&p));
        // not PEM, and PEM without a certificate
        p.ca = d.write("text.pem", b"hello\n", 0o644);
        assert!(err(&p).contains("--tls-ca") && err(&p).contains("no CERTIFICATE"), "{}", err(&p));
        p.ca = d.p("ca.pem");
        // a key readable by others
        p.key = d.write("open.key", &std::fs::read(d.p("plant-side.key")).unwrap(), 0o600);
        std::fs::set_permissions(&p.key, std::fs::Permissions::from_mode(0o640)).unwrap();
        assert!(err(&p).contains("--tls-key") && err(&p).contains("mode 0640") && err(&p).contains("chmod 600"), "{}", err(&p));
        // the other bridge's key
        p.key = d.p("controller-side.key");
        assert!(err(&p).contains("--tls-key") && err(&p).contains("is not the key of --tls-cert"), "{}", err(&p));
        // a certificate as the key
        p.key = d.write("cert-as.key", &std::fs::read(d.p("plant-side.pem")).unwrap(), 0o600);
        assert!(err(&p).contains("--tls-key") && err(&p).contains("no unencrypted private key"), "{}", err(&p));
        p.key = d.p("plant-side.key");
        // the peer name
        p.peer_name = String::new();
        assert!(err(&p).starts_with("--tls-peer-name: empty"), "{}", err(&p));
        p.peer_name = "x".repeat(65);
        assert!(err(&p).starts_with("--tls-peer-name: 65 bytes"), "{}", err(&p));
    }

    #[test]
    fn a_ca_for_gen_certs_must_be_a_ca_and_its_key_the_certificates() {
        let d = Dir::new("caload");
        assert!(Ca::load(&d.p("ca.pem"), &d.p("ca.key")).is_ok());
        let err = |cert: &str, key: &str| Ca::load(&d.p(cert), &d.p(key)).err().map(|e| e.to_string()).unwrap_or_default();
        let wrong_key = err("ca.pem", "plant-side.key");
        assert!(wrong_key.starts_with("--ca-key: ") && wrong_key.contains("is not the key of --ca-cert"), "{wrong_key}");
        let not_a_ca = err("plant-side.pem", "plant-side.key");
        assert!(not_a_ca.starts_with("--ca-cert: ") && not_a_ca.contains("is not a CA certificate"), "{not_a_ca}");
    }

    #[test]
    fn own_certificates_that_the_peer_would_refuse_are_refused() {
        let d = Dir::new("own");
        let cn = certs::common_name("t", Side::PlantSide);
        let long_ago = Validity { not_before: rcgen::date_time_ymd(2001, 1, 1), not_after: rcgen::date_time_ymd(2002, 1, 1) };
        // expired, signed by the right CA
        let ca = Ca::load(&d.p("ca.pem"), &d.p("ca.key")).unwrap();
        let old = ca.issue(&cn, long_ago).unwrap();
        let mut p = d.paths("plant-side");
        p.cert = d.write("old.pem", old.cert_pem.as_bytes(), 0o644);
        p.key = d.write("old.key", old.key_pem.as_bytes(), 0o600);
        assert!(err(&p).contains("--tls-cert") && err(&p).contains("expired on 2002-01-01"), "{}", err(&p));
        // ...which the tests' rogue may present anyway
        assert!(load(&p, BOTH, OwnChecks::SkipChainAndValidity, SystemTime::now()).is_ok());
        // from another CA, and self-signed
        let other = Ca::new("someone-else", Validity::days_from_now(30)).unwrap().issue(&cn, Validity::days_from_now(30)).unwrap();
        p.cert = d.write("other.pem", other.cert_pem.as_bytes(), 0o644);
        p.key = d.write("other.key", other.key_pem.as_bytes(), 0o600);
        assert!(err(&p).contains("not signed by (a CA in) --tls-ca"), "{}", err(&p));
        let selfs = certs::self_signed(&cn, Validity::days_from_now(30)).unwrap();
        p.cert = d.write("self.pem", selfs.cert_pem.as_bytes(), 0o644);
        p.key = d.write("self.key", selfs.key_pem.as_bytes(), 0o600);
        assert!(err(&p).contains("not signed by (a CA in) --tls-ca"), "{}", err(&p));
        // a CA bundle (old and new CA during a CA rotation) accepts either
        let mut bundle = std::fs::read(d.p("ca.pem")).unwrap();
        bundle.extend_from_slice(selfs.cert_pem.as_bytes());
        p.ca = d.write("bundle.pem", &bundle, 0o644);
        let m = load(&p, BOTH, OwnChecks::Full, SystemTime::now()).unwrap();
        assert_eq!(m.anchors, 2);
    }

    #[test]
    fn the_zenoh_settings_pin_the_peer_and_one_session_and_zenoh_takes_them() {
        let d = Dir::new("zenoh");
        let m = load(&d.paths("controller-side"), BOTH, OwnChecks::Full, SystemTime::now()).unwrap();
        for link in [Link::Tls { material: &m, key_base: "labmate/x", no_client_certificate: false }, Link::Insecure] {
            let set = zenoh_settings(&link);
            let get = |k: &str| set.iter().find(|(key, _)| *key == k).map(|(_, v)| v.clone());
            assert_eq!(get("transport/unicast/max_sessions").as_deref(), Some("1"));
            // a configuration file that named certificate files of its own
            let mut c = zenoh::Config::default();
            c.insert_json5("transport/link/tls/root_ca_certificate", "\"/etc/other-ca.pem\"").unwrap();
            for (k, v) in &set {
                c.insert_json5(k, v).unwrap_or_else(|e| panic!("{k}: {e}"));
            }
            let acl = c.get_json("access_control").unwrap();
            match link {
                Link::Tls { .. } => {
                    assert!(acl.contains("\"default_permission\":\"deny\"") && acl.contains("labmate-t-plant-side") && acl.contains("labmate/x/**"), "{acl}");
                    assert_eq!(get("transport/link/tls/enable_mtls").as_deref(), Some("true"));
                    assert_eq!(c.get_json("transport/link/tls/root_ca_certificate").unwrap(), "null");
                }
                Link::Insecure => assert!(acl.contains("\"enabled\":false"), "{acl}"),
            }
        }
    }
}
