"""Message bus: one small interface, two implementations.

``Bus`` is what services use: ``publish(key, payload)``, ``subscribe(key_expr, callback)``,
``subscribe_latest(key_expr)``, ``declare_liveliness(key)``, ``watch_liveliness(key_expr, callback)``,
``close()``; every bus is a context manager. Payloads are opaque ``bytes`` (see common.messages).

* ``ZenohBus`` wraps a ``zenoh.Session`` (``open_bus(...)`` builds one from the shared CLI flags).
* ``InMemoryBus`` — buses attached to one ``InMemoryHub`` see each other, as processes on one Zenoh
  network would; delivery is synchronous and deterministic, for unit tests of service logic.

User callbacks never raise into the bus: an exception is caught, counted in ``bus.callback_errors``
and logged (the first with its traceback, then a summary at 10, 100, 1000, ... errors).

Single-machine default (no flags, no router, no setup, no multicast)
--------------------------------------------------------------------
With no ``--connect``/``--listen`` (and no config file saying otherwise) every peer

* listens on the well-known hub endpoint ``tcp/127.0.0.1:7447`` *if it is free* (the first process
  started gets it; for the others the bind fails and is ignored: ``listen/exit_on_failure=false``),
* also listens on an ephemeral loopback port ``tcp/127.0.0.1:0``,
* connects to ``tcp/127.0.0.1:7447`` (retrying in the background until something listens there).

Gossip scouting (on by default, unicast over the established links) tells every peer the others'
ephemeral loopback locators, so they form a full mesh (Zenoh ``peer_to_peer`` routing). Hence sim,
N controllers and a monitor can be started in any order: all find each other through whoever holds
7447, and when that process exits the rest stay meshed through their ephemeral ports, and the next
process started takes 7447 over (the survivors keep retrying it with a backoff capped at 1 s, so a
newcomer joins the mesh within about a second).
Multicast scouting is off by default, so nothing is sent off the host; every listener is bound to
127.0.0.1. A client defaults to connecting to 7447, a router to listening on it. If a Zenoh router
(zenohd) already owns 7447, the peers simply connect to it, which also works.
Tested in tests/test_bus_zenoh.py::test_default_hub_* (on a free port instead of 7447).

Why this and not a fixed port per process: it needs no port allocation and survives any start order
and the exit of any single process. Costs: the process holding 7447 cannot reach "the hub" (it is
itself), so ``zenoh.open`` waits out Zenoh's scouting delay (~0.5 s), and it retries its refused
connect-to-self about once a second (a loopback handshake; with ``RUST_LOG=warn`` it logs "Attempt to
establish transport to itself" each time — harmless).

Sessions are always closed: ``close()``/``with``; a callback subscriber keeps a non-daemon Python
thread that blocks interpreter exit otherwise (observed with eclipse-zenoh 1.10), so as a safety net
an open ZenohBus also closes itself at interpreter shutdown before threads are joined.
"""

from __future__ import annotations

import json
import logging
import os
import re
import socket
import threading
import weakref
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, NamedTuple, Protocol

log = logging.getLogger("common.bus")

ZenohMode = Literal["peer", "client", "router"]
ZENOH_MODES: tuple[str, ...] = ("peer", "client", "router")
#: Well-known loopback endpoint every default peer tries to listen on and connects to.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: Ephemeral loopback listener advertised to the other peers through gossip.
EPHEMERAL_LOOPBACK = "tcp/127.0.0.1:0"
#: Reconnect backoff towards the hub endpoint in the default peer setup (zenoh default caps at 4 s).
HUB_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}

#: Longest exception text a callback error puts into a log line [characters].
MAX_LOGGED_CHARS = 300

SampleCallback = Callable[[str, bytes], None]
LivelinessCallback = Callable[[str, bool], None]


class BusError(Exception):
    """A bus operation failed (bad key expression, bus closed, session could not open)."""


class BusClosedError(BusError):
    """The bus was used after ``close()``."""


class BusConfigError(BusError):
    """The Zenoh configuration (flags or config file) is invalid or the session could not open."""


class BusSample(NamedTuple):
    """One received sample: the concrete key it was published on, and its payload."""

    key: str
    payload: bytes


class Subscription(Protocol):
    """Handle of a callback subscription or liveliness watch; ``close()`` is idempotent."""

    def close(self) -> None: ...


class LatestSubscription(Protocol):
    """Keeps only the newest sample (Zenoh ``RingChannel(1)``), right for states and setpoints.

    ``try_recv()``: the newest sample not yet returned by ``try_recv``/``latest``, else ``None``
    (older unread samples are discarded). ``latest()``: the newest sample received so far, read or
    not (``None`` before the first). Never blocks.
    """

    def try_recv(self) -> BusSample | None: ...

    def latest(self) -> BusSample | None: ...

    def close(self) -> None: ...


