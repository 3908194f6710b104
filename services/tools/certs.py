"""`skelcomp certs`: the credentials of a federation of TI sites (a CA, one certificate per site).

Layout of a certificate directory (what a router's ``--certs DIR`` reads)::

    ca.pem        the federation's CA certificate (public: every site has a copy)
    ca.key        the CA's private key (only where certificates are signed; never on a site)
    <site>.pem    the site's certificate, CN = the site name, SANs = its listen addresses
    <site>.key    the site's private key (never leaves the site)
    <site>.csr    a signing request (``certs request``), carried to the CA and signed there

Every file is written with mode 0600 and none is overwritten without ``--force``.  Keys are ECDSA
P-256 (small, fast handshakes, accepted by zenoh's rustls).
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from services.args import Subcommands, positive_int, site_name
from services.errors import UserError

CA_CERT, CA_KEY = "ca.pem", "ca.key"
DEFAULT_DAYS = 825
CA_DAYS = 3650


def cert_path(d: Path, site: str) -> Path:
    return d / f"{site}.pem"


def key_path(d: Path, site: str) -> Path:
    return d / f"{site}.key"


def csr_path(d: Path, site: str) -> Path:
    return d / f"{site}.csr"


# --------------------------------------------------------------------------------------------------
# Making and reading the objects
# --------------------------------------------------------------------------------------------------


def new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _name(cn: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "skelcomp"),
            x509.NameAttribute(NameOID.COMMON_NAME, cn),
        ]
    )


def _san(names: Sequence[str]) -> x509.SubjectAlternativeName:
    out: list[x509.GeneralName] = []
    for n in names:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(n.strip("[]"))))
        except ValueError:
            out.append(x509.DNSName(n))
    return x509.SubjectAlternativeName(out)


def _window(days: int, now: dt.datetime | None) -> tuple[dt.datetime, dt.datetime]:
    start = (now or dt.datetime.now(dt.UTC)) - dt.timedelta(minutes=5)  # a little clock skew
    return start, start + dt.timedelta(days=days)


def make_ca(
    cn: str = "skelcomp federation CA", days: int = CA_DAYS, now: dt.datetime | None = None
) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """A self-signed CA certificate and its key."""
    key = new_key()
    start, end = _window(days, now)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(_name(cn))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return cert, key


def make_request(
    site: str, sans: Sequence[str], key: ec.EllipticCurvePrivateKey
) -> x509.CertificateSigningRequest:
    b = x509.CertificateSigningRequestBuilder().subject_name(_name(site))
    if sans:
        b = b.add_extension(_san(sans), critical=False)
    return b.sign(key, hashes.SHA256())


def sign(
    csr: x509.CertificateSigningRequest,
    ca_cert: x509.Certificate,
    ca_key: ec.EllipticCurvePrivateKey,
    days: int = DEFAULT_DAYS,
    now: dt.datetime | None = None,
    not_after: dt.datetime | None = None,
) -> x509.Certificate:
    """A site certificate for `csr`'s key and subject, usable both to listen and to connect (mTLS).
    ``not_after`` (with ``now``) makes certificates of a chosen window, e.g. an expired one for tests."""
    if not csr.is_signature_valid:
        raise UserError("the signing request's signature does not verify")
    start, end = _window(days, now)
    try:
        sans = csr.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        sans = None
    cn = site_of(csr.subject)
    if sans is None or not any(isinstance(g, x509.DNSName) and g.value == cn for g in sans):
        # The CN is a name too: a site may be dialled by it (and rustls checks SANs only).
        sans = x509.SubjectAlternativeName([*(sans or []), x509.DNSName(cn)])
    b = (
        x509.CertificateBuilder()
        .subject_name(csr.subject)
        .issuer_name(ca_cert.subject)
        .public_key(csr.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(not_after or end)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(True, False, True, False, False, False, False, False, False), critical=True
        )
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
            critical=False,
        )
        .add_extension(sans, critical=False)
    )
    return b.sign(ca_key, hashes.SHA256())


def site_of(name: x509.Name) -> str:
    cns = name.get_attributes_for_oid(NameOID.COMMON_NAME)
    if len(cns) != 1:
        raise UserError("a site certificate needs exactly one common name")
    v = cns[0].value
    return v if isinstance(v, str) else v.decode()


def pem_cert(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def read_cert(path: Path) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except FileNotFoundError:
        raise UserError(f"certificate not found: {path}") from None
    except ValueError:
        raise UserError(f"not a PEM certificate: {path}") from None


def read_key(path: Path) -> ec.EllipticCurvePrivateKey:
    try:
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except FileNotFoundError:
        raise UserError(f"private key not found: {path}") from None
    except (ValueError, TypeError):
        raise UserError(f"not an unencrypted PEM private key: {path}") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise UserError(f"{path}: expected an EC private key (skelcomp certs makes them)")
    return key


def read_csr(path: Path) -> x509.CertificateSigningRequest:
    try:
        return x509.load_pem_x509_csr(path.read_bytes())
    except FileNotFoundError:
        raise UserError(f"signing request not found: {path}") from None
    except ValueError:
        raise UserError(f"not a PEM signing request: {path}") from None


def write_private(path: Path, data: bytes, force: bool) -> None:
    """Write `data` with mode 0600 (created so: never readable by others, not even for an instant);
    refuse an existing file unless `force`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists() and not force:
        raise UserError(f"{path} exists (use --force to overwrite)")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, data)
    finally:
        os.close(fd)


