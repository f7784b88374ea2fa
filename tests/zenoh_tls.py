"""The zenoh TLS tests' helpers: throwaway X.509 material made with
``cryptography``, and the shipped deploy/zenoh configurations loaded with only
their endpoints and certificate paths rewritten.

Everything is generated into a temporary directory at test time: nothing
secret lives in the repository. One CA signs a router (server) certificate
whose SAN holds 127.0.0.1 and localhost, and client certificates whose common
name is the subject the router's access control matches
(``cert_common_names``). A second, unrelated CA makes the "wrong CA" case.
"""

from __future__ import annotations

import dataclasses
import datetime
import ipaddress
import json
from pathlib import Path

import zenoh

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

__all__ = ["Pki", "make_pki", "DEPLOY", "ZENOH_DIR", "shipped", "tls_paths", "load"]

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
ZENOH_DIR = DEPLOY / "zenoh"

#: validity of the generated certificates, days (a test run needs minutes)
VALID_DAYS = 2


@dataclasses.dataclass(frozen=True)
class Pki:
    """Paths (PEM) of one CA's material; ``clients[cn] = (cert, key)``."""

    ca: Path
    router_cert: Path
    router_key: Path
    clients: dict


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _key():
    return ec.generate_private_key(ec.SECP256R1())


def _write_key(key, path: Path) -> Path:
    path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))
    path.chmod(0o600)
    return path


def _write_cert(cert, path: Path) -> Path:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return path


def _issue(cn, key, ca_key, ca_name, *, ca=False, san=None, usage=None):
    now = datetime.datetime.now(datetime.timezone.utc)
    b = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca_name or _name(cn))
         .public_key(key.public_key()).serial_number(x509.random_serial_number())
         .not_valid_before(now - datetime.timedelta(minutes=5))
         .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
         .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
    if ca:
        b = b.add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                          content_commitment=False, key_encipherment=False,
                                          data_encipherment=False, key_agreement=False,
                                          encipher_only=False, decipher_only=False), critical=True)
    if san:
        b = b.add_extension(x509.SubjectAlternativeName(san), critical=False)
    if usage:
        b = b.add_extension(x509.ExtendedKeyUsage(usage), critical=False)
    return b.sign(ca_key, hashes.SHA256())


def make_pki(d: Path, clients=("ground", "uav1"), ca_cn="splinegon test CA") -> Pki:
    """A CA, a router certificate for 127.0.0.1/localhost and one client
    certificate per common name in ``clients``, written under ``d``."""
    d.mkdir(parents=True, exist_ok=True)
    ca_key = _key()
    ca_cert = _issue(ca_cn, ca_key, ca_key, None, ca=True)
    ca_name = ca_cert.subject
    rkey = _key()
    rcert = _issue("router", rkey, ca_key, ca_name,
                   san=[x509.IPAddress(ipaddress.ip_address("127.0.0.1")), x509.DNSName("localhost")],
                   usage=[ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH])
    out = {}
    for cn in clients:
        k = _key()
        c = _issue(cn, k, ca_key, ca_name, san=[x509.DNSName(cn)],
                   usage=[ExtendedKeyUsageOID.CLIENT_AUTH])
        out[cn] = (_write_cert(c, d / f"{cn}.pem"), _write_key(k, d / f"{cn}.key"))
    return Pki(ca=_write_cert(ca_cert, d / "ca.pem"), router_cert=_write_cert(rcert, d / "router.pem"),
               router_key=_write_key(rkey, d / "router.key"), clients=out)


#: the certificate keys of a zenoh 1.x ``transport/link/tls`` section
TLS_PATH_KEYS = ("root_ca_certificate", "listen_certificate", "listen_private_key",
                 "connect_certificate", "connect_private_key")


def tls_paths(pki: Pki, cn: str | None = None, *, router: bool = False) -> dict:
    """The TLS path keys for a router (``router=True``) or the client ``cn``."""
    if router:
        return {"root_ca_certificate": pki.ca, "listen_certificate": pki.router_cert,
                "listen_private_key": pki.router_key}
    cert, key = pki.clients[cn]
    return {"root_ca_certificate": pki.ca, "connect_certificate": cert, "connect_private_key": key}


def shipped(name: str, dest: Path, *, connect=None, listen=None, tls=None) -> Path:
    """Copy deploy/zenoh/``name`` to the directory ``dest`` with only its
    endpoints and certificate paths replaced, and return the copy's path.

    ``connect``/``listen``: one endpoint each, replacing the file's one (the
    shipped files name one endpoint per section); ``tls`` maps keys of
    :data:`TLS_PATH_KEYS` to new paths. Each replaced value must occur in the
    file exactly once, and a key the file does not set is an error: the test
    must not add to what is shipped. Everything else is kept byte for byte.
    """
    src = ZENOH_DIR / name
    text = src.read_text()
    cfg = zenoh.Config.from_file(str(src))
    subs = []
    for section, ep in (("connect", connect), ("listen", listen)):
        if ep is not None:
            (old,) = json.loads(cfg.get_json(f"{section}/endpoints"))
            subs.append((old, str(ep)))
    for key, path in (tls or {}).items():
        assert key in TLS_PATH_KEYS, key
        old = json.loads(cfg.get_json(f"transport/link/tls/{key}"))
        assert old, f"{name} does not set {key}"
        subs.append((old, str(path)))
    for old, new in subs:
        quoted = json.dumps(old)
        assert text.count(quoted) == 1, f"{quoted} occurs {text.count(quoted)} times in {name}"
        text = text.replace(quoted, json.dumps(new))
    Path(dest).mkdir(parents=True, exist_ok=True)
    out = Path(dest) / name
    out.write_text(text)
    return out


def load(path: Path) -> zenoh.Config:
    return zenoh.Config.from_file(str(path))