class LivelinessToken(Protocol):
    """A declared liveliness token; ``undeclare()`` is idempotent. Closing the bus undeclares it."""

    def undeclare(self) -> None: ...


class Bus(ABC):
    """Publish/subscribe + liveliness; see the module docstring."""

    @abstractmethod
    def publish(self, key: str, payload: bytes) -> None:
        """Send ``payload`` on the concrete key ``key`` (no wildcards)."""

    @abstractmethod
    def publisher_id(self, key: str) -> str:
        """Id of this bus's publisher on the concrete ``key`` (declared if needed): unique on the network,
        stable while the bus is open (ZenohBus: the publisher's ``EntityGlobalId``, ``<zid>/<eid>``). Messages
        carry it (``publisher_id``) so receivers keep sequence numbers per publisher (common.trust)."""

    @abstractmethod
    def subscribe(self, key_expr: str, callback: SampleCallback) -> Subscription:
        """Call ``callback(key, payload)`` for each sample matching ``key_expr`` (``*``, ``**``)."""

    @abstractmethod
    def subscribe_latest(self, key_expr: str) -> LatestSubscription:
        """Subscribe keeping only the newest matching sample, polled with try_recv/latest."""

    @abstractmethod
    def declare_liveliness(self, key: str) -> LivelinessToken:
        """Declare a liveliness token on ``key``; it disappears when undeclared, the bus closes or
        the process dies."""

    @abstractmethod
    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Subscription:
        """Call ``callback(key, alive)`` when a matching token appears (True) or disappears (False);
        tokens already alive are reported (True) right after the call."""

    @abstractmethod
    def close(self) -> None:
        """Undeclare everything and release the bus; idempotent."""

    @property
    @abstractmethod
    def closed(self) -> bool:
        """Whether ``close()`` was called."""

    @property
    @abstractmethod
    def callback_errors(self) -> int:
        """Number of exceptions raised by user callbacks (caught and logged) so far."""

    def __enter__(self) -> Bus:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class _CallbackErrors:
    """Counts exceptions from user callbacks; logs the first with traceback, then at 10, 100, ..."""

    def __init__(self, bus_name: str) -> None:
        self._bus_name = bus_name
        self._lock = threading.Lock()
        self.count = 0

    def record(self, where: str, exc: BaseException) -> None:
        with self._lock:
            self.count += 1
            n = self.count
        text = str(exc)
        if len(text) > MAX_LOGGED_CHARS:  # the exception may quote a hostile payload
            text = f"{text[:MAX_LOGGED_CHARS]}... ({len(text)} characters)"
        if n == 1:
            log.error(
                "%s: callback for %s raised %s: %s (counted; the bus keeps running)",
                self._bus_name,
                where,
                type(exc).__name__,
                text,
                exc_info=exc if len(str(exc)) <= MAX_LOGGED_CHARS else None,
            )
        elif _is_power_of_ten(n):
            log.error("%s: %d callback errors so far (latest for %s: %s)", self._bus_name, n, where, text)


def _is_power_of_ten(n: int) -> bool:
    while n >= 10 and n % 10 == 0:
        n //= 10
    return n == 1


# --------------------------------------------------------------------------------------------------
# Key expressions: zenoh.KeyExpr (canonical form, inclusion); the project refuses whitespace on top
# --------------------------------------------------------------------------------------------------

_WHITESPACE = re.compile(r"\s")
#: " at /path/to/file.rs:123." that zenoh appends to its error messages (not for users).
_RUST_LOCATION = re.compile(r"\s+at \S+\.rs:\d+\.?\s*$")


def zenoh_message(exc: BaseException) -> str:
    """A zenoh error's text without the Rust source location it ends with."""
    return _RUST_LOCATION.sub("", str(exc)).rstrip(".!") or type(exc).__name__


@lru_cache(maxsize=4096)
def _key_expr(key_expr: str) -> Any:
    return _zenoh().KeyExpr(key_expr)


def validate_key_expr(key_expr: str, *, wildcards: bool = True) -> str:
    """Return ``key_expr`` if ``zenoh.KeyExpr`` takes it as canonical, else raise BusError with zenoh's reason.

    Chunks are separated by ``/`` and non-empty; ``*`` = exactly one chunk, ``**`` = zero or more chunks,
    ``$*`` = any part of one chunk. ``wildcards=False`` requires a concrete key. Stricter than Zenoh in one
    point: whitespace is refused (Zenoh accepts it).
    """
    if not isinstance(key_expr, str) or key_expr == "":
        raise BusError(f"key expression must be a non-empty string, got {key_expr!r}")
    if _WHITESPACE.search(key_expr):
        raise BusError(f"key expression {key_expr!r} contains whitespace")
    try:
        _key_expr(key_expr)
    except Exception as e:  # zenoh.ZError naming the rule that is broken
        raise BusError(f"invalid key expression {key_expr!r}: {zenoh_message(e)}") from None
    if not wildcards and "*" in key_expr:
        raise BusError(f"key {key_expr!r} must be concrete, without wildcards ('*', '**', '$*')")
    return key_expr