@dataclass(frozen=True)
class SiteFiles:
    """What a site's router reads from its certificate directory."""

    ca: Path
    cert: Path
    key: Path

    @classmethod
    def of(cls, d: Path, site: str) -> SiteFiles:
        return cls(d / CA_CERT, cert_path(d, site), key_path(d, site))


def check_site_files(files: SiteFiles, site: str, now: dt.datetime | None = None) -> None:
    """UserError (one line) unless the CA, the certificate and the key exist, the certificate is
    the CA's, not expired, names `site` as its CN and matches the key."""
    ca, cert, key = read_cert(files.ca), read_cert(files.cert), read_key(files.key)
    cn = site_of(cert.subject)
    if cn != site:
        raise UserError(f"{files.cert} names site {cn!r} (its CN), not {site!r}")
    if cert.public_key() != key.public_key():
        raise UserError(f"{files.cert} does not match the private key {files.key}")
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, Exception) as e:  # InvalidSignature is not a ValueError
        raise UserError(f"{files.cert} is not signed by the CA {files.ca} ({type(e).__name__})") from None
    t = now or dt.datetime.now(dt.UTC)
    if not cert.not_valid_before_utc <= t <= cert.not_valid_after_utc:
        raise UserError(
            f"{files.cert} is valid {cert.not_valid_before_utc:%Y-%m-%d %H:%M} to "
            f"{cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC, not now"
        )


# --------------------------------------------------------------------------------------------------
# The jobs
# --------------------------------------------------------------------------------------------------


def create_ca(d: Path, force: bool = False, days: int = CA_DAYS) -> Path:
    cert, key = make_ca(days=days)
    for p in (d / CA_CERT, d / CA_KEY):
        if p.exists() and not force:
            raise UserError(f"{p} exists (use --force to overwrite)")
    write_private(d / CA_KEY, pem_key(key), force)
    write_private(d / CA_CERT, pem_cert(cert), force)
    return d / CA_CERT


