"""The OpenAPI 3.1 description of the dashboard's JSON API, served at ``/api/openapi.json``."""

from __future__ import annotations

from typing import Any

from railfbg import __version__
from railfbg.alerts.bounds import KINDS, SIDES, STAGES
from railfbg.dashboard.api import (
    DEFAULT_FEATURES,
    DEFAULT_LIMIT,
    LABEL_FILTERS,
    MAX_BODY_BYTES,
    MAX_FEATURES,
    MAX_LIMIT,
    SITE_SIDES,
)
from railfbg.dashboard.fleetmap import ORIGINS
from railfbg.dashboard.labels import MAX_BY, MAX_NOTE, STATUSES


def _q(name: str, schema: dict[str, Any], desc: str) -> dict[str, Any]:
    return {"name": name, "in": "query", "required": False, "schema": schema, "description": desc}


def _p(name: str, desc: str) -> dict[str, Any]:
    return {
        "name": name,
        "in": "path",
        "required": True,
        "schema": {"type": "string"},
        "description": desc + " (percent-encoded)",
    }


def _ok(ref: str, desc: str) -> dict[str, Any]:
    return {
        "description": desc,
        "content": {"application/json": {"schema": {"$ref": f"#/components/schemas/{ref}"}}},
    }


_ERR = {"$ref": "#/components/responses/Error"}
_SEG = {"type": "string", "pattern": "^[A-Za-z0-9_.-]{1,64}$"}
_BOOL = {"type": "string", "enum": ["true", "false"]}
_NS = {"type": "integer", "minimum": 0, "format": "int64"}
_NUM = {"type": "number"}
_NULLNUM = {"type": ["number", "null"]}

_ALERT_SUMMARY: dict[str, Any] = {
    "type": "object",
    "description": "An alert without its excerpt, with its site's id, confirmation and label.",
    "properties": {
        "seq": {"type": "integer", "description": "insertion number in the store (rowid)"},
        "key": {
            "type": "string",
            "description": "fleet/vehicle/id: the alert's identity (ids are per vehicle)",
        },
        "id": {"type": "string", "description": "the vehicle's id for it"},
        "fleet": {"type": "string"},
        "vehicle": {"type": "string"},
        "side": {"type": "string", "enum": list(SIDES)},
        "kind": {"type": "string", "enum": list(KINDS)},
        "stage": {
            "type": "string",
            "enum": list(STAGES),
            "description": "early: first look at a large impact, a conclusion follows; final: "
            "the full classification; withdrawn: the early alert it revises was no defect",
        },
        "revises": {
            "type": ["string", "null"],
            "description": "id of the early alert this one concludes",
        },
        "revised_by": {
            "type": ["string", "null"],
            "description": "id of the alert concluding this one (a concluded early alert is "
            "superseded by it)",
        },
        "revised_by_key": {
            "type": ["string", "null"],
            "description": "fleet/vehicle/id of the alert concluding this one",
        },
        "score": _NUM,
        "detected_ns": {**_NS, "description": "detection time, UTC ns"},
        "received_ns": {**_NS, "description": "when the collector stored it, UTC ns"},
        "odometer_m": _NUM,
        "lat_deg": _NULLNUM,
        "lon_deg": _NULLNUM,
        "speed_mps": _NUM,
        "model_version": {"type": "string"},
        "threshold_version": {"type": "string"},
        "site_id": {
            "type": ["string", "null"],
            "description": "fleet/vehicle/id of its site's first alert; null for an alert "
            "that does not stand (concluded or withdrawn)",
        },
        "confirmed": {"type": "boolean", "description": "its site was seen by >= 2 vehicles"},
        "label": {"type": ["string", "null"], "enum": [*STATUSES, None]},
    },
}

_LABEL: dict[str, Any] = {
    "type": "object",
    "properties": {
        "n": {"type": "integer"},
        "site_id": {"type": "string"},
        "fleet": {"type": "string"},
        "odometer_m": _NUM,
        "lat_deg": _NULLNUM,
        "lon_deg": _NULLNUM,
        "status": {"type": "string", "enum": list(STATUSES)},
        "note": {"type": "string"},
        "by": {"type": "string"},
        "labelled_ns": _NS,
        "alert_ids": {
            "type": "array",
            "items": {"type": "string"},
            "description": "the site's alerts then, as fleet/vehicle/id (bare ids in old labels)",
        },
    },
}