def key_matches(key_expr: str, key: str) -> bool:
    """Whether the concrete ``key`` is matched by ``key_expr`` (``zenoh.KeyExpr.includes``)."""
    return bool(_key_expr(key_expr).includes(_key_expr(key)))


# --------------------------------------------------------------------------------------------------
# In-memory implementation
# --------------------------------------------------------------------------------------------------


class _MemSubscription:
    def __init__(self, bus: InMemoryBus, key_expr: str, callback: SampleCallback) -> None:
        self.bus = bus
        self.key_expr = key_expr
        self.callback = callback
        self.closed = False

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.bus._hub._remove_subscription(self)


class _MemLatest:
    def __init__(self, bus: InMemoryBus, key_expr: str) -> None:
        self._latest: BusSample | None = None
        self._unread = False
        self._sub = bus.subscribe(key_expr, self._on_sample)

    def _on_sample(self, key: str, payload: bytes) -> None:
        self._latest = BusSample(key, payload)
        self._unread = True

    def try_recv(self) -> BusSample | None:
        if not self._unread:
            return None
        self._unread = False
        return self._latest

    def latest(self) -> BusSample | None:
        self._unread = False
        return self._latest

    def close(self) -> None:
        self._sub.close()


class _MemWatch:
    def __init__(self, bus: InMemoryBus, key_expr: str, callback: LivelinessCallback) -> None:
        self.bus = bus
        self.key_expr = key_expr
        self.callback = callback
        self.closed = False

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.bus._hub._remove_watch(self)


class _MemToken:
    def __init__(self, bus: InMemoryBus, key: str) -> None:
        self.bus = bus
        self.key = key
        self.undeclared = False

    def undeclare(self) -> None:
        if not self.undeclared:
            self.undeclared = True
            self.bus._hub._undeclare_token(self)


class InMemoryHub:
    """The shared "network" of in-memory buses; create buses with ``hub.bus(name)``.

    Delivery is synchronous: ``publish`` returns after every matching callback (of every bus on the
    hub, including the publisher's own) ran, in subscription order. A publish or liveliness change
    made from inside a callback is queued and delivered right after the current delivery, still
    before the outermost ``publish`` returns, so the global delivery order is the publish order.
    Deterministic when driven from one thread. A liveliness key counts as alive while at least one
    token on it is declared (watchers see 0 -> 1 as True and 1 -> 0 as False).
    """

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._subs: list[_MemSubscription] = []
        self._watches: list[_MemWatch] = []
        self._tokens: dict[str, list[_MemToken]] = {}
        self._queue: deque[Callable[[], None]] = deque()
        self._dispatching = False
        self._n_buses = 0
        self._serials = 0

    def bus(self, name: str | None = None) -> InMemoryBus:
        """A new bus attached to this hub (think: one process)."""
        with self._lock:
            self._n_buses += 1
            return InMemoryBus(self, name or f"mem{self._n_buses}")

    def _next_serial(self) -> int:
        with self._lock:
            self._serials += 1
            return self._serials

    @property
    def alive_tokens(self) -> list[str]:
        """Keys with at least one declared liveliness token, sorted."""
        with self._lock:
            return sorted(k for k, v in self._tokens.items() if v)

    # -- internals (called by InMemoryBus and handles) --

    def _run(self, events: Iterable[Callable[[], None]]) -> None:
        with self._lock:
            self._queue.extend(events)
            if self._dispatching:
                return
            self._dispatching = True
        try:
            while True:
                with self._lock:
                    if not self._queue:
                        break
                    event = self._queue.popleft()
                event()
        finally:
            with self._lock:
                self._dispatching = False

    def _publish(self, key: str, payload: bytes) -> None:
        with self._lock:
            targets = [s for s in self._subs if key_matches(s.key_expr, key)]
        self._run([_deliver_sample(s, key, payload) for s in targets])

    def _add_subscription(self, sub: _MemSubscription) -> None:
        with self._lock:
            self._subs.append(sub)

    def _remove_subscription(self, sub: _MemSubscription) -> None:
        with self._lock:
            if sub in self._subs:
                self._subs.remove(sub)

    def _add_watch(self, watch: _MemWatch) -> None:
        with self._lock:
            self._watches.append(watch)
            history = [k for k, v in sorted(self._tokens.items()) if v and key_matches(watch.key_expr, k)]
        self._run([_deliver_liveliness(watch, k, True) for k in history])

    def _remove_watch(self, watch: _MemWatch) -> None:
        with self._lock:
            if watch in self._watches:
                self._watches.remove(watch)

    def _declare_token(self, token: _MemToken) -> None:
        with self._lock:
            holders = self._tokens.setdefault(token.key, [])
            holders.append(token)
            became_alive = len(holders) == 1
            targets = [w for w in self._watches if key_matches(w.key_expr, token.key)] if became_alive else []
        self._run([_deliver_liveliness(w, token.key, True) for w in targets])

    def _undeclare_token(self, token: _MemToken) -> None:
        with self._lock:
            holders = self._tokens.get(token.key, [])
            if token not in holders:
                return
            holders.remove(token)
            targets = [w for w in self._watches if key_matches(w.key_expr, token.key)] if not holders else []
        self._run([_deliver_liveliness(w, token.key, False) for w in targets])


