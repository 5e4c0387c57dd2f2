"""Alerts from the edge to the wayside over zenoh: schema, durable outbox, publisher, collector.

See docs/alerts.md for the wire format, keys, acknowledgement protocol and router setup.
"""

from __future__ import annotations

from railfbg.alerts.bounds import STAGES
from railfbg.alerts.collector import Collector, CollectorConfig, CollectorStats
from railfbg.alerts.link import LinkConfig
from railfbg.alerts.outbox import Outbox
from railfbg.alerts.publisher import Publisher, PublisherConfig
from railfbg.alerts.schema import Alert, AlertError, Excerpt, Position, parse_alert
from railfbg.alerts.sites import Site, group_sites
from railfbg.alerts.store import AlertStore, HistoryFilter, StoredAlert

__all__ = [
    "STAGES",
    "Alert",
    "AlertError",
    "AlertStore",
    "Collector",
    "CollectorConfig",
    "CollectorStats",
    "Excerpt",
    "HistoryFilter",
    "LinkConfig",
    "Outbox",
    "Position",
    "Publisher",
    "PublisherConfig",
    "Site",
    "StoredAlert",
    "group_sites",
    "parse_alert",
]
