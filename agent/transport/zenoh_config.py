"""How to join the Zenoh network: :class:`TransportConfig` and its translation into a
``zenoh.Config`` (:func:`build_zenoh_config`), TLS files included (:class:`TlsConfig`).

The ``[transport]`` table of a robot config (docs/robot-config.example.toml) is a
:class:`TransportConfig`; ``tether router`` and ``tether estop`` build theirs from flags.

Environment (every process: agent, router, monitor, estop), as rmw_zenoh's
``ZENOH_SESSION_CONFIG_URI`` and ``ZENOH_CONFIG_OVERRIDE``:

- ``TETHER_ZENOH_CONFIG=FILE.json5``: the Zenoh configuration file to start from when the
  config or the command line names none;
- ``TETHER_ZENOH_CONFIG_OVERRIDE='KEY=VALUE;KEY=VALUE'``: Zenoh settings applied last, over
  everything else; KEY a Zenoh config path, VALUE JSON5, e.g.
  ``'mode="client";connect/endpoints=["tcp/10.0.0.1:7447"];scouting/multicast/enabled=false'``;
- ``RUST_LOG`` (e.g. ``zenoh=info``): Zenoh's own log on stderr (off by default).

A malformed value is bad input: ValueError naming the variable (exit status 2).
"""
from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any, Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator

from agent.ranges import bounded
from agent.transport.datagrams import DatagramConfig
from agent.transport.faults import FaultConfig

CONFIG_ENV = "TETHER_ZENOH_CONFIG"
OVERRIDE_ENV = "TETHER_ZENOH_CONFIG_OVERRIDE"
_zenoh_log_started = False

ENDPOINT_PATTERN = r"^[a-z0-9]+/\S+$"
"""A Zenoh endpoint: ``PROTOCOL/ADDRESS``, e.g. ``tcp/127.0.0.1:7447``."""

BEST_EFFORT_PATH = {"udp": "rel=1;mixed_rel=1", "quic": "mixed_rel=1"}
"""Endpoint metadata of the second link of every pair of tether nodes, a QUIC connection
whose unreliable datagrams (RFC 9221) carry the best-effort publications: states and
beacons, so a lost state stays lost instead of holding back every later one as on TCP.
``udp/...?rel=1`` is QUIC without TLS; ``quic/...`` is QUIC with the
``transport/link/tls`` certificates, datagrams included (encrypted and authenticated).
docs/design.md, Wire format: two links per pair."""


def swarm_endpoints(host: str, port: int, tls: bool = False) -> tuple[str, str]:
    """The two endpoints a tether node listens on (and others connect to), both on ``port``:
    ``tcp/HOST:PORT`` (``tls/`` with ``tls``) for everything reliable (declarations,
    liveliness, queries, the e-stop, truths; TCP comes up fast through loss and a killed
    process's socket closes at once) and ``udp/HOST:PORT?rel=1;mixed_rel=1`` (``quic/`` with
    ``tls``) whose QUIC datagrams carry states and beacons. Needs ``max_links`` >= 2 on both
    sides (the default when an endpoint is QUIC); until the QUIC link is up, states ride the TCP link. An IPv6 host
    is bracketed."""
    if not 0 <= port <= 65535:
        raise ValueError(f"port must be in [0, 65535], got {port}")
    address = f"[{host}]" if ":" in host and not host.startswith("[") else host
    reliable, best_effort = ("tls", "quic") if tls else ("tcp", "udp")
    return f"{reliable}/{address}:{port}", f"{best_effort}/{address}:{port}?{BEST_EFFORT_PATH[best_effort]}"


def is_quic(endpoint: str) -> bool:
    """The endpoint is a QUIC link (``quic/...``, or ``udp/...`` with ``rel=1``)."""
    protocol, _, rest = endpoint.partition("/")
    metadata = rest.partition("?")[2].split(";")
    return protocol == "quic" or (protocol == "udp" and "rel=1" in metadata)


