"""Which stored alerts a history query wants: the filter rules, written once.

:data:`RULES` is the one table of comparisons (which filter field, which alert column, which
operator). :meth:`HistoryFilter.where` turns it into SQL for the store (``alerts/store.py``) and
:meth:`HistoryFilter.matches` applies it in Python to a row (the dashboard filters its in-memory
snapshot with it, ``dashboard/api.py``), so the two cannot drift: tests/test_alerts_history.py
checks they agree on generated alerts and filters.

Times are UTC ns and positions odometer metres, bounds inclusive. ``current`` is about the
lifecycle (docs/alerts.md): True keeps the alerts that stand now (not withdrawn, and no alert of
the same fleet and vehicle revises them), False the others, None either.
"""

from __future__ import annotations

import operator
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

from railfbg.alerts.bounds import KINDS, STAGES
from railfbg.alerts.schema import Alert


@dataclass(frozen=True)
class Rule:
    """``column op value`` where ``value`` is the filter's ``field`` (skipped when None)."""

    field: str
    column: str
    op: str


RULES: tuple[Rule, ...] = (
    Rule("fleet", "fleet", "="),
    Rule("vehicle", "vehicle", "="),
    Rule("kind", "kind", "="),
    Rule("stage", "stage", "="),
    Rule("since_ns", "detected_ns", ">="),
    Rule("until_ns", "detected_ns", "<="),
    Rule("from_m", "odometer_m", ">="),
    Rule("to_m", "odometer_m", "<="),
)
"""Every comparison a history filter makes, in SQL's terms; :attr:`Rule.op` is also the Python
operator :meth:`HistoryFilter.matches` applies."""

_OPS: dict[str, Callable[[Any, Any], bool]] = {
    "=": operator.eq,
    ">=": operator.ge,
    "<=": operator.le,
}

# An alert stands unless withdrawn or revised by an alert of its own fleet and vehicle (one car
# cannot conclude another's). The unary "+" keeps SQLite on the revises index (alerts/store.py).
_STANDS = (
    "(a.stage != 'withdrawn' AND NOT EXISTS (SELECT 1 FROM alerts AS c "
    "WHERE c.revises = a.id AND +c.fleet = a.fleet AND +c.vehicle = a.vehicle))"
)


class Row(Protocol):
    """What :meth:`HistoryFilter.matches` reads of an alert: the columns of :data:`RULES`."""

    @property
    def fleet(self) -> str: ...
    @property
    def vehicle(self) -> str: ...
    @property
    def kind(self) -> str: ...
    @property
    def stage(self) -> str: ...
    @property
    def detected_ns(self) -> int: ...
    @property
    def odometer_m(self) -> float: ...


@dataclass(frozen=True)
class Columns:
    """An :class:`Alert`'s filterable columns, as the store keeps them."""

    fleet: str
    vehicle: str
    kind: str
    stage: str
    detected_ns: int
    odometer_m: float

    @staticmethod
    def of(alert: Alert) -> Columns:
        return Columns(
            alert.fleet,
            alert.vehicle,
            alert.kind,
            alert.stage,
            alert.detected_ns,
            alert.position.odometer_m,
        )


_KNOWN = (*(r.field for r in RULES), "limit", "current")


@dataclass(frozen=True)
class HistoryFilter:
    """Which stored alerts to return (see the module doc); ``limit`` caps the answer."""

    fleet: str | None = None
    vehicle: str | None = None
    kind: str | None = None
    since_ns: int | None = None
    until_ns: int | None = None
    from_m: float | None = None
    to_m: float | None = None
    limit: int = 10_000
    stage: str | None = None
    current: bool | None = None

    @staticmethod
    def from_params(params: Mapping[str, str]) -> HistoryFilter:
        """Parse selector parameters (``vehicle=..;kind=..;since_ns=..``); ValueError names one.

        ``stage`` is one of :data:`~railfbg.alerts.schema.STAGES`; ``current`` is true/false
        (also 1/0, yes/no): the alerts that stand now, or those that do not.
        """
        for k in params:
            if k not in _KNOWN and not k.startswith("_"):
                raise ValueError(f"unknown history parameter {k!r} (known: {sorted(_KNOWN)})")

        def num(name: str, conv: type[int] | type[float]) -> Any:
            v = params.get(name)
            if v is None or v == "":
                return None
            try:
                return conv(v)
            except ValueError:
                raise ValueError(f"history parameter {name}={v!r} is not a number") from None

        kind = params.get("kind") or None
        if kind is not None and kind not in KINDS:
            raise ValueError(f"history parameter kind={kind!r} is not one of {KINDS}")
        stage = params.get("stage") or None
        if stage is not None and stage not in STAGES:
            raise ValueError(f"history parameter stage={stage!r} is not one of {STAGES}")
        current_text = (params.get("current") or "").lower()
        if current_text not in ("", "true", "1", "yes", "false", "0", "no"):
            raise ValueError(f"history parameter current={current_text!r} must be true or false")
        return HistoryFilter(
            fleet=params.get("fleet") or None,
            vehicle=params.get("vehicle") or None,
            kind=kind,
            since_ns=num("since_ns", int),
            until_ns=num("until_ns", int),
            from_m=num("from_m", float),
            to_m=num("to_m", float),
            limit=num("limit", int) or 10_000,
            stage=stage,
            current=None if not current_text else current_text in ("true", "1", "yes"),
        )

    def where(self, lifecycle: bool = True) -> tuple[str, list[Any]]:
        """SQL WHERE clause and its arguments, over ``alerts AS a`` (values are bound, never
        formatted in).

        ``lifecycle`` False: the table has no stage/revises columns (a file from before schema
        version 2 opened read-only), so every row is a final alert that nothing revises.
        """
        clauses: list[str] = []
        args: list[Any] = []
        for r in RULES:
            val = getattr(self, r.field)
            if val is None:
                continue
            col = "'final'" if r.column == "stage" and not lifecycle else f"a.{r.column}"
            clauses.append(f"{col} {r.op} ?")
            args.append(val)
        if self.current is not None:
            stands = _STANDS if lifecycle else "1"
            clauses.append(stands if self.current else f"NOT {stands}")
        return (" WHERE " + " AND ".join(clauses)) if clauses else "", args

    def matches(self, row: Row, revised_by: str | None = None) -> bool:
        """Whether ``row`` (concluded by the alert ``revised_by``, None if nothing concludes it)
        passes: the same answer :meth:`where` gives in the store."""
        for r in RULES:
            val = getattr(self, r.field)
            if val is not None and not _OPS[r.op](getattr(row, r.column), val):
                return False
        if self.current is not None:
            stands = revised_by is None and row.stage != "withdrawn"
            if stands != self.current:
                return False
        return True