def _deliver_sample(sub: _MemSubscription, key: str, payload: bytes) -> Callable[[], None]:
    def event() -> None:
        if sub.closed or sub.bus.closed:
            return
        try:
            sub.callback(key, payload)
        except Exception as e:  # user code must not break delivery to others: count and log
            sub.bus._errors.record(f"subscription {sub.key_expr!r} (key {key!r})", e)

    return event


def _deliver_liveliness(watch: _MemWatch, key: str, alive: bool) -> Callable[[], None]:
    def event() -> None:
        if watch.closed or watch.bus.closed:
            return
        try:
            watch.callback(key, alive)
        except Exception as e:  # see _deliver_sample
            watch.bus._errors.record(f"liveliness watch {watch.key_expr!r} (key {key!r})", e)

    return event


class InMemoryBus(Bus):
    """A bus on an ``InMemoryHub`` (see there for delivery semantics). Closing it undeclares its
    subscriptions and tokens, as a Zenoh session close or process exit would."""

    def __init__(self, hub: InMemoryHub | None = None, name: str = "mem") -> None:
        self._hub = hub if hub is not None else InMemoryHub()
        self.name = name
        self._closed = False
        self._errors = _CallbackErrors(f"InMemoryBus {name!r}")
        self._handles: list[_MemSubscription | _MemWatch | _MemToken | _MemLatest] = []
        self._serial = self._hub._next_serial()
        self._publisher_ids: dict[str, str] = {}

    @property
    def hub(self) -> InMemoryHub:
        return self._hub

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def callback_errors(self) -> int:
        return self._errors.count

    def _check_open(self, what: str) -> None:
        if self._closed:
            raise BusClosedError(f"{what} on closed bus {self.name!r}")

    def publish(self, key: str, payload: bytes) -> None:
        self._check_open(f"publish to {key!r}")
        validate_key_expr(key, wildcards=False)
        if not isinstance(payload, bytes | bytearray | memoryview):
            raise BusError(f"payload for {key!r} must be bytes, got {type(payload).__name__}")
        self._hub._publish(key, bytes(payload))

    def publisher_id(self, key: str) -> str:
        pid = self._publisher_ids.get(key)
        if pid is None:
            validate_key_expr(key, wildcards=False)
            pid = self._publisher_ids[key] = f"mem{self._serial}/{len(self._publisher_ids) + 1}"
        return pid

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Subscription:
        self._check_open(f"subscribe to {key_expr!r}")
        validate_key_expr(key_expr)
        sub = _MemSubscription(self, key_expr, callback)
        self._hub._add_subscription(sub)
        self._handles.append(sub)
        return sub

    def subscribe_latest(self, key_expr: str) -> LatestSubscription:
        self._check_open(f"subscribe to {key_expr!r}")
        latest = _MemLatest(self, key_expr)
        self._handles.append(latest)
        return latest

    def declare_liveliness(self, key: str) -> LivelinessToken:
        self._check_open(f"declare liveliness {key!r}")
        validate_key_expr(key, wildcards=False)
        token = _MemToken(self, key)
        self._handles.append(token)
        self._hub._declare_token(token)
        return token

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Subscription:
        self._check_open(f"watch liveliness {key_expr!r}")
        validate_key_expr(key_expr)
        watch = _MemWatch(self, key_expr, callback)
        self._handles.append(watch)
        self._hub._add_watch(watch)
        return watch

    def close(self) -> None:
        if self._closed:
            return
        # Tokens first, while our own watches still see it (a Zenoh session sees its own tokens too).
        for h in self._handles:
            if isinstance(h, _MemToken):
                h.undeclare()
        self._closed = True
        for h in self._handles:
            if not isinstance(h, _MemToken):
                h.close()
        self._handles.clear()