def _load_ca(ca_dir: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    return read_cert(ca_dir / CA_CERT), read_key(ca_dir / CA_KEY)


def create_site(
    d: Path,
    site: str,
    sans: Sequence[str],
    ca_dir: Path | None = None,
    force: bool = False,
    days: int = DEFAULT_DAYS,
) -> Path:
    """Key and certificate of `site` in `d`, signed by the CA in `ca_dir` (default `d`)."""
    ca_cert, ca_key = _load_ca(ca_dir or d)
    for p in (key_path(d, site), cert_path(d, site)):
        if p.exists() and not force:
            raise UserError(f"{p} exists (use --force to overwrite)")
    key = new_key()
    cert = sign(make_request(site, sans, key), ca_cert, ca_key, days)
    write_private(key_path(d, site), pem_key(key), force)
    write_private(cert_path(d, site), pem_cert(cert), force)
    return cert_path(d, site)


def create_request(d: Path, site: str, sans: Sequence[str], force: bool = False) -> Path:
    """At the site: its key (stays here) and a signing request to carry to the CA."""
    for p in (key_path(d, site), csr_path(d, site)):
        if p.exists() and not force:
            raise UserError(f"{p} exists (use --force to overwrite)")
    key = new_key()
    csr = make_request(site, sans, key)
    write_private(key_path(d, site), pem_key(key), force)
    write_private(csr_path(d, site), csr.public_bytes(serialization.Encoding.PEM), force)
    return csr_path(d, site)


def sign_request(
    csr_file: Path, ca_dir: Path, out: Path, force: bool = False, days: int = DEFAULT_DAYS
) -> Path:
    """At the CA: the certificate for a site's signing request, written to `out`."""
    csr = read_csr(csr_file)
    site = site_of(csr.subject)
    _check_cn(site)
    ca_cert, ca_key = _load_ca(ca_dir)
    cert = sign(csr, ca_cert, ca_key, days)
    write_private(out, pem_cert(cert), force)
    return out


def parse_site_spec(spec: str) -> tuple[str, list[str]]:
    """``NAME`` or ``NAME=SAN,SAN...`` -> (name, SANs)."""
    name, _, sans = spec.partition("=")
    try:
        site_name(name)
    except argparse.ArgumentTypeError as e:
        raise argparse.ArgumentTypeError(f"{spec!r}: {e}") from None
    return name, [x for x in sans.split(",") if x]


def create_federation(
    d: Path, sites: Sequence[tuple[str, Sequence[str]]], force: bool = False, if_missing: bool = False
) -> list[Path]:
    """A CA and every site's key and certificate in one directory (one host: a demo, docker
    compose). ``if_missing``: do nothing when every file is there already."""
    wanted = [d / CA_CERT, d / CA_KEY] + [p for n, _ in sites for p in (cert_path(d, n), key_path(d, n))]
    if if_missing and all(p.exists() for p in wanted):
        return []
    create_ca(d, force)
    return [create_site(d, n, sans, force=force) for n, sans in sites]


def _check_cn(site: str) -> None:
    try:
        site_name(site)
    except argparse.ArgumentTypeError as e:
        raise UserError(f"the request's CN: {e}") from None


def add_parser(sub: Subcommands) -> None:
    p = sub.add_parser(
        "certs",
        help="make the federation's CA and the sites' certificates (mTLS between site routers)",
        description=(
            "Credentials for linking TI sites over mutual TLS: 'ca' makes the federation's CA, 'site' a "
            "site's key and CA-signed certificate in one go (one operator, or a demo), 'request' a "
            "site's key plus a signing request (run at the site: its key never leaves it) and 'sign' "
            "signs a request with the CA. Files are mode 0600; existing ones need --force."
        ),
    )
    jobs = p.add_subparsers(dest="job", metavar="JOB", parser_class=type(p))
    jobs.required = True

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument("--dir", type=Path, default=Path("certs"), help="certificate directory (certs)")
        q.add_argument("--force", action="store_true", help="overwrite existing files")

    q = jobs.add_parser("ca", help="make the federation's CA (ca.pem, ca.key)")
    common(q)
    q.add_argument("--days", type=positive_int, default=CA_DAYS, help=f"validity ({CA_DAYS} days)")
    q = jobs.add_parser("site", help="make a site's key and certificate, signed by the CA in --ca-dir")
    common(q)
    q.add_argument("name", type=site_name, help="the site's name (its certificate's CN)")
    q.add_argument("--san", action="append", default=[], help="an address the site listens on (repeatable)")
    q.add_argument("--ca-dir", type=Path, default=None, help="where ca.pem and ca.key are (--dir)")
    q.add_argument("--days", type=positive_int, default=DEFAULT_DAYS, help=f"validity ({DEFAULT_DAYS} days)")
    q = jobs.add_parser("request", help="at a site: make its key and a signing request <name>.csr")
    common(q)
    q.add_argument("name", type=site_name, help="the site's name (its certificate's CN)")
    q.add_argument("--san", action="append", default=[], help="an address the site listens on (repeatable)")
    q = jobs.add_parser("sign", help="at the CA: sign a site's request into <name>.pem")
    common(q)
    q.add_argument("csr", type=Path, help="the site's <name>.csr")
    q.add_argument("--out", type=Path, default=None, help="certificate to write (--dir/<name>.pem)")
    q.add_argument("--days", type=positive_int, default=DEFAULT_DAYS, help=f"validity ({DEFAULT_DAYS} days)")
    q = jobs.add_parser("federation", help="one host: a CA and every named site's key and certificate")
    common(q)
    q.add_argument(
        "sites",
        nargs="+",
        type=parse_site_spec,
        metavar="NAME[=SAN,...]",
        help="a site and the addresses its router listens on, e.g. A=router-a,127.0.0.1",
    )
    q.add_argument("--if-missing", action="store_true", help="do nothing (exit 0) if every file exists")
    p.set_defaults(func=_cmd)


def _cmd(a: argparse.Namespace) -> int:
    d: Path = a.dir
    if a.job == "ca":
        out = create_ca(d, a.force, a.days)
        print(f"CA certificate {out}; its key {d / CA_KEY} stays with whoever signs the sites' certificates")
    elif a.job == "site":
        out = create_site(d, a.name, a.san, a.ca_dir, a.force, a.days)
        print(f"site {a.name}: certificate {out}, key {key_path(d, a.name)}")
    elif a.job == "request":
        out = create_request(d, a.name, a.san, a.force)
        print(f"site {a.name}: key {key_path(d, a.name)} (keep it here); send {out} to the CA")
    elif a.job == "federation":
        made = create_federation(d, a.sites, a.force, a.if_missing)
        print(f"{len(made)} site certificates and a CA in {d}" if made else f"{d}: every file is there")
    else:
        site = site_of(read_csr(a.csr).subject)
        _check_cn(site)
        out = sign_request(a.csr, d, a.out or cert_path(d, site), a.force, a.days)
        print(f"site {site}: certificate {out}; send it back with {d / CA_CERT}")
    return 0
