"""Identity on the wire: Ed25519 keys, the fleet roster, signed envelopes (docs/design.md, Trust).

Every state, beacon, truth and e-stop a node publishes is an **envelope**, a msgpack array::

    [signer, body, signature]      signer: str, body: bin (the message's msgpack map), signature: bin

``signature`` is the Ed25519 signature (64 bytes, PyNaCl) of the **signed bytes**::

    b"tether/sig/1\\x00" + key expression (UTF-8) + b"\\x00" + body

so a message replayed on another key fails (a beacon is signed as the state it copies, on the
robot's ``state`` key). An empty signature is an unsigned envelope (insecure mode only).

Files (TOML, both written by ``tether keys``, :func:`make_fleet`):

- **key file** (one per robot or operator, mode 0600)::

      id = "r1"
      role = "robot"                                  # robot | operator
      private_key = "ed25519:<base64 of the 32-byte seed>"

- **roster** (the fleet's public keys, the same file on every node)::

      version = 1
      [robots]
      r1 = "ed25519:<base64 of the 32-byte public key>"
      [operators]
      operator = "ed25519:..."

A robot id not in ``[robots]`` is never believed (``unknown_sender``); only ``[operators]``
keys may release an e-stop. :class:`Trust` is what a transport holds: its own signing
identity (None: it signs nothing) and the roster (None: **insecure**, nothing is verified).

**Pair MACs** (datagram states only). A state a robot sends as a datagram to one known robot
may carry, in place of the signature, a 16-byte BLAKE2b MAC of the same signed bytes under a
key only the two of them hold (:meth:`Trust.pair_key`: X25519 of their Ed25519 keys converted
to Curve25519, libsodium's conversion, hashed with both ids): checking one costs ~2 us where
an Ed25519 verification costs 50-100, which is what lets 50 agents share two cores. Only
the two robots can make it, so a third party cannot forge or redirect it; the receiver
cannot prove it to anyone else (no non-repudiation), which nothing needs: the signed copy
goes out on Zenoh for the monitor and the tools. Receivers accept a MAC only when told to
(``pair_mac``: the datagram path), never on a Zenoh key.
"""
from __future__ import annotations

import base64
import hashlib
import hmac
import os
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import msgpack
from nacl.bindings import crypto_scalarmult
from nacl.exceptions import BadSignatureError
from nacl.signing import SigningKey, VerifyKey
from pydantic import ConfigDict, Field, ValidationError

from agent.errors import InputError, describe_validation_error
from agent.schema import Section

SIGNATURE_DOMAIN = b"tether/sig/1\x00"
"""First bytes of everything tether signs (no other protocol's signature can be taken for one)."""
KEY_PREFIX = "ed25519:"
"""How a key is written in a key file or roster: this prefix, then standard base64."""
PAIR_MAC_BYTES = 16
"""Length of a pair MAC (BLAKE2b-128); a signature is 64 bytes."""
PAIR_KEY_PERSON = b"tether-pair-v1"
"""BLAKE2b personalisation of pair keys (domain separation from every other hash)."""
ROSTER_VERSION = 1
Role = Literal["robot", "operator"]

ENVELOPE_REASONS = ("undecodable", "unsigned", "unknown_sender", "bad_signature", "id_mismatch")
"""Why :meth:`Trust.open` refuses an envelope (see agent.messages.REJECTION_REASONS)."""


def signed_bytes(key_expr: str, body: bytes) -> bytes:
    """What is signed for ``body`` published on ``key_expr``."""
    return SIGNATURE_DOMAIN + key_expr.encode() + b"\x00" + body


def _encode_key(raw: bytes) -> str:
    return KEY_PREFIX + base64.b64encode(raw).decode()


def _decode_key(text: Any, what: str) -> bytes:
    """The 32 raw bytes of a key written as ``ed25519:BASE64``; ValueError naming ``what``."""
    if not isinstance(text, str) or not text.startswith(KEY_PREFIX):
        raise ValueError(f"{what}: not a key of the form {KEY_PREFIX}BASE64")
    try:
        raw = base64.b64decode(text[len(KEY_PREFIX):], validate=True)
    except Exception:
        raise ValueError(f"{what}: not valid base64") from None
    if len(raw) != 32:
        raise ValueError(f"{what}: an Ed25519 key is 32 bytes, this one {len(raw)}")
    return raw