# --------------------------------------------------------------------------------------------------
# Zenoh implementation
# --------------------------------------------------------------------------------------------------


def _zenoh() -> Any:
    """Import zenoh lazily so that pure modules and InMemoryBus users do not need it loaded."""
    import zenoh

    return zenoh


def _get(cfg: Any, key: str) -> Any:
    return json.loads(cfg.get_json(key))


def _is_set(cfg: Any, default: Any, key: str) -> bool:
    """Whether a config file changed ``key`` from Zenoh's built-in default."""
    return _get(cfg, key) != _get(default, key)


@dataclass(frozen=True)
class Credentials:
    """Mutual TLS with a certificate directory made by ``deploy/zenoh/make-certs.sh``: ``ca.pem`` (the CA
    every side trusts), and per identity ``<identity>.pem`` + ``<identity>-key.pem`` whose certificate's
    common name is the identity (``router``, ``sim``, ``controller-car1``, ``actuator-car1``, ...; the
    router's access control grants each identity its role, services.router.acl)."""

    certs_dir: Path
    identity: str

    def __post_init__(self) -> None:
        if IDENTITY_RE.match(self.identity) is None:
            raise BusConfigError(f"identity {self.identity!r}: expected 1-80 of A-Z a-z 0-9 _ . -")

    def files(self) -> tuple[Path, Path, Path]:
        """(ca.pem, <identity>.pem, <identity>-key.pem); BusConfigError naming what is missing."""
        d = self.certs_dir
        if not d.is_dir():
            raise BusConfigError(f"--certs {d}: not a directory (make one: sh deploy/zenoh/make-certs.sh {d})")
        ca, cert, key = d / "ca.pem", d / f"{self.identity}.pem", d / f"{self.identity}-key.pem"
        for f in (ca, cert, key):
            if not f.is_file():
                car = self.identity.partition("-")[2]
                more = f" --cars {car}" if car else ""
                raise BusConfigError(
                    f"--certs {d}: no {f.name} for identity {self.identity!r} (make it: sh "
                    f"deploy/zenoh/make-certs.sh {d}{more})"
                )
        return ca, cert, key


IDENTITY_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,80}$")
#: The router endpoint of clients with --certs and no --connect (the router's default TLS listener).
DEFAULT_TLS_ENDPOINT = "tls/127.0.0.1:7447"


def apply_credentials(cfg: Any, creds: Credentials, *, router: bool = False) -> None:
    """Insert ``creds`` into ``cfg``: a client presents its identity's certificate and checks the router's
    against the CA; a router presents ``router.pem`` and requires client certificates signed by the CA."""
    ca, cert, key = creds.files()
    side = "listen" if router else "connect"
    for k, v in {
        "transport/link/tls/root_ca_certificate": str(ca.resolve()),
        f"transport/link/tls/{side}_certificate": str(cert.resolve()),
        f"transport/link/tls/{side}_private_key": str(key.resolve()),
        "transport/link/tls/enable_mtls": True,
    }.items():
        try:
            cfg.insert_json5(k, json.dumps(v))
        except Exception as e:  # zenoh refuses a value: name the key
            raise BusConfigError(f"--certs {creds.certs_dir}: cannot set {k}: {zenoh_message(e)}") from None