_SITE: dict[str, Any] = {
    "type": "object",
    "description": (
        "Alerts of several passes within the site radius (docs/alerts.md), counting only the "
        "alerts that stand: a concluded early alert is replaced by its conclusion, a "
        "withdrawal and its early alert add nothing, an early alert not yet concluded counts."
    ),
    "properties": {
        "site_id": {
            "type": "string",
            "description": "fleet/vehicle/id of the site's earliest alert",
        },
        "fleet": {"type": "string"},
        "odometer_m": _NUM,
        "lat_deg": _NULLNUM,
        "lon_deg": _NULLNUM,
        "kind": {"type": "string", "enum": list(KINDS)},
        "alerts": {"type": "integer"},
        "vehicles": {"type": "integer"},
        "vehicle_names": {"type": "array", "items": {"type": "string"}},
        "passes": {"type": "integer"},
        "confirmed": {"type": "boolean"},
        "max_score": _NUM,
        "first_ns": _NS,
        "last_ns": _NS,
        "alert_ids": {"type": "array", "items": {"type": "string"}},
        "alert_keys": {
            "type": "array",
            "items": {"type": "string"},
            "description": "the same alerts as fleet/vehicle/id (two vehicles may share an id)",
        },
        "label": {"oneOf": [{"$ref": "#/components/schemas/Label"}, {"type": "null"}]},
        "side": {
            "type": "string",
            "enum": list(SITE_SIDES),
            "description": "known: marked false alarm or known feature, or (unmarked or "
            "inspected) lying on a known feature of its fleet's map with no defect site of the "
            "map as near; defect otherwise",
        },
        "known_by": {
            "type": ["string", "null"],
            "enum": ["mark", "map", None],
            "description": "why it is on the known side (null on the defect side)",
        },
        "map_site": {
            "oneOf": [{"$ref": "#/components/schemas/MapSite"}, {"type": "null"}],
            "description": "the site of the fleet's map it lies on (within the map's tolerance)",
        },
        "reopened": {
            "type": "boolean",
            "description": "marked false alarm, known feature or repaired, and an alert was "
            "detected there after the mark: a defect again",
        },
    },
}

_MAP_SITE: dict[str, Any] = {
    "type": "object",
    "description": "A site of a fleet's track map (railfbg.detect.TrackMap).",
    "properties": {
        "fleet": {"type": "string"},
        "chainage_m": {**_NUM, "description": "m, the map's frame (line chainage)"},
        "rail": {"type": "string", "enum": ["left", "right", ""]},
        "kind": {"type": "string", "description": "asset kind, feature, crack or break"},
        "source": {
            "type": "string",
            "enum": [*ORIGINS, "defect"],
            "description": "asset register, learned from runs, marked by a person, or a "
            "defect site",
        },
        "runs_seen": {"type": "integer"},
        "runs_passed": {"type": "integer"},
        "confidence": {"type": "number", "minimum": 0, "maximum": 1},
        "first_seen_ns": {"type": ["integer", "null"], "description": "UTC ns"},
        "last_seen_ns": {"type": ["integer", "null"], "description": "UTC ns"},
    },
}

_MAP_SUMMARY: dict[str, Any] = {
    "type": "object",
    "description": "A fleet's map (table fleet_maps of the collector's file).",
    "properties": {
        "fleet": {"type": "string"},
        "version": {"type": "integer", "description": "+1 at every change; -1 unreadable"},
        "updated_ns": _NS,
        "runs": {"type": "integer"},
        "tolerance_m": _NUM,
        "features": {"type": "integer"},
        "by_source": {"type": "object", "additionalProperties": {"type": "integer"}},
        "defects": {"type": "integer"},
        "error": {"type": ["string", "null"], "description": "why the row is no map"},
    },
}

