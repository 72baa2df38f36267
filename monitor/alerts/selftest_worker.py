"""A standalone alert service process, for crash tests and manual trials.

``python -m piezowatch.monitor.alerts.selftest_worker --state-dir D --webhook URL
--secret whsec_... [--event JSON]... [--backoff-s 0.2] [--max-backoff-s 1]``
submits the given AlertEvent dicts (``AlertEvent.to_dict`` shape), prints
``SUBMITTED <n>`` once they are committed, then delivers until killed (or
until drained with ``--exit-when-drained``, printing ``DRAINED``).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from piezowatch.rules.alert import AlertEvent

from .service import AlertService


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="piezowatch.monitor.alerts.selftest_worker")
    ap.add_argument("--state-dir", required=True)
    ap.add_argument("--webhook", action="append", default=[], help="receiver url (repeatable)")
    ap.add_argument("--secret", required=True)
    ap.add_argument("--alertmanager", action="append", default=[])
    ap.add_argument("--event", action="append", default=[], help="AlertEvent as JSON (repeatable)")
    ap.add_argument("--backoff-s", type=float, default=1.0)
    ap.add_argument("--max-backoff-s", type=float, default=300.0)
    ap.add_argument("--no-deliver", action="store_true", help="submit, then wait without delivering")
    ap.add_argument("--exit-when-drained", action="store_true")
    a = ap.parse_args(argv)
    hooks = [{"url": u, "secret": a.secret, "initial_backoff_s": a.backoff_s, "max_backoff_s": a.max_backoff_s}
             for u in a.webhook]
    svc = AlertService(a.state_dir, webhooks=hooks, alertmanagers=a.alertmanager, idle_poll_s=0.2)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    if not a.no_deliver:
        svc.start()
    events = [AlertEvent.from_dict(json.loads(e)) for e in a.event]
    if events:
        svc.submit_many(events)
    print(f"SUBMITTED {len(events)}", flush=True)
    try:
        if a.exit_when_drained:
            while not stop.is_set() and not svc.drain(timeout_s=0.5):
                pass
            print("DRAINED", flush=True)
        else:
            stop.wait()
    except KeyboardInterrupt:
        pass
    svc.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