def make_zenoh_config(
    mode: ZenohMode | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | os.PathLike[str] | None = None,
    multicast: bool = False,
    default_endpoint: str = DEFAULT_ENDPOINT,
    credentials: Credentials | None = None,
) -> Any:
    """Build a ``zenoh.Config``: config file as base, explicit arguments on top, then our defaults.

    Precedence per setting: argument > ``config_file`` > default. Defaults: mode "peer"; multicast
    scouting ``multicast`` (False: nothing leaves the host); gossip scouting on; shared-memory transport off
    without a config file (with one, the file's setting or Zenoh's); endpoints as in the
    module docstring, with ``default_endpoint`` as the hub (tests pass a free port). With
    ``credentials`` (mutual TLS, see Credentials) the default mode is "client" and the default endpoint
    ``tls/127.0.0.1:7447``; a peer cannot use them (access control lives on the router). Raises
    BusConfigError naming the file, flag or endpoint that is wrong.
    """
    zenoh = _zenoh()
    default = zenoh.Config()
    if config_file is not None:
        path = os.fspath(config_file)
        if not os.path.isfile(path):
            raise BusConfigError(f"zenoh config file {path!r} does not exist or is not a file")
        try:
            cfg = zenoh.Config.from_file(path)
        except Exception as e:  # zenoh raises ZError/ValueError with the parser's message
            raise BusConfigError(f"zenoh config file {path!r} is invalid: {e}") from None
    else:
        cfg = zenoh.Config()

    def insert(key: str, value: Any, what: str) -> None:
        try:
            cfg.insert_json5(key, json.dumps(value))
        except Exception as e:  # zenoh rejects bad values with ZError; name the offending input
            raise BusConfigError(f"invalid {what} {value!r}: {e}") from None

    if mode is not None:
        if mode not in ZENOH_MODES:
            raise BusConfigError(f"invalid zenoh mode {mode!r}; expected one of {', '.join(ZENOH_MODES)}")
        insert("mode", mode, "zenoh mode")
        resolved: str = mode
    elif _is_set(cfg, default, "mode"):
        resolved = _get(cfg, "mode")
    else:
        resolved = "peer" if credentials is None else "client"
        insert("mode", resolved, "zenoh mode")
    if credentials is not None:
        if resolved == "peer":
            raise BusConfigError(
                "--certs: a peer cannot use them (access control is the router's); use --zenoh-mode client"
            )
        apply_credentials(cfg, credentials, router=resolved == "router")
        if default_endpoint == DEFAULT_ENDPOINT:
            default_endpoint = DEFAULT_TLS_ENDPOINT

    for ep in (*connect, *listen, default_endpoint):
        _check_endpoint(ep)

    if connect:
        insert("connect/endpoints", list(connect), "--connect endpoints")
    elif not _is_set(cfg, default, "connect/endpoints"):
        insert("connect/endpoints", [] if resolved == "router" else [default_endpoint], "connect endpoints")
        if resolved == "peer" and not _is_set(cfg, default, "connect/retry"):
            # Survivors keep retrying the hub; a short backoff cap means a process started after the
            # hub holder exited (it takes the hub port over) is reached within ~1 s.
            insert("connect/retry", HUB_RETRY, "connect/retry")

    if listen:
        insert("listen/endpoints", list(listen), "--listen endpoints")
    elif not _is_set(cfg, default, "listen/endpoints"):
        defaults = {
            "peer": [default_endpoint, EPHEMERAL_LOOPBACK],
            "router": [default_endpoint],
            "client": [],
        }[resolved]
        insert("listen/endpoints", defaults, "listen endpoints")
        if resolved == "peer" and not _is_set(cfg, default, "listen/exit_on_failure"):
            # Only the first process gets the hub port; for the others a failed bind is expected.
            insert("listen/exit_on_failure", False, "listen/exit_on_failure")

    if config_file is None:
        # Zenoh's default moves every put of 3 kB or more (a WorldStates of 12 cars and up) through a
        # shared-memory pool between processes of one host, with a watchdog thread per session confirming
        # the buffers. Nothing here allocates shared memory itself; a controller fed 20-car WorldStates at
        # 50 Hz spent 1.46-1.57 ms of CPU per state with it and 1.33-1.42 ms without (two alternating runs;
        # the watchdog thread alone 0.02-0.03 ms). With a config file the file decides (a file cannot be told
        # to have said Zenoh's default).
        insert("transport/shared_memory/enabled", False, "shared-memory setting")
    if not _is_set(cfg, default, "scouting/multicast/enabled"):
        insert("scouting/multicast/enabled", bool(multicast), "multicast setting")
    if not _is_set(cfg, default, "scouting/gossip/enabled"):
        insert("scouting/gossip/enabled", True, "gossip setting")
    return cfg


_ENDPOINT_RE = re.compile(r"^[a-z][a-z0-9-]*/[^\s/].*$")


def _check_endpoint(ep: str) -> None:
    if not isinstance(ep, str) or _ENDPOINT_RE.match(ep) is None:
        raise BusConfigError(f"invalid zenoh endpoint {ep!r}; expected PROTOCOL/ADDRESS such as {DEFAULT_ENDPOINT}")


def _tcp_reachable(endpoint: str, timeout_s: float = 0.5) -> bool | None:
    """Whether something accepts TCP connections at a ``tcp/``, ``tls/`` or ``quic/`` HOST:PORT endpoint
    (None: not such an endpoint)."""
    proto, _, addr = endpoint.partition("/")
    addr = addr.split("#", 1)[0]
    host, sep, port = addr.rpartition(":")
    if proto not in ("tcp", "tls") or not sep or not port.isdigit():
        return None
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            return True
    except OSError:
        return False