_SIGNAL: dict[str, Any] = {
    "type": "object",
    "description": (
        "Plot data: the excerpt's acceleration and the db3 cascade's four scales recomputed from "
        "it, aligned to the excerpt's samples (sample i at i / fs_hz s); null where a scale is "
        "still warming up or has no aligned value."
    ),
    "properties": {
        "fs_hz": _NUM,
        "t0_ns": _NS,
        "n": {"type": "integer"},
        "event_s": _NULLNUM,
        "wavelet": {"type": "string"},
        "threshold_unit": {"type": "string"},
        "accel_mps2": {"type": "array", "items": _NUM},
        "scales": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "level": {"type": "integer"},
                    "threshold": _NUM,
                    "delay": {"type": "integer"},
                    "warmup": {"type": "integer"},
                    "detail": {"type": "array", "items": _NULLNUM},
                    "thresholded": {"type": "array", "items": _NULLNUM},
                },
            },
        },
    },
}


def openapi_document() -> dict[str, Any]:
    """The API description as a JSON-ready dict."""
    alert_filters = [
        _q("fleet", _SEG, "only this fleet"),
        _q("vehicle", _SEG, "only this vehicle"),
        _q("kind", {"type": "string", "enum": list(KINDS)}, "only this kind"),
        _q("since_ns", _NS, "detected at or after (UTC ns)"),
        _q("until_ns", _NS, "detected at or before (UTC ns)"),
        _q("from_m", _NUM, "odometer at or beyond (m)"),
        _q("to_m", _NUM, "odometer at or before (m)"),
        _q("confirmed", _BOOL, "only alerts whose site is (not) confirmed by >= 2 vehicles"),
        _q("label", {"type": "string", "enum": list(LABEL_FILTERS)}, "site's current label"),
        _q("stage", {"type": "string", "enum": list(STAGES)}, "only this stage"),
        _q(
            "current",
            _BOOL,
            "true: only alerts that stand now (not concluded by another, not withdrawn); "
            "false: only those that do not",
        ),
        _q("before_seq", _NS, "only alerts stored before this seq (paging)"),
        _q("after_seq", _NS, "only alerts stored after this seq (what is new)"),
        _q(
            "limit",
            {"type": "integer", "minimum": 1, "maximum": MAX_LIMIT, "default": DEFAULT_LIMIT},
            "at most this many",
        ),
    ]
    return {
        "openapi": "3.1.0",
        "info": {
            "title": "railfbg wayside dashboard API",
            "version": __version__,
            "description": (
                "Read the alerts stored by `railfbg collect` and the fleet's sites, and mark "
                "sites. Every parameter is validated: anything malformed or unknown is a 400 "
                "with a message naming it. Reading needs no credentials; marking needs the "
                "bearer token or basic credentials when the server was started with them. "
                "See docs/dashboard.md."
            ),
        },
        "servers": [{"url": "/"}],
        "components": {
            "securitySchemes": {
                "bearer": {"type": "http", "scheme": "bearer"},
                "basic": {"type": "http", "scheme": "basic"},
            },
            "schemas": {
                "AlertSummary": _ALERT_SUMMARY,
                "AlertList": {
                    "type": "object",
                    "properties": {
                        "seq": {"type": "integer", "description": "newest seq in the store"},
                        "total": {"type": "integer"},
                        "matched": {"type": "integer"},
                        "alerts": {
                            "type": "array",
                            "items": {"$ref": "#/components/schemas/AlertSummary"},
                        },
                        "vehicles": {"type": "array", "items": {"type": "string"}},
                    },
                },
                "AlertDetail": {
                    "allOf": [
                        {"$ref": "#/components/schemas/AlertSummary"},
                        {
                            "type": "object",
                            "properties": {
                                "alert": {
                                    "type": "object",
                                    "description": "the stored alert (docs/alerts.md) "
                                    "without excerpt.samples",
                                },
                                "site": {
                                    "oneOf": [
                                        {"$ref": "#/components/schemas/Site"},
                                        {"type": "null"},
                                    ]
                                },
                                "signal": {"$ref": "#/components/schemas/Signal"},
                                "revises_alert": {
                                    "oneOf": [
                                        {"$ref": "#/components/schemas/AlertSummary"},
                                        {"type": "null"},
                                    ],
                                    "description": "the early alert this one concludes, if stored",
                                },
                                "revised_by_alert": {
                                    "oneOf": [
                                        {"$ref": "#/components/schemas/AlertSummary"},
                                        {"type": "null"},
                                    ],
                                    "description": "the alert concluding this one, if any",
                                },
                            },
                        },
                    ]
                },
                "Site": _SITE,
                "SiteList": {
                    "type": "object",
                    "properties": {
                        "seq": {"type": "integer"},
                        "total": {"type": "integer"},
                        "sites": {"type": "array", "items": {"$ref": "#/components/schemas/Site"}},
                        "maps": {
                            "type": "array",
                            "items": {"$ref": "#/components/schemas/FleetMap"},
                        },
                        "map_defects": {
                            "type": "array",
                            "items": {"$ref": "#/components/schemas/MapSite"},
                            "description": "defect sites of the maps no alert site lies on",
                        },
                    },
                },
                "MapSite": _MAP_SITE,
                "FleetMap": _MAP_SUMMARY,
                "FeatureList": {
                    "type": "object",
                    "properties": {
                        "maps": {
                            "type": "array",
                            "items": {"$ref": "#/components/schemas/FleetMap"},
                        },
                        "total": {"type": "integer"},
                        "matched": {"type": "integer"},
                        "features": {
                            "type": "array",
                            "items": {
                                "allOf": [
                                    {"$ref": "#/components/schemas/MapSite"},
                                    {
                                        "type": "object",
                                        "properties": {
                                            "alert_sites": {
                                                "type": "array",
                                                "items": {"type": "string"},
                                                "description": "site_ids of the alert sites "
                                                "shown as known because they lie on it",
                                            }
                                        },
                                    },
                                ]
                            },
                        },
                    },
                },
                "Signal": _SIGNAL,
                "Label": _LABEL,
                "LabelRequest": {
                    "type": "object",
                    "required": ["status"],
                    "additionalProperties": False,
                    "properties": {
                        "status": {"type": "string", "enum": list(STATUSES)},
                        "note": {"type": "string", "maxLength": MAX_NOTE},
                        "by": {"type": "string", "maxLength": MAX_BY},
                    },
                },
                "Error": {
                    "type": "object",
                    "properties": {
                        "error": {
                            "type": "object",
                            "properties": {
                                "status": {"type": "integer"},
                                "message": {"type": "string"},
                            },
                        }
                    },
                },
            },
            "responses": {
                "Error": {
                    "description": "bad request (400), unknown id (404), ...",
                    "content": {
                        "application/json": {"schema": {"$ref": "#/components/schemas/Error"}}
                    },
                }
            },
        },
        "paths": {
            "/api/health": {
                "get": {
                    "summary": "Store counters and whether marking needs credentials",
                    "responses": {"200": {"description": "ok"}},
                }
            },
            "/api/alerts": {
                "get": {
                    "summary": "Alerts, newest detection first",
                    "parameters": alert_filters,
                    "responses": {"200": _ok("AlertList", "alerts"), "400": _ERR},
                }
            },
            "/api/alerts/{fleet}/{vehicle}/{id}": {
                "get": {
                    "summary": "One alert: metadata, site and plot data",
                    "parameters": [
                        _p("fleet", "fleet"),
                        _p("vehicle", "vehicle that sent it"),
                        _p("id", "the vehicle's alert id"),
                    ],
                    "responses": {"200": _ok("AlertDetail", "the alert"), "404": _ERR},
                }
            },
            "/api/alerts/{id}": {
                "get": {
                    "summary": "One alert by bare id, when only one car sent that id",
                    "parameters": [_p("id", "alert id, or fleet/vehicle/id encoded")],
                    "responses": {
                        "200": _ok("AlertDetail", "the alert"),
                        "404": _ERR,
                        "409": _ERR,
                    },
                }
            },
            "/api/sites": {
                "get": {
                    "summary": "Sites by fleet and position along the line",
                    "parameters": [
                        _q("fleet", _SEG, "only this fleet"),
                        _q("vehicle", _SEG, "only sites this vehicle saw"),
                        _q("kind", {"type": "string", "enum": list(KINDS)}, "site kind"),
                        _q("confirmed", _BOOL, "seen by >= 2 vehicles or not"),
                        _q("label", {"type": "string", "enum": list(LABEL_FILTERS)}, "label"),
                        _q(
                            "side", {"type": "string", "enum": list(SITE_SIDES)}, "defects or known"
                        ),
                    ],
                    "responses": {"200": _ok("SiteList", "sites"), "400": _ERR},
                }
            },
            "/api/features": {
                "get": {
                    "summary": "Known features of the fleet maps, by fleet and chainage",
                    "parameters": [
                        _q("fleet", _SEG, "only this fleet"),
                        _q("source", {"type": "string", "enum": list(ORIGINS)}, "origin"),
                        _q("kind", {"type": "string", "maxLength": 64}, "only this kind"),
                        _q("from_m", _NUM, "chainage at or beyond (m)"),
                        _q("to_m", _NUM, "chainage at or before (m)"),
                        _q(
                            "limit",
                            {
                                "type": "integer",
                                "minimum": 1,
                                "maximum": MAX_FEATURES,
                                "default": DEFAULT_FEATURES,
                            },
                            "at most this many",
                        ),
                    ],
                    "responses": {"200": _ok("FeatureList", "known features"), "400": _ERR},
                }
            },
            "/api/sites/{site_id}": {
                "get": {
                    "summary": "One site with its alerts",
                    "parameters": [
                        _p("site_id", "site id: fleet/vehicle/id of its first alert, / as %2F")
                    ],
                    "responses": {"200": _ok("Site", "the site"), "404": _ERR},
                }
            },
            "/api/sites/{site_id}/label": {
                "post": {
                    "summary": "Mark a site inspected, confirmed defect, false alarm, known feature "
                    "or repaired",
                    "description": (
                        f"Body: a JSON object of at most {MAX_BODY_BYTES} bytes, Content-Type "
                        "application/json. Labels are kept as a history; a site shows the "
                        "latest. false_alarm and known_feature make the place a known feature "
                        "of the fleet's map, repaired clears a defect site there (the "
                        "collector folds them in)."
                    ),
                    "security": [{"bearer": []}, {"basic": []}, {}],
                    "parameters": [
                        _p("site_id", "site id: fleet/vehicle/id of its first alert, / as %2F")
                    ],
                    "requestBody": {
                        "required": True,
                        "content": {
                            "application/json": {
                                "schema": {"$ref": "#/components/schemas/LabelRequest"}
                            }
                        },
                    },
                    "responses": {
                        "201": _ok("Label", "stored"),
                        "400": _ERR,
                        "401": _ERR,
                        "403": _ERR,
                        "404": _ERR,
                        "413": _ERR,
                        "415": _ERR,
                    },
                }
            },
            "/api/labels": {
                "get": {
                    "summary": "Label history, newest first",
                    "parameters": [
                        _q("limit", {"type": "integer", "minimum": 1, "default": 1000}, "count")
                    ],
                    "responses": {"200": {"description": "{labels: [Label]}"}, "400": _ERR},
                }
            },
            "/api/labels/export": {
                "get": {
                    "summary": "Training feedback: one row per alert of each labelled site",
                    "parameters": [
                        _q("format", {"type": "string", "enum": ["jsonl", "csv"]}, "jsonl default")
                    ],
                    "responses": {
                        "200": {
                            "description": "JSON lines or CSV",
                            "content": {
                                "application/x-ndjson": {},
                                "text/csv": {},
                            },
                        },
                        "400": _ERR,
                    },
                }
            },
            "/api/events": {
                "get": {
                    "summary": "Server-sent events: `change` whenever alerts or labels change",
                    "responses": {"200": {"content": {"text/event-stream": {}}, "description": ""}},
                }
            },
            "/api/openapi.json": {
                "get": {"summary": "This document", "responses": {"200": {"description": ""}}}
            },
        },
    }