class TlsConfig(BaseModel):
    """TLS files handed to Zenoh as ``transport/link/tls/*`` (use ``tls/host:port``
    endpoints). Paths must exist when the session is opened."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    root_ca_certificate: Path | None = None
    """CA certificate that signed the other side's certificate (PEM)."""
    listen_certificate: Path | None = None
    """This node's certificate when it listens (PEM)."""
    listen_private_key: Path | None = None
    """Private key of ``listen_certificate`` (PEM)."""
    connect_certificate: Path | None = None
    """This node's certificate when it connects, for mutual TLS (PEM)."""
    connect_private_key: Path | None = None
    """Private key of ``connect_certificate`` (PEM)."""
    enable_mtls: bool | None = None
    """Require certificates from both sides."""
    verify_name_on_connect: bool | None = None
    """Check the server certificate's name against the endpoint's host name."""


class TransportConfig(BaseModel):
    """How to join the Zenoh network. Defaults: peer mode with multicast scouting (one
    host, a Compose network); fleets use explicit endpoints and a router."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["peer", "client", "router"] = "peer"
    """Zenoh node kind."""
    connect: tuple[str, ...] = ()
    """Endpoints to connect to, e.g. ``tcp/10.0.0.1:7447`` or ``tls/router.local:7447``."""
    listen: tuple[str, ...] = ()
    """Endpoints to listen on (empty: Zenoh's default for the mode)."""
    multicast_scouting: bool = True
    """Find peers and routers by UDP multicast."""
    tls: TlsConfig | None = None
    """TLS files, passed through to Zenoh."""
    lease_s: bounded(0.0, 3600.0, "s", low_open=True) | None = None
    """Link lease, seconds: a silent peer is declared gone after this (Zenoh default 10 s).
    Over TCP alone a killed process's socket closes and it is gone at once; with a QUIC link
    (:func:`swarm_endpoints`) the session lasts until that link's lease runs out (no socket
    closes for UDP). On a lossy radio keep it well above the longest outage."""
    max_links: bounded(1, 8, integer=True) | None = None
    """Links per peer (Zenoh ``transport/unicast/max_links``). None: 2 when some listen or
    connect endpoint is QUIC (``udp/...?rel=1`` or ``quic/...``: tether's second link per
    pair, :func:`swarm_endpoints`), else Zenoh's default (1). Links after the first are
    authenticated to their session by Zenoh's multilink key exchange."""
    config_file: Path | None = None
    """A Zenoh JSON5 configuration file to start from; the fields above override it."""
    access_control: Path | None = None
    """A JSON5 file holding Zenoh's ``access_control`` section (``tether keys acl``), loaded
    by this node: every node enforces the fleet's ACL, not the router alone (agent/acl.py)."""
    overrides: dict[str, Any] = Field(default_factory=dict)
    """Extra Zenoh settings, key path -> JSON value, e.g. ``{"transport/unicast/lowlatency": true}``."""
    faults: FaultConfig = FaultConfig()
    """Deliberate degradation of received states (off by default)."""
    datagrams: DatagramConfig | None = None
    """States and beacons as UDP datagrams to these peers instead of Zenoh samples
    (agent.transport.datagrams: a lost state stays lost). None: over Zenoh."""

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints_look_like_endpoints(cls, endpoints: tuple[str, ...]) -> tuple[str, ...]:
        pattern = re.compile(ENDPOINT_PATTERN)
        for endpoint in endpoints:
            if not pattern.match(endpoint):
                raise ValueError(f"endpoint {endpoint!r} is not of the form PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447")
        return endpoints


def build_zenoh_config(config: TransportConfig) -> zenoh.Config:
    """Translate a :class:`TransportConfig` into a ``zenoh.Config``.

    Raises ValueError naming the file or setting if the base file or a TLS file is missing
    or Zenoh refuses a value.
    """
    _start_zenoh_log()
    config_file, source = config.config_file, "Zenoh config file"
    if config_file is None and os.environ.get(CONFIG_ENV):
        config_file, source = Path(os.environ[CONFIG_ENV]), f"{CONFIG_ENV}: Zenoh config file"
    if config_file is not None:
        if not config_file.is_file():
            raise ValueError(f"{source} {config_file} does not exist")
        try:
            zenoh_config = zenoh.Config.from_file(str(config_file))
        except Exception as error:
            raise ValueError(f"{source} {config_file}: {error}") from error
    else:
        zenoh_config = zenoh.Config()

    def insert(key: str, value: Any) -> None:
        try:
            zenoh_config.insert_json5(key, json.dumps(value))
        except Exception as error:
            raise ValueError(f"Zenoh setting {key} = {value!r}: {error}") from error

    insert("mode", config.mode)
    if config.connect:
        insert("connect/endpoints", list(config.connect))
    if config.listen:
        insert("listen/endpoints", list(config.listen))
    insert("scouting/multicast/enabled", config.multicast_scouting)
    if config.lease_s is not None:
        insert("transport/link/tx/lease", int(round(config.lease_s * 1000)))
    max_links = config.max_links
    if max_links is None and any(is_quic(e) for e in (*config.connect, *config.listen)):
        max_links = 2
    if max_links is not None:
        insert("transport/unicast/max_links", max_links)
    if config.tls is not None:
        for name, value in config.tls.model_dump().items():
            if value is None:
                continue
            if isinstance(value, Path):
                if not value.is_file():
                    raise ValueError(f"TLS {name} file {value} does not exist")
                value = str(value)
            insert(f"transport/link/tls/{name}", value)
    if config.access_control is not None:
        try:
            text = config.access_control.read_text()
        except OSError as error:
            raise ValueError(f"access_control file {config.access_control}: {error}") from None
        try:
            zenoh_config.insert_json5("access_control", text)
        except Exception as error:
            raise ValueError(f"access_control file {config.access_control}: {error}") from error
    for key, value in config.overrides.items():
        insert(key, value)
    for key, text in environment_overrides():
        try:
            zenoh_config.insert_json5(key, text)
        except Exception as error:
            raise ValueError(f"{OVERRIDE_ENV}: {key}={text}: {' '.join(str(error).split())[:300]}") from None
    return zenoh_config


def environment_overrides(text: str | None = None) -> list[tuple[str, str]]:
    """``TETHER_ZENOH_CONFIG_OVERRIDE`` (or ``text``) as (key, JSON5 value) pairs, in order.
    Entries are separated by ``;`` outside quotes and brackets. ValueError naming the
    variable for an entry without ``KEY=``."""
    text = os.environ.get(OVERRIDE_ENV, "") if text is None else text
    entries, current, depth, quote = [], [], 0, ""
    for char in text:
        if quote:
            quote = "" if char == quote else quote
        elif char in "\"'":
            quote = char
        elif char in "[{":
            depth += 1
        elif char in "]}":
            depth -= 1
        elif char == ";" and depth == 0:
            entries.append("".join(current))
            current = []
            continue
        current.append(char)
    entries.append("".join(current))
    pairs = []
    for entry in (e.strip() for e in entries):
        if not entry:
            continue
        key, equals, value = entry.partition("=")
        if not equals or not key.strip() or not value.strip():
            raise ValueError(f"{OVERRIDE_ENV}: expected KEY=VALUE entries separated by ';', got {entry!r}")
        pairs.append((key.strip(), value.strip()))
    return pairs


def _start_zenoh_log() -> None:
    """Zenoh's own log on stderr, once per process, only when ``RUST_LOG`` asks for it."""
    global _zenoh_log_started
    if _zenoh_log_started or not os.environ.get("RUST_LOG"):
        return
    _zenoh_log_started = True
    zenoh.init_log_from_env_or("error")
