"""zenoh over mutual TLS and the HTTP API over HTTPS, on loopback with certificates made
by the test: a driver with a certificate of the plant's CA is monitored, one without a
certificate or with another CA's is refused."""

from __future__ import annotations

import json
import ssl
import time

import httpx
import numpy as np
import pytest
import zenoh

from piezowatch.ingest import zenoh_io
from piezowatch.ingest.frame import encode, make_frame
from piezowatch.monitor.config import ConfigError, load_config
from piezowatch.monitor.service import Monitor
from test_http_api import free_port
from tls_certs import make_pki

pytestmark = pytest.mark.zenoh
FS_HZ, N, T0_NS = 10_000.0, 1000, 1_700_000_000_000_000_000


def frame(seq: int) -> bytes:
    t = (seq * N + np.arange(N)) / FS_HZ
    v = 100.0 * np.sin(2 * np.pi * 50.0 * t)
    return encode(make_frame(seq, T0_NS + seq * 100_000_000, FS_HZ, voltage=v,
                             current=1e-6 * 100.0 * 2 * np.pi * 50.0 * np.cos(2 * np.pi * 50.0 * t)))


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return make_pki(tmp_path_factory.mktemp("pki"))


def driver(endpoint: str, pki: dict, cert: str | None) -> zenoh.Session:
    """A driver's session as a client of the monitor's tls/ endpoint."""
    tls = zenoh_io.TlsFiles(pki[cert] if cert else None, pki[f"{cert}_key"] if cert else None, pki["ca"])
    return zenoh_io.open_session("client", [], [endpoint], tls=tls)


def publish(session: zenoh.Session, actuator: str, frames: int = 6) -> None:
    pub = zenoh_io.data_publisher(session, f"piezo/tls/{actuator}/iv")
    for seq in range(frames):
        pub.put(frame(seq))
    pub.undeclare()


def stream_until(m: Monitor, session: zenoh.Session, actuators: list[str], watched: str, n: int = 6,
                 timeout_s: float = 20.0) -> int:
    """Publish a frame of each actuator every 0.1 s, as a driver streams, until the monitor
    has ``n`` of ``watched``: a new client's first puts may precede its link's ACL subject."""
    pubs = [zenoh_io.data_publisher(session, f"piezo/tls/{a}/iv") for a in actuators]
    deadline, seq = time.monotonic() + timeout_s, 0
    while time.monotonic() < deadline and m.counters()["actuators"].get(watched, {}).get("frames", 0) < n:
        for pub in pubs:
            pub.put(frame(seq))
        seq += 1
        time.sleep(0.1)
    for pub in pubs:
        pub.undeclare()
    return m.counters()["actuators"].get(watched, {}).get("frames", 0)


def wait_frames(m: Monitor, aid: str, n: int, timeout_s: float = 20.0) -> int:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = m.counters()["actuators"].get(aid, {}).get("frames", 0)
        if got >= n:
            return got
        time.sleep(0.05)
    return m.counters()["actuators"].get(aid, {}).get("frames", 0)


def test_mtls_driver_monitored_others_refused_and_https_api(tmp_path, pki):
    endpoint = f"tls/127.0.0.1:{free_port()}"
    cfg = load_config(None, overrides={
        "zenoh": {"listen": [endpoint], "tls_cert": pki["server"], "tls_key": pki["server_key"], "tls_ca": pki["ca"]},
        "state": {"dir": str(tmp_path / "state")},
        "http": {"listen": "127.0.0.1:0", "tls_cert": pki["server"], "tls_key": pki["server_key"]}})
    with Monitor(cfg) as m:
        good = driver(endpoint, pki, "driver")
        publish(good, "good")
        assert wait_frames(m, "tls/good", 6) == 6
        good.close()
        for cert in (None, "rogue"):   # no client certificate; one of another CA
            with pytest.raises(ValueError, match="Unable to connect"):
                driver(endpoint, pki, cert)
        assert sorted(m.counters()["actuators"]) == ["tls/good"]

        assert m.http.url.startswith("https://")
        ctx = ssl.create_default_context(cafile=pki["ca"])
        r = httpx.get(m.http.url + "/healthz", verify=ctx, timeout=10)
        assert r.status_code == 200 and r.json()["actuators"] == 1
        with pytest.raises(httpx.ConnectError):   # the certificate is not trusted without the CA
            httpx.get(m.http.url + "/healthz", timeout=10)
        with pytest.raises(httpx.HTTPError):      # and plain HTTP is not served
            httpx.get(m.http.url.replace("https://", "http://") + "/healthz", timeout=10)


