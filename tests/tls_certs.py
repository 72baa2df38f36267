"""Self-signed test PKI made on the spot (the ``cryptography`` package): a CA, a server
certificate for 127.0.0.1/localhost, a driver's client certificate signed by the CA, and a
rogue certificate signed by another CA."""

from __future__ import annotations

import datetime
import ipaddress
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID


def _cert(name: str, issuer=None, issuer_key=None, ca: bool = False):
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.timezone.utc)
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    b = (x509.CertificateBuilder().subject_name(subject).issuer_name(issuer.subject if issuer else subject)
         .public_key(key.public_key()).serial_number(x509.random_serial_number())
         .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
         .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
    if ca:
        b = b.add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                          content_commitment=False, key_encipherment=False, data_encipherment=False,
                                          key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
    else:
        b = b.add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                                         x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
        b = b.add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                            critical=False)
    return key, b.sign(issuer_key or key, hashes.SHA256())


def _write(folder: Path, name: str, key, cert) -> tuple[str, str]:
    pem, pkey = folder / f"{name}.pem", folder / f"{name}.key"
    pem.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    pkey.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))
    pkey.chmod(0o600)
    return str(pem), str(pkey)


def make_pki(folder: Path) -> dict[str, str]:
    """Files: ``ca``, ``server``/``server_key``, ``driver``/``driver_key``, ``rogue``/``rogue_key``."""
    folder.mkdir(parents=True, exist_ok=True)
    ca_key, ca = _cert("piezowatch test CA", ca=True)
    out = {"ca": _write(folder, "ca", ca_key, ca)[0]}
    for name in ("server", "driver"):
        out[name], out[f"{name}_key"] = _write(folder, name, *_cert(name, ca, ca_key))
    rogue_ca_key, rogue_ca = _cert("another CA", ca=True)
    out["rogue"], out["rogue_key"] = _write(folder, "rogue", *_cert("rogue", rogue_ca, rogue_ca_key))
    return out
