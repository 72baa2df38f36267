"""Alert delivery that is never lost (issue 6): lifecycle, SQLite persistence
with a transactional outbox, signed Alertmanager-v4 webhooks and Alertmanager
push. Entry point: :class:`AlertService`."""

from .alertmanager import AlertmanagerConfig
from .matchers import Matcher, parse_matcher
from .pipeline import DEFAULT_INHIBIT_RULES, InhibitRule, RetryPolicy, Silence
from .service import AlertService
from .store import AlertStore
from .webhook import WebhookConfig

__all__ = ["AlertService", "AlertStore", "WebhookConfig", "AlertmanagerConfig", "Matcher", "parse_matcher",
           "InhibitRule", "DEFAULT_INHIBIT_RULES", "RetryPolicy", "Silence"]
