"""The demo's watcher builds its table from the monitor's topics over a real zenoh session."""

import json
import socket
import time

from piezowatch.ingest import zenoh_io
from piezowatch.monitor.demo import Watcher


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_watcher_skips_what_is_not_a_state_or_alert_and_keeps_the_rest():
    session = zenoh_io.open_session("peer", listen=[f"tcp/127.0.0.1:{free_port()}"])
    try:
        w = Watcher(session)
        for key, body in [("piezowatch/s/a/state", b"[1, 2]"),                  # JSON, not an object
                          ("piezowatch/s/a/state", b'{"record": {}}'),          # no site/actuator
                          ("piezowatch/s/alerts", b'{"status": "firing"}'),      # no fingerprint
                          ("piezowatch/s/a/state", b"{not json"),
                          ("piezowatch/s/a/state", json.dumps({"site": "s", "actuator": "a", "record": {"ipp_a": 0.2},
                                                               "counters": {"frames": 7}}).encode())]:
            session.put(key, body)
        deadline = time.monotonic() + 10
        while w.skipped + len(w.views) < 5 and time.monotonic() < deadline:  # 4 skipped + 1 view
            w.pump()
            time.sleep(0.02)
        assert w.skipped == 4
        assert list(w.views) == ["s/a"]  # no view for the alert without fingerprint
        assert w.views["s/a"].record == {"ipp_a": 0.2} and w.views["s/a"].counters["frames"] == 7
        w.sub.undeclare()
    finally:
        session.close()