# ------------------------------------------------------------------ identities and roster


@dataclass(frozen=True)
class SigningIdentity:
    """A node's private key and the name it signs as (a robot id or an operator name)."""

    id: str
    role: Role
    signing_key: SigningKey = field(repr=False)

    @classmethod
    def generate(cls, identity: str, role: Role) -> "SigningIdentity":
        return cls(identity, role, SigningKey.generate())

    @property
    def public_key(self) -> VerifyKey:
        return self.signing_key.verify_key

    @property
    def public_text(self) -> str:
        """The public key as the roster writes it."""
        return _encode_key(bytes(self.public_key))

    def sign(self, key_expr: str, body: bytes) -> bytes:
        """The 64-byte signature of ``body`` on ``key_expr``."""
        return self.signing_key.sign(signed_bytes(key_expr, body)).signature


@dataclass(frozen=True)
class Roster:
    """The fleet's public keys: robot id -> key, operator name -> key."""

    robots: dict[str, VerifyKey]
    operators: dict[str, VerifyKey]

    def texts(self) -> dict[str, dict[str, str]]:
        return {"robots": {r: _encode_key(bytes(k)) for r, k in sorted(self.robots.items())},
                "operators": {o: _encode_key(bytes(k)) for o, k in sorted(self.operators.items())}}


def mac_for_pair(pair_key: bytes, key_expr: str, body: bytes) -> bytes:
    """The 16-byte MAC of ``body`` on ``key_expr`` under ``pair_key`` (the signed bytes,
    as a signature would cover)."""
    return hashlib.blake2b(signed_bytes(key_expr, body), key=pair_key, digest_size=PAIR_MAC_BYTES).digest()


def verify(public_key: VerifyKey, key_expr: str, body: bytes, signature: bytes) -> bool:
    """``signature`` is ``public_key``'s signature of ``body`` on ``key_expr``."""
    try:
        public_key.verify(signed_bytes(key_expr, body), signature)
        return True
    except (BadSignatureError, ValueError, TypeError):
        return False


# ------------------------------------------------------------------ envelopes


def seal(identity: SigningIdentity | None, signer: str, key_expr: str, body: bytes) -> bytes:
    """The envelope of ``body`` on ``key_expr``: signed by ``identity``, unsigned without one."""
    signature = identity.sign(key_expr, body) if identity is not None else b""
    return msgpack.packb([signer, body, signature], use_bin_type=True)


def open_envelope(payload: bytes, max_bytes: int) -> tuple[str, bytes, bytes] | str:
    """``(signer, body, signature)``, or why not: ``unsigned`` for a bare msgpack map (a
    message without an envelope), ``undecodable`` for anything else. Never raises."""
    try:
        raw = msgpack.unpackb(payload, raw=False, use_list=False, strict_map_key=True, max_str_len=max_bytes,
                              max_bin_len=max_bytes, max_array_len=2048, max_map_len=64, max_ext_len=max_bytes)
    except Exception:  # msgpack raises several types
        return "undecodable"
    if isinstance(raw, dict):
        return "unsigned"
    if (not isinstance(raw, tuple) or len(raw) != 3 or not isinstance(raw[0], str)
            or not isinstance(raw[1], bytes) or not isinstance(raw[2], bytes)):
        return "undecodable"
    return raw[0], raw[1], raw[2]


@dataclass(frozen=True)
class Opened:
    """An envelope that passed :meth:`Trust.open`: its body, who signed it (``verified``
    False: not checked, insecure mode) and the signer's claimed name."""

    body: bytes
    signer: str
    verified: bool


