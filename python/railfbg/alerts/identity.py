"""An alert's identity: (fleet, vehicle, id), and its one-string form ``fleet/vehicle/id``.

Ids are unique per car, not across the fleet (issue 17): two cars may send the same id, and the
store holds both. Everything that keys alerts in memory (site grouping, the dashboard's snapshot,
labels, URLs) uses :class:`AlertKey` or its :attr:`~AlertKey.ref`. Fleet and vehicle are
key-expression segments (never a ``/``), so the id is everything after the second ``/``: ids a
current sender makes (``ID_PATTERN``) need no escaping in a URL, and an odd id an older collector
stored (it may hold ``/``, spaces, ``%``) stays one path segment once percent-encoded.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol


class _Identified(Protocol):
    @property
    def fleet(self) -> str: ...
    @property
    def vehicle(self) -> str: ...
    @property
    def id(self) -> str: ...


@dataclass(frozen=True, order=True)
class AlertKey:
    """Which alert: its fleet, its vehicle and the id that vehicle gave it."""

    fleet: str
    vehicle: str
    id: str

    @property
    def ref(self) -> str:
        """``fleet/vehicle/id``: the key as one URL-safe string."""
        return f"{self.fleet}/{self.vehicle}/{self.id}"

    @staticmethod
    def of(a: _Identified) -> AlertKey:
        """The key of an alert (or anything with ``fleet``, ``vehicle`` and ``id``)."""
        return AlertKey(a.fleet, a.vehicle, a.id)