def explain_open_failure(config: Any, exc: BaseException) -> str:
    """One line for a session that did not open: no router listening (nothing accepts connections at any
    endpoint), or a router that refused this session (wrong user/password, a certificate it does not accept,
    or one this side does not trust), or zenoh's own reason without its Rust source location."""
    text = zenoh_message(exc)
    if "Unable to connect to any of" not in text:
        return f"cannot open the Zenoh session: {text}"
    endpoints = [str(ep) for ep in _get(config, "connect/endpoints") or []]
    reachable = [ep for ep in endpoints if _tcp_reachable(ep)]
    where = ", ".join(endpoints) or "(no endpoint)"
    if reachable:
        user = _get(config, "transport/auth/usrpwd/user")
        tls = any(ep.startswith("tls/") for ep in reachable)
        if user:
            hint = f"user {user!r}: wrong password or unknown user"
        elif tls and _get(config, "transport/link/tls/connect_certificate"):
            hint = "is this certificate signed by the router's CA, and does the router's certificate name this host?"
        elif tls:
            hint = "no client certificate given (--certs DIR), or the router's certificate is not trusted here"
        else:
            hint = "the router requires credentials (--certs DIR, or a --zenoh-config with a user/password)"
        return f"the router at {', '.join(reachable)} refused this session (authentication failed: {hint})"
    return (
        f"no Zenoh router is listening at {where} (start one first: python -m services.router; "
        "or check the address and port)"
    )


class _ZenohSubscription:
    def __init__(self, zsub: Any) -> None:
        self._zsub = zsub
        self._closed = False

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._zsub.undeclare()


class _ZenohLatest:
    def __init__(self, zsub: Any) -> None:
        self._zsub = zsub
        self._latest: BusSample | None = None
        self._lock = threading.Lock()
        self._closed = False

    def _drain(self) -> BusSample | None:
        newest = None
        while (sample := self._zsub.try_recv()) is not None:
            newest = sample
        if newest is None:
            return None
        return BusSample(str(newest.key_expr), newest.payload.to_bytes())

    def try_recv(self) -> BusSample | None:
        with self._lock:
            if self._closed:
                return None
            got = self._drain()
            if got is not None:
                self._latest = got
            return got

    def latest(self) -> BusSample | None:
        with self._lock:
            if not self._closed:
                got = self._drain()
                if got is not None:
                    self._latest = got
            return self._latest

    def close(self) -> None:
        with self._lock:
            if not self._closed:
                self._closed = True
                self._zsub.undeclare()


class _ZenohToken:
    def __init__(self, ztoken: Any) -> None:
        self._ztoken = ztoken
        self._undeclared = False

    def undeclare(self) -> None:
        if not self._undeclared:
            self._undeclared = True
            self._ztoken.undeclare()