class Trust:
    """What one node believes and how it signs.

    :param identity: this node's key (None: publishes unsigned envelopes).
    :param roster: the fleet's public keys (None: insecure, every envelope is believed
        unverified, signed or not).
    """

    def __init__(self, identity: SigningIdentity | None = None, roster: Roster | None = None) -> None:
        self.identity = identity
        self.roster = roster
        self._pair_keys: dict[str, bytes | None] = {}

    @classmethod
    def insecure(cls) -> "Trust":
        return cls(None, None)

    @property
    def secure(self) -> bool:
        return self.roster is not None

    def describe(self) -> dict[str, Any]:
        """For the log: who this node signs as and what it verifies against."""
        return {"secure": self.secure, "signs_as": self.identity.id if self.identity else None,
                "robots": len(self.roster.robots) if self.roster else None,
                "operators": sorted(self.roster.operators) if self.roster else None}

    def seal(self, key_expr: str, body: bytes, signer: str | None = None) -> bytes:
        """``body`` on ``key_expr`` in an envelope, signed by this node's key if it has one."""
        name = signer if signer is not None else (self.identity.id if self.identity else "")
        return seal(self.identity, name, key_expr, body)

    def pair_key(self, robot_id: str) -> bytes | None:
        """The 32-byte key this robot shares with robot ``robot_id`` alone (None: no own key,
        an operator's, insecure, a robot not in the roster, or a roster key that is no usable
        curve point).
        Both ends compute the same: BLAKE2b over X25519(own secret, its public key) and the
        two ids in sorted order. Computed once per robot (~100 us), then cached."""
        cached = self._pair_keys.get(robot_id, b"")
        if cached != b"":
            return cached
        key = None
        public_key = self.roster.robots.get(robot_id) if self.roster is not None else None
        if (self.identity is not None and self.identity.role == "robot" and public_key is not None
                and robot_id != self.identity.id):  # between two robots only
            try:
                shared = crypto_scalarmult(bytes(self.identity.signing_key.to_curve25519_private_key()),
                                           bytes(public_key.to_curve25519_public_key()))
                first, second = sorted((self.identity.id, robot_id))
                key = hashlib.blake2b(shared + b"\x00" + first.encode() + b"\x00" + second.encode(),
                                      digest_size=32, person=PAIR_KEY_PERSON).digest()
            except Exception:  # a key that is not a valid point: fall back to signatures
                key = None
        self._pair_keys[robot_id] = key
        return key

    def seal_for(self, robot_id: str, key_expr: str, body: bytes) -> bytes | None:
        """``body`` on ``key_expr`` in an envelope for robot ``robot_id`` only, its pair MAC
        in place of the signature (None if there is no pair key: seal it instead)."""
        key = self.pair_key(robot_id)  # None without an own robot key and a roster
        if key is None:
            return None
        return msgpack.packb([self.identity.id, body, mac_for_pair(key, key_expr, body)], use_bin_type=True)

    def pair_sealer(self, key_expr: str, body: bytes) -> Callable[[str], bytes | None]:
        """``seal_for`` of one ``body`` on ``key_expr`` for many robots: a function of the
        robot id giving the same bytes as ``seal_for(robot_id, key_expr, body)``, with the
        signed bytes and the envelope's head (everything before the MAC) made once. The
        sender's per-peer work is then one keyed BLAKE2b and one concatenation."""
        if self.identity is None or self.identity.role != "robot" or self.roster is None:
            return lambda robot_id: None
        signed = signed_bytes(key_expr, body)
        head = msgpack.packb([self.identity.id, body, bytes(PAIR_MAC_BYTES)], use_bin_type=True)[:-PAIR_MAC_BYTES]

        def sealed_for(robot_id: str) -> bytes | None:
            key = self.pair_key(robot_id)
            if key is None:
                return None
            return head + hashlib.blake2b(signed, key=key, digest_size=PAIR_MAC_BYTES).digest()

        return sealed_for

    def knows_robot(self, robot_id: str) -> bool:
        """``robot_id`` may speak (always, in insecure mode)."""
        return self.roster is None or robot_id in self.roster.robots

    def open(self, key_expr: str, payload: bytes, *, robot: str | None = None, operator: bool = False,
             max_bytes: int = 64 * 1024, pair_mac: bool = False) -> Opened | str:
        """Check an envelope heard on ``key_expr``: from robot ``robot`` (the id of the key
        expression: the signer must be that robot) or, with ``operator``, from any operator
        of the roster; with ``pair_mac``, a robot's pair MAC for this node is as good as its
        signature. Returns :class:`Opened` or a reason of :data:`ENVELOPE_REASONS`.
        Cheap checks first (shape, roster membership), then the signature. Never raises."""
        opened = open_envelope(payload, max_bytes)
        if self.roster is None and opened == "unsigned":
            return Opened(payload, "", False)  # insecure: a bare message map is believed too
        if isinstance(opened, str):
            return opened
        signer, body, signature = opened
        if self.roster is None:
            return Opened(body, signer, False)
        if robot is not None and signer != robot:
            return "id_mismatch"
        keys = self.roster.operators if operator else self.roster.robots
        public_key = keys.get(signer)
        if public_key is None:
            return "unknown_sender"
        if not signature:
            return "unsigned"
        if pair_mac and not operator and len(signature) == PAIR_MAC_BYTES:
            key = self.pair_key(signer)
            if key is None or not hmac.compare_digest(mac_for_pair(key, key_expr, body), signature):
                return "bad_signature"
            return Opened(body, signer, True)
        if not verify(public_key, key_expr, body, signature):
            return "bad_signature"
        return Opened(body, signer, True)


