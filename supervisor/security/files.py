"""Writing a run's security set: the users file, the router's and each component's Zenoh
configuration (JSON, which is json5), and optionally TLS certificates. Every file is
written with mode 0600 (it holds passwords or a private key), its directory 0700.

``write_set`` is what ``clnet security init`` writes; the launcher writes the same files in
its work directory, the client configurations once the router's endpoint is known.
"""
from __future__ import annotations

import datetime
import ipaddress
import json
import os
from pathlib import Path
from typing import Mapping, Optional, Sequence

from supervisor.security.policy import RunPolicy

USERS_FILE = "users.txt"
ROUTER_FILE = "router.json5"
CA_FILE, ROUTER_KEY_FILE, ROUTER_CERT_FILE = "ca.pem", "router-key.pem", "router-cert.pem"


def private_dir(path: Path) -> Path:
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    os.chmod(path, 0o700)
    return path


def write_private(path: Path, data: str | bytes) -> Path:
    """Write ``data`` to ``path`` readable and writable by its owner only (0600)."""
    path = Path(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, data.encode() if isinstance(data, str) else data)
    finally:
        os.close(fd)
    return path


def write_json(path: Path, conf: Mapping) -> Path:
    return write_private(path, json.dumps(conf, indent=2) + "\n")


def client_file(name: str) -> str:
    return f"{name}.json5"


def write_users(directory: Path, policy: RunPolicy) -> Path:
    return write_private(Path(directory) / USERS_FILE, policy.dictionary())


def write_router(directory: Path, policy: RunPolicy, listen: Sequence[str], refer_as: Optional[str] = None,
                 tls: bool = False) -> Path:
    """users.txt and router.json5; ``refer_as``: the directory as the router will see it
    (a container's mount point), default the directory's absolute path."""
    directory = Path(directory)
    where = refer_as or str(directory.resolve())
    write_users(directory, policy)
    link = {"listen_private_key": f"{where}/{ROUTER_KEY_FILE}", "listen_certificate": f"{where}/{ROUTER_CERT_FILE}"} \
        if tls else None
    return write_json(directory / ROUTER_FILE, policy.router_config(listen, f"{where}/{USERS_FILE}", link))


def write_client(directory: Path, policy: RunPolicy, name: str, connect: Sequence[str],
                 refer_as: Optional[str] = None, tls: bool = False) -> Path:
    directory = Path(directory)
    where = refer_as or str(directory.resolve())
    link = {"root_ca_certificate": f"{where}/{CA_FILE}"} if tls else None
    return write_json(directory / client_file(name), policy.client_config(name, connect, link))


def write_set(directory: Path, policy: RunPolicy, listen: Sequence[str], connect: Sequence[str],
              refer_as: Optional[str] = None, tls: bool = False, hosts: Sequence[str] = ()) -> dict[str, Path]:
    """Every file of the run: {role or file name: path}. ``tls``: also a CA and the router's
    certificate (for ``hosts`` besides localhost, 127.0.0.1 and ``router``)."""
    directory = private_dir(directory)
    out: dict[str, Path] = {}
    if tls:
        out.update(write_tls(directory, hosts))
    out["router"] = write_router(directory, policy, listen, refer_as, tls)
    out["users"] = directory / USERS_FILE
    for name in policy.roles:
        out[name] = write_client(directory, policy, name, connect, refer_as, tls)
    return out


# ------------------------------------------------------------------ TLS (server authentication)
def write_tls(directory: Path, hosts: Sequence[str] = (), days: int = 365) -> dict[str, Path]:
    """A self-signed CA and the router's key and certificate signed by it (``cryptography``).
    The certificate names localhost, 127.0.0.1, ``router`` and ``hosts``. The CA's key is
    not kept: nothing else can be signed with it."""
    ca, leaves = _signed(["router"], {"router": ["localhost", "router", "127.0.0.1", *hosts]}, days, client=False)
    directory = Path(directory)
    key, cert = leaves["router"]
    return {"ca": write_private(directory / CA_FILE, ca),
            "router_key": write_private(directory / ROUTER_KEY_FILE, key),
            "router_cert": write_private(directory / ROUTER_CERT_FILE, cert)}


def write_mesh_tls(directory: Path, routers: Mapping[str, Sequence[str]], days: int = 365) -> dict[str, Path]:
    """A CA and, for each router (name -> its addresses), a key and a certificate with that
    name as common name, for mutual TLS between meshed routers (``RunPolicy.peer_routers``):
    ``{"ca": path, "<name>-key": path, "<name>-cert": path, ...}``. The CA's key is not kept."""
    ca, leaves = _signed(list(routers), {name: list(addrs) for name, addrs in routers.items()}, days, client=True)
    directory = Path(directory)
    out = {"ca": write_private(directory / CA_FILE, ca)}
    for name, (key, cert) in leaves.items():
        out[f"{name}-key"] = write_private(directory / f"{name}-key.pem", key)
        out[f"{name}-cert"] = write_private(directory / f"{name}-cert.pem", cert)
    return out


def _signed(names: Sequence[str], hosts: Mapping[str, Sequence[str]], days: int,
            client: bool) -> tuple[bytes, dict[str, tuple[bytes, bytes]]]:
    """A new CA's certificate (PEM) and, per name, a key and a certificate it signed (PEM):
    common name ``name``, the hosts as subject alternative names, server (and client) use."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.timezone.utc)
    later = now + datetime.timedelta(days=days)
    pem = serialization.Encoding.PEM

    def key_pem(key) -> bytes:
        return key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "clnet run CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now).not_valid_after(later)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    usage = [ExtendedKeyUsageOID.SERVER_AUTH] + ([ExtendedKeyUsageOID.CLIENT_AUTH] if client else [])
    leaves = {}
    for name in names:
        alt: list[x509.GeneralName] = []
        for host in hosts.get(name, ()):
            try:
                entry: x509.GeneralName = x509.IPAddress(ipaddress.ip_address(host))
            except ValueError:
                entry = x509.DNSName(host)
            if entry not in alt:
                alt.append(entry)
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
                .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now).not_valid_after(later)
                .add_extension(x509.SubjectAlternativeName(alt), critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
                .sign(ca_key, hashes.SHA256()))
        leaves[name] = (key_pem(key), cert.public_bytes(pem))
    return ca.public_bytes(pem), leaves