class ZenohBus(Bus):
    """Bus over a ``zenoh.Session`` it owns (closed by ``close()``).

    Publishers are declared once per key and cached; Zenoh's default QoS applies (reliable, and
    congestion control DROP: a publisher never blocks, a stale sample is dropped when the link
    queue is full, which is right for states and setpoints). ``express=False`` (default) lets Zenoh
    batch: measured here, ``express=True`` lost up to 97 % of a 200-sample burst when both cores were
    busy while batching lost none, and the one-way latency medians were the same within noise
    (0.05-0.16 ms across processes either way).
    """

    def __init__(self, session: Any, *, name: str = "zenoh", express: bool = False) -> None:
        self._session = session
        self.name = name
        self._express = express
        self._lock = threading.Lock()
        self._closed = False
        self._errors = _CallbackErrors(f"ZenohBus {name!r}")
        self._publishers: dict[str, Any] = {}
        self._handles: list[_ZenohSubscription | _ZenohLatest | _ZenohToken] = []
        _close_at_shutdown(self)

    @classmethod
    def open(cls, config: Any, *, name: str = "zenoh", express: bool = False) -> ZenohBus:
        """Open a session from a ``zenoh.Config`` (see ``make_zenoh_config``). A failure raises
        BusConfigError with one line saying what went wrong (``explain_open_failure``)."""
        try:
            session = _zenoh().open(config)
        except Exception as e:  # ZError: e.g. cannot bind a --listen endpoint, client finds no router
            raise BusConfigError(explain_open_failure(config, e)) from None
        return cls(session, name=name, express=express)

    @property
    def session(self) -> Any:
        """The underlying ``zenoh.Session`` (for what the Bus interface does not cover)."""
        return self._session

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def callback_errors(self) -> int:
        return self._errors.count

    def _check_open(self, what: str) -> None:
        if self._closed:
            raise BusClosedError(f"{what} on closed bus {self.name!r}")

    def _key(self, key_expr: str, *, wildcards: bool) -> str:
        validate_key_expr(key_expr, wildcards=wildcards)
        return key_expr

    def _publisher(self, key: str) -> Any:
        pub = self._publishers.get(key)
        if pub is None:
            with self._lock:
                self._check_open(f"publish to {key!r}")
                pub = self._publishers.get(key)
                if pub is None:
                    self._key(key, wildcards=False)
                    pub = self._session.declare_publisher(key, express=self._express)
                    self._publishers[key] = pub
        return pub

    def publisher_id(self, key: str) -> str:
        gid = self._publisher(key).id
        return f"{gid.zid}/{gid.eid}"

    def publish(self, key: str, payload: bytes) -> None:
        pub = self._publisher(key)
        try:
            pub.put(payload)
        except Exception as e:  # ZError after close, or a payload type zenoh cannot take
            self._check_open(f"publish to {key!r}")
            raise BusError(f"publish to {key!r} failed: {e}") from e

    def _sample_callback(self, key_expr: str, callback: SampleCallback) -> Callable[[Any], None]:
        def on_sample(sample: Any) -> None:
            try:
                callback(str(sample.key_expr), sample.payload.to_bytes())
            except Exception as e:  # never raise into zenoh: count and log
                self._errors.record(f"subscription {key_expr!r}", e)

        return on_sample

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Subscription:
        with self._lock:
            self._check_open(f"subscribe to {key_expr!r}")
            zsub = self._session.declare_subscriber(
                self._key(key_expr, wildcards=True), self._sample_callback(key_expr, callback)
            )
            sub = _ZenohSubscription(zsub)
            self._handles.append(sub)
            return sub

    def subscribe_latest(self, key_expr: str) -> LatestSubscription:
        zenoh = _zenoh()
        with self._lock:
            self._check_open(f"subscribe to {key_expr!r}")
            zsub = self._session.declare_subscriber(self._key(key_expr, wildcards=True), zenoh.handlers.RingChannel(1))
            latest = _ZenohLatest(zsub)
            self._handles.append(latest)
            return latest

    def declare_liveliness(self, key: str) -> LivelinessToken:
        with self._lock:
            self._check_open(f"declare liveliness {key!r}")
            token = _ZenohToken(self._session.liveliness().declare_token(self._key(key, wildcards=False)))
            self._handles.append(token)
            return token

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Subscription:
        put_kind = _zenoh().SampleKind.PUT

        def on_sample(sample: Any) -> None:
            try:
                callback(str(sample.key_expr), sample.kind == put_kind)
            except Exception as e:  # never raise into zenoh: count and log
                self._errors.record(f"liveliness watch {key_expr!r}", e)

        with self._lock:
            self._check_open(f"watch liveliness {key_expr!r}")
            zsub = self._session.liveliness().declare_subscriber(
                self._key(key_expr, wildcards=True), on_sample, history=True
            )
            sub = _ZenohSubscription(zsub)
            self._handles.append(sub)
            return sub

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            handles, self._handles = self._handles, []
            publishers, self._publishers = list(self._publishers.values()), {}
        for h in handles:
            try:
                h.undeclare() if isinstance(h, _ZenohToken) else h.close()
            except Exception as e:  # keep closing the rest; the session close below undeclares anyway
                log.warning("%s: undeclare failed during close: %s", self.name, e)
        for p in publishers:
            try:
                p.undeclare()
            except Exception as e:  # same as above
                log.warning("%s: publisher undeclare failed during close: %s", self.name, e)
        self._session.close()


def _close_at_shutdown(bus: ZenohBus) -> None:
    """Close ``bus`` at interpreter shutdown if still open.

    ``atexit`` is too late: the interpreter first joins non-daemon threads, and zenoh's callback
    thread is one, so exit would hang. ``threading._register_atexit`` (CPython >= 3.9, used by
    concurrent.futures for the same reason) runs before that join. Only a weak reference is kept.
    """
    register = getattr(threading, "_register_atexit", None)
    if register is None:  # pragma: no cover - non-CPython
        return
    ref = weakref.ref(bus)

    def close_if_open() -> None:
        b = ref()
        if b is not None and not b.closed:
            log.warning("%s: closing the Zenoh session at exit (it was not closed explicitly)", b.name)
            b.close()

    try:
        register(close_if_open)
    except RuntimeError:  # interpreter already shutting down
        pass


def open_bus(
    mode: ZenohMode | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | os.PathLike[str] | None = None,
    multicast: bool = False,
    *,
    default_endpoint: str = DEFAULT_ENDPOINT,
    name: str = "zenoh",
    express: bool = False,
    credentials: Credentials | None = None,
) -> ZenohBus:
    """Open a ZenohBus from the shared flags (see ``make_zenoh_config``); raises BusConfigError."""
    cfg = make_zenoh_config(mode, connect, listen, config_file, multicast, default_endpoint, credentials)
    return ZenohBus.open(cfg, name=name, express=express)
