"""TLS with mutual authentication for a session's links: certificates, their files, Zenoh's settings.

``irmap certs init DIR --host NAME ...`` (:func:`init_certs`) makes a session
certificate authority and, per host, a private key and a certificate it signs
(``<host>.key``, ``<host>.pem``), plus ``ca.pem``. A manifest's ``bus.tls``
names the CA, and the certificate and key of the host it runs on; every Zenoh
link is then TLS 1.3 with both ends verified (``transport/link/tls``,
``enable_mtls``, ``verify_name_on_connect``): a peer without a certificate the
session's CA signed is refused at the handshake.

A private key (and the CA's) is readable by its owner only (0600, in a 0700
folder): :func:`check_private` refuses one that others can read, with the
command that fixes it. The CA's key stays in DIR; only ``ca.pem``, a host's
``.pem`` and its ``.key`` go to that host. ``cryptography`` is imported by
:func:`init_certs` alone: running a session needs only the files.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import stat
from dataclasses import dataclass
from pathlib import Path

from irmap.framework.errors import BusError, ManifestError

#: How long certificates made by ``irmap certs init`` are valid (days).
VALID_DAYS = 365
#: The names every host certificate holds besides the host's own: a session on one machine
#: (and the tests) reach their router as ``localhost``.
LOCAL_NAMES = ("localhost",)
LOCAL_IPS = ("127.0.0.1", "::1")
HOST_NAME = r"^[a-z0-9][a-z0-9-]{0,62}$"
#: The session's bus credentials, beside the certificates (``bus.credentials``).
CREDENTIALS_FILE = "session.credentials"


@dataclass(frozen=True)
class TlsFiles:
    """The three files a host's bus needs: the session CA, its certificate, its private key."""

    ca: Path
    cert: Path
    key: Path

    def to_dict(self) -> dict[str, str]:
        """The three paths, as a RunSpec and the session registry hold them (paths only, never a key)."""
        return {"ca": str(self.ca), "cert": str(self.cert), "key": str(self.key)}

    @classmethod
    def from_dict(cls, d: dict[str, str]) -> TlsFiles:
        return cls(Path(d["ca"]), Path(d["cert"]), Path(d["key"]))

    def zenoh_settings(self) -> dict[str, object]:
        """``transport/link/tls`` settings: listen and connect with this certificate, accept only the CA's."""
        return {
            "root_ca_certificate": str(self.ca),
            "listen_certificate": str(self.cert),
            "listen_private_key": str(self.key),
            "connect_certificate": str(self.cert),
            "connect_private_key": str(self.key),
            "enable_mtls": True,
            "verify_name_on_connect": True,
        }

    def insert_into(self, conf) -> None:
        """Set the settings in a ``zenoh.Config`` (they overwrite any of bus.zenoh_config)."""
        try:
            for k, v in self.zenoh_settings().items():
                conf.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
        except Exception as exc:  # zenoh's own ZError
            raise BusError("cannot set transport/link/tls in the Zenoh configuration",
                           [str(exc), "is bus.zenoh_config a Zenoh 1.x configuration?"]) from None


def check_private(path: Path) -> Path:
    """``path`` is a regular file that only its owner may read or write, or ManifestError saying how to fix it."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError as exc:
        raise ManifestError(f"{path}: cannot read it", [f"{exc.strerror or exc}: check the path"]) from None
    if not stat.S_ISREG(st.st_mode):
        raise ManifestError(f"{path}: not a regular file", ["a private key is a file made by irmap certs init"])
    if st.st_mode & 0o077:
        raise ManifestError(f"{path}: others may read this private key (mode {stat.S_IMODE(st.st_mode):04o})",
                            [f"make it its owner's only: chmod 600 {path}"])
    if st.st_uid != os.geteuid():
        raise ManifestError(f"{path}: the private key belongs to another user (uid {st.st_uid})",
                            ["run irmap as the key's owner, or make the key again with irmap certs init"])
    return path


def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def init_certs(out: Path, hosts: list[str], *, names: dict[str, list[str]] | None = None,
               days: int = VALID_DAYS) -> dict[str, TlsFiles]:
    """A session CA in ``out`` and a key and certificate per host; the files each host's ``bus.tls`` names.

    ``names[host]``: the DNS names and IP addresses the host is reached at (its
    certificate's subjectAltName, which a connecting peer verifies), besides the
    host's own name, ``localhost`` and the loopback addresses. Refuses to
    overwrite: a folder that holds a CA already is an error.
    """
    import re

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    bad = [h for h in hosts if not re.match(HOST_NAME, h)]
    if not hosts or bad or len(set(hosts)) != len(hosts):
        raise ManifestError("irmap certs init: give each host once, by a name",
                            [f"a host name matches {HOST_NAME}" + (f"; not: {', '.join(bad)}" if bad else "")])
    out = Path(out)
    if (out / "ca.pem").exists() or (out / "ca.key").exists():
        raise ManifestError(f"{out}: holds a session CA already", ["choose another folder: nothing was overwritten"])
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    now = datetime.datetime.now(datetime.timezone.utc)
    pem = serialization.Encoding.PEM

    def key_bytes(key) -> bytes:
        return key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"irmap session CA ({out.name})")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
          .not_valid_after(now + datetime.timedelta(days=days))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                       crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    _write_private(out / "ca.key", key_bytes(ca_key))
    (out / "ca.pem").write_bytes(ca.public_bytes(pem))
    # the bus credentials every host presents (bus.credentials), so that a restarted host is let back in
    from irmap.framework.bus import Credentials

    _write_private(out / CREDENTIALS_FILE, (json.dumps(Credentials.fresh().to_dict()) + "\n").encode())
    made: dict[str, TlsFiles] = {}
    for host in hosts:
        key = ec.generate_private_key(ec.SECP256R1())
        alt: list[x509.GeneralName] = []
        for n in dict.fromkeys([host, *LOCAL_NAMES, *LOCAL_IPS, *(names or {}).get(host, [])]):
            try:
                alt.append(x509.IPAddress(ipaddress.ip_address(n)))
            except ValueError:
                alt.append(x509.DNSName(n))
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, host)]))
                .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now - datetime.timedelta(minutes=5))
                .not_valid_after(now + datetime.timedelta(days=days))
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.SubjectAlternativeName(alt), critical=False)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write_private(out / f"{host}.key", key_bytes(key))
        (out / f"{host}.pem").write_bytes(cert.public_bytes(pem))
        made[host] = TlsFiles(out / "ca.pem", out / f"{host}.pem", out / f"{host}.key")
    return made