# ------------------------------------------------------------------ files


class _KeyFile(Section):
    model_config = ConfigDict(extra="forbid", frozen=True)

    id: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")
    role: Role
    private_key: str


class _RosterFile(Section):
    version: Literal[1] = ROSTER_VERSION
    robots: dict[str, str] = Field(default_factory=dict)
    operators: dict[str, str] = Field(default_factory=dict)


def _read(path: str | Path, what: str) -> tuple[Path, dict[str, Any]]:
    path = Path(path)
    try:
        return path, tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: no such {what} (make one with `tether keys new`)") from None
    except (OSError, UnicodeDecodeError) as error:
        raise InputError(f"{path}: cannot read {what}: {error}") from None
    except tomllib.TOMLDecodeError as error:
        raise InputError(f"{path}: not a valid TOML {what}: {error}") from None


def load_key(path: str | Path) -> SigningIdentity:
    """Read a key file; InputError naming the file and key otherwise."""
    path, data = _read(path, "key file")
    try:
        parsed = _KeyFile.model_validate(data)
        seed = _decode_key(parsed.private_key, "private_key")
    except ValidationError as error:
        raise InputError(describe_validation_error(str(path), error)) from None
    except ValueError as error:
        raise InputError(f"{path}: {error}") from None
    return SigningIdentity(parsed.id, parsed.role, SigningKey(seed))


def load_roster(path: str | Path) -> Roster:
    """Read a roster; InputError naming the file and the entry otherwise."""
    path, data = _read(path, "roster")
    try:
        parsed = _RosterFile.model_validate(data)
    except ValidationError as error:
        raise InputError(describe_validation_error(str(path), error)) from None
    from agent.transport.keys import checked_key_chunk

    tables: dict[str, dict[str, VerifyKey]] = {"robots": {}, "operators": {}}
    for table, entries in (("robots", parsed.robots), ("operators", parsed.operators)):
        for name, text in entries.items():
            try:
                checked_key_chunk("name", name)
                tables[table][name] = VerifyKey(_decode_key(text, f"{table}.{name}"))
            except ValueError as error:
                message = str(error) if str(error).startswith(table) else f"{table}.{name}: {error}"
                raise InputError(f"{path}: {message}") from None
    return Roster(tables["robots"], tables["operators"])


def write_key(path: Path, identity: SigningIdentity) -> None:
    """Write ``identity`` as a key file readable by its owner only (0600)."""
    seed = _encode_key(bytes(identity.signing_key))
    text = (f"# tether signing key of {identity.role} {identity.id}: keep it secret (docs/design.md, Trust)\n"
            f'id = "{identity.id}"\nrole = "{identity.role}"\nprivate_key = "{seed}"\n')
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, "w") as handle:
        handle.write(text)
    os.chmod(path, 0o600)


def roster_text(roster: Roster) -> str:
    texts = roster.texts()
    lines = ["# tether fleet roster: robot id -> public key, operator -> public key (docs/design.md, Trust)",
             f"version = {ROSTER_VERSION}", "", "[robots]"]
    lines += [f'"{name}" = "{key}"' for name, key in texts["robots"].items()]  # quoted: ids may hold "."
    lines += ["", "[operators]"]
    lines += [f'"{name}" = "{key}"' for name, key in texts["operators"].items()]
    return "\n".join(lines) + "\n"


