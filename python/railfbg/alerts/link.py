"""How a railfbg process joins zenoh: mode, endpoints, TLS and user/password, all zenoh's own.

Everything here is passed through to zenoh's configuration (``zenoh.Config`` keys, see zenoh's
DEFAULT_CONFIG.json5). A zenoh config file (``config_file``, ``--zenoh-config``) is the base: a
field here overrides it only when it is set (not None), so a file's mode, endpoints and
scouting stay as written unless a flag names them. Without a file railfbg's defaults apply:
peer mode, no scouting, no listening, reconnect back-off up to 1 s.

``RUST_LOG`` (``RUST_LOG=debug railfbg collect ...``) turns on zenoh's own log on stderr, as
for any zenoh program: :meth:`LinkConfig.to_zenoh` initialises it from the environment.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import zenoh

#: railfbg's settings where neither a config file nor a field says otherwise.
DEFAULT_MODE = "peer"
DEFAULT_RETRY_MAX_MS = 1000


@dataclass
class LinkConfig:
    """Settings of one zenoh session; None leaves the setting to ``config_file`` (or, without
    one, to railfbg's default).

    ``mode`` is "peer" (default; an edge peer works without any router), "client" (through a
    zenohd router) or "router". ``retry_max_ms`` bounds the reconnect back-off: after a tunnel
    the link should come back within that time of the wayside being reachable again.
    """

    mode: str | None = None
    connect: list[str] | None = None
    listen: list[str] | None = None
    config_file: str | None = None
    user: str | None = None
    password: str | None = None
    dictionary_file: str | None = None
    tls_root_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    multicast_scouting: bool | None = None
    gossip_scouting: bool | None = None
    retry_max_ms: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def retry_max_s(self) -> float:
        """The reconnect back-off bound in seconds (railfbg's 1 s unless set)."""
        return (self.retry_max_ms if self.retry_max_ms is not None else DEFAULT_RETRY_MAX_MS) / 1e3

    def to_zenoh(self) -> zenoh.Config:
        """Build the zenoh.Config: the file (if any), then the fields that are set; ValueError
        names the file or the setting zenoh refused."""
        zenoh.try_init_log_from_env()  # type: ignore[no-untyped-call]  # RUST_LOG, as zenoh reads it
        if self.config_file:
            try:
                cfg: zenoh.Config = zenoh.Config.from_file(self.config_file)
            except Exception as exc:  # zenoh raises ZError: say which file
                raise ValueError(f"zenoh config {self.config_file}: {exc}") from None
        else:
            cfg = zenoh.Config()
        mode = self.mode if self.mode is not None or self.config_file else DEFAULT_MODE
        if mode is not None and mode not in ("peer", "client", "router"):
            raise ValueError(f"zenoh mode must be peer, client or router, got {mode!r}")
        items: list[tuple[str, Any]] = []
        if mode is not None:
            items.append(("mode", mode))
        base = self.config_file is None
        for key, value, default in (
            ("scouting/multicast/enabled", self.multicast_scouting, False),
            ("scouting/gossip/enabled", self.gossip_scouting, False),
        ):
            if value is not None or base:
                items.append((key, default if value is None else value))
        if self.retry_max_ms is not None or base:
            retry = self.retry_max_ms if self.retry_max_ms is not None else DEFAULT_RETRY_MAX_MS
            items.append(
                (
                    "connect/retry",
                    {
                        "period_init_ms": min(250, retry),
                        "period_max_ms": retry,
                        "period_increase_factor": 2,
                    },
                )
            )
        if self.connect:
            items.append(("connect/endpoints", self.connect))
        # An empty list means "do not listen": zenoh's default peer listens on a random port of
        # every interface, which an edge computer has no reason to open. A config file's own
        # listen endpoints are kept unless some are given here.
        if self.listen or base:
            items.append(("listen/endpoints", self.listen or []))
        usrpwd: dict[str, str] = {}
        if self.user is not None or self.password is not None:
            if not (self.user and self.password):
                raise ValueError("zenoh user/password authentication needs both user and password")
            usrpwd.update(user=self.user, password=self.password)
        if self.dictionary_file:
            usrpwd["dictionary_file"] = self.dictionary_file
        if usrpwd:
            items.append(("transport/auth/usrpwd", usrpwd))
        tls: dict[str, str] = {}
        if self.tls_root_ca:
            tls["root_ca_certificate"] = self.tls_root_ca
        if self.tls_cert and self.tls_key:
            tls["listen_certificate"] = self.tls_cert
            tls["listen_private_key"] = self.tls_key
            tls["connect_certificate"] = self.tls_cert
            tls["connect_private_key"] = self.tls_key
            tls["enable_mtls"] = "true" if self.tls_root_ca else "false"
        for k, v in tls.items():
            items.append((f"transport/link/tls/{k}", v == "true" if k == "enable_mtls" else v))
        items.extend(self.extra.items())
        for key, value in items:
            try:
                cfg.insert_json5(key, json.dumps(value))
            except Exception as exc:  # zenoh raises ZError; say which setting it was
                raise ValueError(f"zenoh config {key}={value!r}: {exc}") from None
        return cfg

    def describe(self) -> str:
        """The session's effective mode and endpoints, as zenoh will use them (file and fields
        merged), for start lines: "mode client, connect tcp/10.0.0.1:7447, listen -"."""
        cfg = self.to_zenoh()

        def get(key: str) -> Any:
            try:
                return json.loads(cfg.get_json(key))
            except Exception:  # a key this zenoh version does not have
                return None

        def endpoints(value: Any) -> str:
            if isinstance(value, dict):  # per-mode endpoints: {"router": [...], "peer": [...]}
                value = value.get(mode) or []
            return ", ".join(map(str, value)) if value else "-"

        mode = get("mode") or DEFAULT_MODE
        return (
            f"mode {mode}, connect {endpoints(get('connect/endpoints'))}, "
            f"listen {endpoints(get('listen/endpoints'))}"
        )
