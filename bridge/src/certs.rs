//! `bridge gen-certs`: a private CA for one loop and the two bridges' certificates, made
//! in-process (rcgen, ECDSA P-256), so no `openssl` recipe is needed and the tests make theirs
//! the same way.
//!
//! A CA per loop is the point: the CA then vouches for exactly two certificates, and the
//! common names (`labmate-<name>-plant-side`, `labmate-<name>-controller-side`, see
//! [`common_name`]) tell the two apart; each bridge pins the other's (`--tls-peer-name`).
//! The names are single labels, not DNS names, so no public CA issues a certificate for them.

use std::io::Write;
use std::os::unix::fs::{DirBuilderExt, OpenOptionsExt};
use std::path::{Path, PathBuf};
use std::time::Duration;

use rcgen::{BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair, KeyUsagePurpose};
use time::OffsetDateTime;

use crate::local::Side;

/// Why no certificates were made. Every variant names the option or file concerned.
#[derive(Debug, thiserror::Error)]
pub enum CertError {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: exists already; gen-certs never overwrites (give a new --out, e.g. for a rotation)", .0.display())]
    Exists(PathBuf),
    #[error("--out {}: not a directory", .0.display())]
    NotADirectory(PathBuf),
    #[error("{option}: {what}")]
    Bad { option: &'static str, what: String },
    /// A certificate or key file that could not be read (the message names its option).
    #[error("{0}")]
    Unreadable(String),
    #[error("making the certificate {what}: {source}")]
    Rcgen { what: String, source: rcgen::Error },
}

/// The common name gen-certs gives the bridge of `side` in loop `name`.
pub fn common_name(name: &str, side: Side) -> String {
    format!("labmate-{name}-{}", side.name())
}

/// When a certificate is valid.
#[derive(Debug, Clone, Copy)]
pub struct Validity {
    pub not_before: OffsetDateTime,
    pub not_after: OffsetDateTime,
}

impl Validity {
    /// From an hour ago (the two hosts' clocks may differ a little) for `days`.
    pub fn days_from_now(days: u32) -> Validity {
        let now = OffsetDateTime::now_utc();
        Validity { not_before: now - Duration::from_secs(3600), not_after: now + Duration::from_secs(u64::from(days) * 86_400) }
    }
}

/// A certificate and its private key, PEM.
pub struct Issued {
    pub cert_pem: String,
    pub key_pem: String,
}

/// A CA that can sign.
pub struct Ca {
    pub cert_pem: String,
    issuer: Issuer<'static, KeyPair>,
}

fn rcgen_err(what: impl Into<String>) -> impl FnOnce(rcgen::Error) -> CertError {
    let what = what.into();
    move |source| CertError::Rcgen { what, source }
}

fn params(common_name: &str, v: Validity) -> CertificateParams {
    let mut p = CertificateParams::default();
    p.distinguished_name = DistinguishedName::new();
    p.distinguished_name.push(DnType::CommonName, common_name);
    p.not_before = v.not_before;
    p.not_after = v.not_after;
    p
}

impl Ca {
    /// A new CA named `common_name`.
    pub fn new(common_name: &str, v: Validity) -> Result<Ca, CertError> {
        let key = KeyPair::generate().map_err(rcgen_err("CA key"))?;
        let mut p = params(common_name, v);
        // signs end certificates only: no intermediate CA below it
        p.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
        p.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign, KeyUsagePurpose::DigitalSignature];
        let cert = p.self_signed(&key).map_err(rcgen_err(format!("CA {common_name}")))?;
        Ok(Ca { cert_pem: cert.pem(), issuer: Issuer::new(p, key) })
    }