ACL = {"enabled": True, "default_permission": "deny",
       # the driver's puts in, and the monitor's subscription out: a client publishes only
       # where it was told of a subscriber
       "rules": [{"id": "iv", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
                  "key_exprs": ["piezo/tls/viafile/**"]},
                 {"id": "sub", "messages": ["declare_subscriber"], "flows": ["egress"], "permission": "allow",
                  "key_exprs": ["piezo/**"]}],
       "subjects": [{"id": "drivers", "cert_common_names": ["driver"]}],
       "policies": [{"rules": ["iv", "sub"], "subjects": ["drivers"]}]}


def test_config_file_passes_zenoh_settings_through(tmp_path, pki):
    """The listen endpoint, mTLS and an access control list come from a zenoh JSON5 file
    alone: the driver's certificate (CN "driver") may publish under piezo/tls/viafile only."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    zfile = tmp_path / "zenoh.json5"
    zfile.write_text(
        "// a plant's zenoh configuration\n"
        + json.dumps({"listen": {"endpoints": [endpoint]},
                      "transport": {"link": {"tls": {"listen_certificate": pki["server"],
                                                     "listen_private_key": pki["server_key"],
                                                     "root_ca_certificate": pki["ca"], "enable_mtls": True}}},
                      "access_control": ACL}))
    toml = tmp_path / "piezowatch.toml"
    toml.write_text(f'[zenoh]\nconfig_file = "{zfile}"\n[state]\ndir = "{tmp_path / "state"}"\n[http]\nlisten = ""\n')
    cfg = load_config(toml)
    assert cfg.zenoh.listen == [endpoint]   # taken from the file: [zenoh] sets no listen
    with Monitor(cfg) as m:
        s = driver(endpoint, pki, "driver")
        # "denied" is not allowed by the ACL: dropped at the monitor's ingress
        assert stream_until(m, s, ["denied", "viafile"], "tls/viafile") >= 6
        time.sleep(0.5)
        assert sorted(m.counters()["actuators"]) == ["tls/viafile"]
        s.close()
        with pytest.raises(ValueError, match="Unable to connect"):
            driver(endpoint, pki, None)


def test_tls_configuration_errors_are_one_line(tmp_path, pki):
    cases = [({"listen": ["tls/127.0.0.1:7447"]}, "zenoh.tls_cert: a tls/ listen endpoint needs tls_cert and tls_key"),
             ({"tls_cert": pki["server"]}, "zenoh.tls_key: give tls_cert and tls_key together"),
             ({"mode": "client", "connect": ["tls/127.0.0.1:7447"]}, "zenoh.tls_ca: a tls/ connect endpoint needs tls_ca"),
             ({"tls_cert": pki["server"], "tls_key": str(tmp_path / "nope.key")}, "zenoh.tls_key: cannot read"),
             ({"config_file": str(tmp_path / "nope.json5")}, "zenoh.config_file: cannot read")]
    for zenoh_keys, message in cases:
        with pytest.raises(ConfigError) as err:
            load_config(None, overrides={"zenoh": zenoh_keys})
        assert message in str(err.value) and "\n" not in str(err.value)
    plain = tmp_path / "plain.json5"
    plain.write_text('{ transport: { link: { tx: { lease: 10000 } } } }')
    assert load_config(None, overrides={"zenoh": {"config_file": str(plain)}}).zenoh.listen == ["tcp/127.0.0.1:7447"]
    bad = tmp_path / "bad.json5"
    bad.write_text("{ listen: { endpoints: [ }")
    with pytest.raises(ConfigError, match="zenoh.config_file: .*bad.json5"):
        load_config(None, overrides={"zenoh": {"config_file": str(bad)}})