def write_roster(path: Path, roster: Roster) -> None:
    path.write_text(roster_text(roster))


@dataclass(frozen=True)
class Fleet:
    """What :func:`make_fleet` wrote: the roster's path and every key file by name."""

    directory: Path
    roster: Path
    keys: dict[str, Path]

    def key(self, name: str) -> Path:
        return self.keys[name]


def make_fleet(directory: Path, robots: list[str], operators: list[str] = ("operator",), *,
               keep: bool = True) -> Fleet:
    """Keys for ``robots`` and ``operators`` in ``directory`` (``NAME.key``, 0600) and the roster
    of all of them (``roster.toml``). With ``keep``, key files that exist are kept (their public
    keys go into the roster), so rerunning adds robots; otherwise they are made anew."""
    from agent.transport.keys import checked_key_chunk

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    names = [(checked_key_chunk("robot id", r), "robot") for r in robots]
    names += [(checked_key_chunk("operator", o), "operator") for o in operators]
    seen: set[str] = set()
    tables: dict[str, dict[str, VerifyKey]] = {"robot": {}, "operator": {}}
    paths: dict[str, Path] = {}
    for name, role in names:
        if name in seen:
            raise InputError(f"{name}: named twice (robot ids and operator names share the key files)")
        seen.add(name)
        path = directory / f"{name}.key"
        if keep and path.exists():
            identity = load_key(path)
            if identity.role != role:
                raise InputError(f"{path}: a key of {identity.role} {identity.id}, wanted {role} {name}")
        else:
            identity = SigningIdentity.generate(name, role)  # type: ignore[arg-type]
            write_key(path, identity)
        tables[role][name] = identity.public_key
        paths[name] = path
    roster_path = directory / "roster.toml"
    write_roster(roster_path, Roster(tables["robot"], tables["operator"]))
    return Fleet(directory, roster_path, paths)


# ------------------------------------------------------------------ config


class TrustConfig(Section):
    """``[trust]`` of a robot config: the robot's key and the fleet roster (``tether keys``),
    or ``insecure = true`` (nothing signed, nothing verified: experiments only, loud in logs)."""

    key: Path | None = None
    """This robot's key file (its ``id`` must be the robot's)."""
    roster: Path | None = None
    """The fleet roster (robot id -> public key, operator keys)."""
    insecure: bool = False
    """Sign nothing and believe every message: anyone on the network can speak for any robot."""


def load_trust(config: TrustConfig, robot_id: str | None, source: str = "[trust]",
               role: Role = "robot") -> Trust:
    """The :class:`Trust` of a node named ``robot_id`` (None: a node that signs nothing, e.g.
    the monitor) from its ``[trust]``: InputError when a file is missing or broken, the key
    is another node's, or the key does not match the roster. Neither key nor roster nor
    ``insecure``: InputError (secure by default)."""
    if config.insecure:
        if config.key is not None or config.roster is not None:
            raise InputError(f"{source}: insecure = true with a key or roster: choose one")
        return Trust.insecure()
    needs_key = robot_id is not None
    if config.roster is None or (needs_key and config.key is None):
        missing = " and ".join(n for n, v in (("key", config.key if needs_key else 1), ("roster", config.roster))
                               if v is None)
        raise InputError(f"{source}: no {missing}: every message is signed and verified (make them with "
                         "`tether keys new`), or set insecure = true (--insecure) for an experiment")
    roster = load_roster(config.roster)
    identity = None
    if config.key is not None:
        identity = load_key(config.key)
        if robot_id is not None and identity.id != robot_id:
            raise InputError(f"{config.key}: the key of {identity.id!r}, not of {robot_id!r}")
        if identity.role != role:
            article = "an" if role == "operator" else "a"
            raise InputError(f"{config.key}: a key of {identity.role} {identity.id!r}, wanted {article} {role}'s")
        table = roster.robots if role == "robot" else roster.operators
        if table.get(identity.id) is None or bytes(table[identity.id]) != bytes(identity.public_key):
            raise InputError(f"{config.key}: its public key is not the roster's entry {role}s.{identity.id} "
                             f"in {config.roster}")
    return Trust(identity, roster)