    /// An existing CA (rotation of the bridges' certificates under the same CA).
    pub fn load(cert_path: &Path, key_path: &Path) -> Result<Ca, CertError> {
        let cert_pem = String::from_utf8(crate::tls::read_pem_file("--ca-cert", cert_path, false).map_err(|e| CertError::Unreadable(e.to_string()))?)
            .map_err(|_| CertError::Bad { option: "--ca-cert", what: format!("{}: not text", cert_path.display()) })?;
        let key_pem = String::from_utf8(crate::tls::read_pem_file("--ca-key", key_path, true).map_err(|e| CertError::Unreadable(e.to_string()))?)
            .map_err(|_| CertError::Bad { option: "--ca-key", what: format!("{}: not text", key_path.display()) })?;
        let key = KeyPair::from_pem(&key_pem).map_err(|e| CertError::Bad { option: "--ca-key", what: format!("{}: {e}", key_path.display()) })?;
        // rcgen signs with any key under any certificate: the pair is checked here, or the
        // bridges would refuse (a wrong key) or trust (a non-CA) what this made
        let bad_cert = |what: String| CertError::Bad { option: "--ca-cert", what: format!("{}: {what}", cert_path.display()) };
        let der = rustls::pki_types::pem::PemObject::from_pem_slice(cert_pem.as_bytes())
            .map(|c: rustls::pki_types::CertificateDer<'static>| c.to_vec())
            .map_err(|e| bad_cert(format!("not a PEM certificate: {e}")))?;
        let (_, cert) = x509_parser::parse_x509_certificate(&der).map_err(|e| bad_cert(format!("not an X.509 certificate: {e}")))?;
        if !cert.is_ca() {
            return Err(bad_cert("is not a CA certificate (no basic constraint CA:TRUE): give the loop's ca.pem".into()));
        }
        if cert.key_usage().ok().flatten().is_some_and(|ku| !ku.value.key_cert_sign()) {
            return Err(bad_cert("may not sign certificates (its key usage lacks keyCertSign)".into()));
        }
        if cert.public_key().raw != rcgen::PublicKeyData::subject_public_key_info(&key).as_slice() {
            return Err(CertError::Bad { option: "--ca-key", what: format!("{}: is not the key of --ca-cert {} (its public key differs)", key_path.display(), cert_path.display()) });
        }
        let issuer = Issuer::from_ca_cert_pem(&cert_pem, key).map_err(|e| CertError::Bad { option: "--ca-cert", what: format!("{}: {e}", cert_path.display()) })?;
        Ok(Ca { cert_pem, issuer })
    }

    /// A bridge certificate (TLS server and client) for `common_name`, signed by this CA.
    pub fn issue(&self, common_name: &str, v: Validity) -> Result<Issued, CertError> {
        let key = KeyPair::generate().map_err(rcgen_err(format!("key of {common_name}")))?;
        let mut p = params(common_name, v);
        p.is_ca = IsCa::ExplicitNoCa;
        p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        p.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
        p.use_authority_key_identifier_extension = true;
        let cert = p.signed_by(&key, &self.issuer).map_err(rcgen_err(common_name))?;
        Ok(Issued { cert_pem: cert.pem(), key_pem: key.serialize_pem() })
    }
}

/// A self-signed bridge certificate (no CA vouches for it): what a stranger presents.
pub fn self_signed(common_name: &str, v: Validity) -> Result<Issued, CertError> {
    let key = KeyPair::generate().map_err(rcgen_err(format!("key of {common_name}")))?;
    let mut p = params(common_name, v);
    p.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
    let cert = p.self_signed(&key).map_err(rcgen_err(common_name))?;
    Ok(Issued { cert_pem: cert.pem(), key_pem: key.serialize_pem() })
}

/// What `bridge gen-certs` was asked for.
#[derive(Debug, Clone)]
pub struct Request {
    pub out: PathBuf,
    /// The loop's name (`--name` of both bridges).
    pub name: String,
    pub days: u32,
    pub ca_days: u32,
    /// Sign with this CA (certificate, key) instead of making a new one.
    pub ca: Option<(PathBuf, PathBuf)>,
}

/// One file written: path, mode.
pub type Written = Vec<(PathBuf, u32)>;

/// Makes the files of [`Request`]: `ca.pem` (and `ca.key` for a new CA), `plant-side.pem`,
/// `plant-side.key`, `controller-side.pem`, `controller-side.key` in `out` (created 0700).
/// Keys are 0600, certificates 0644. Nothing is written when any of them exists already.
pub fn generate(r: &Request) -> Result<Written, CertError> {
    if r.name.is_empty() || r.name.contains('/') || !r.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
        return Err(CertError::Bad { option: "--name", what: format!("{:?}: letters, digits, '-' and '_' only (it becomes part of the common names)", r.name) });
    }
    let longest = common_name(&r.name, Side::ControllerSide);
    if longest.len() > crate::tls::MAX_NAME_LEN {
        return Err(CertError::Bad { option: "--name", what: format!("{:?} makes the common name {longest:?}, longer than {}", r.name, crate::tls::MAX_NAME_LEN) });
    }
    if !(1..=3650).contains(&r.days) {
        return Err(CertError::Bad { option: "--days", what: format!("{} must be in 1..=3650", r.days) });
    }
    if !(1..=36_500).contains(&r.ca_days) {
        return Err(CertError::Bad { option: "--ca-days", what: format!("{} must be in 1..=36500", r.ca_days) });
    }
    let mut files: Vec<(&str, u32)> = vec![("ca.pem", 0o644)];
    if r.ca.is_none() {
        files.push(("ca.key", 0o600));
    }
    for side in [Side::PlantSide, Side::ControllerSide] {
        files.push((if side == Side::PlantSide { "plant-side.pem" } else { "controller-side.pem" }, 0o644));
        files.push((if side == Side::PlantSide { "plant-side.key" } else { "controller-side.key" }, 0o600));
    }
    // all checks, and the certificates made, before the first write: nothing that exists is
    // touched, and a refused request (an unreadable --ca-cert) leaves no folder behind
    let make_out = match std::fs::metadata(&r.out) {
        Ok(m) if !m.is_dir() => return Err(CertError::NotADirectory(r.out.clone())),
        Ok(_) => false,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => true,
        Err(source) => return Err(CertError::Io { path: r.out.clone(), source }),
    };
    for (f, _) in &files {
        let p = r.out.join(f);
        if p.symlink_metadata().is_ok() {
            return Err(CertError::Exists(p));
        }
    }
    let ca = match &r.ca {
        Some((cert, key)) => Ca::load(cert, key)?,
        None => Ca::new(&format!("labmate-{}-ca", r.name), Validity::days_from_now(r.ca_days))?,
    };
    let leaf = Validity::days_from_now(r.days);
    let plant = ca.issue(&common_name(&r.name, Side::PlantSide), leaf)?;
    let controller = ca.issue(&common_name(&r.name, Side::ControllerSide), leaf)?;
    if make_out {
        std::fs::DirBuilder::new().recursive(true).mode(0o700).create(&r.out).map_err(|source| CertError::Io { path: r.out.clone(), source })?;
    }
    let mut contents: Vec<(&str, u32, String)> = vec![("ca.pem", 0o644, ca.cert_pem.clone())];
    if r.ca.is_none() {
        contents.push(("ca.key", 0o600, ca.issuer.key().serialize_pem()));
    }
    contents.push(("plant-side.pem", 0o644, plant.cert_pem));
    contents.push(("plant-side.key", 0o600, plant.key_pem));
    contents.push(("controller-side.pem", 0o644, controller.cert_pem));
    contents.push(("controller-side.key", 0o600, controller.key_pem));
    let mut written = Vec::new();
    for (f, mode, text) in contents {
        let p = r.out.join(f);
        write_new(&p, text.as_bytes(), mode)?;
        written.push((p, mode));
    }
    Ok(written)
}

/// Writes a new file with `mode` from the start (a key is never readable by others, not even
/// for an instant); fails if it exists.
pub fn write_new(path: &Path, bytes: &[u8], mode: u32) -> Result<(), CertError> {
    let io = |source| CertError::Io { path: path.to_path_buf(), source };
    let mut f = std::fs::OpenOptions::new().write(true).create_new(true).mode(mode).open(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::AlreadyExists {
            CertError::Exists(path.to_path_buf())
        } else {
            io(e)
        }
    })?;
    f.write_all(bytes).map_err(io)?;
    f.sync_all().map_err(io)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A request refused for its CA files leaves no `--out` folder behind; a good one makes it.
    #[test]
    fn a_refused_request_leaves_no_folder_and_a_good_one_makes_it() {
        let base = testkit::TempDir::new("gen-certs");
        let out = base.join("certs");
        let refused = Request { out: out.clone(), name: "t".into(), days: 30, ca_days: 300, ca: Some((base.join("no-ca.pem"), base.join("no-ca.key"))) };
        assert!(generate(&refused).is_err());
        assert!(!out.exists(), "a refused request made {}", out.display());
        let written = generate(&Request { ca: None, ..refused }).unwrap();
        assert_eq!(written.len(), 6);
        assert!(written.iter().all(|(p, _)| p.starts_with(&out) && p.is_file()));
    }
}
