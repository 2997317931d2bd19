"""A driver's side of the bus: the session, the keys, the readiness token, stamp pairing."""

import json
import threading
from typing import Callable, Dict, Iterable, List, Optional, Tuple

import zenoh

from .frames import Stamp


def key(sim: str, channel: str) -> str:
    """`auv/<sim>/<channel>`, e.g. key("auv", "sonar/frame")."""
    return f"auv/{sim}/{channel}"


def open_session(
    connect: Iterable[str] = (), listen: Iterable[str] = (), gossip: bool = True
) -> "zenoh.Session":
    """A Zenoh peer on explicit endpoints (multicast scouting off). Keep `gossip` on when
    connecting to the master only: the master's peers tell the driver where the vehicle and
    obstacles peers listen, and it connects to them (Zenoh peers route only their own data)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "true" if gossip else "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen) or ["tcp/127.0.0.1:0"]))
    connect = list(connect)
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    return zenoh.open(conf)


def master_world(session, sim: str = "auv", timeout: float = 5.0) -> dict:
    """The world the master runs, asked for on `auv/<sim>/world` (`world-served` of
    `schemas/schema.cddl`): a dict with `scene` (`toml`, `fixed_phase`), `obs`, `sonar`
    (`range` in metres, ...), `cpm` and `reward`. Its digest is checked against the bytes of
    the `world` item; no answer within `timeout`, a malformed one or a digest that does not
    match raises `ValueError`."""
    import hashlib
    import io
    import time

    import cbor2

    want = key(sim, "world")
    deadline = time.monotonic() + timeout
    sample = None
    while sample is None:
        # Short queries, repeated: the route to the master may come up after the session.
        left = deadline - time.monotonic()
        replies = session.get(want, timeout=max(0.05, min(0.5, left)))
        sample = next((r.ok for r in replies if r.ok is not None and str(r.ok.key_expr) == want), None)
        if sample is None:
            if time.monotonic() >= deadline:
                raise ValueError(f"no master answered on {want} within {timeout} s")
            time.sleep(0.05)
    payload = sample.payload.to_bytes()
    fp = io.BytesIO(payload)
    dec = cbor2.CBORDecoder(fp)
    if fp.read(1) != b"\xa3":
        raise ValueError(f"{want}: not a map of three items")
    served, world_bytes = {}, b""
    for _ in range(3):
        name = dec.decode()
        start = fp.tell()
        served[name] = dec.decode()
        if name == "world":
            world_bytes = payload[start : fp.tell()]
    if served.get("v") != 1:
        raise ValueError(f"{want}: envelope version {served.get('v')}, this driver reads 1")
    if hashlib.sha256(world_bytes).hexdigest() != served.get("digest"):
        raise ValueError(f"{want}: the digest does not match the world")
    return served["world"]


class Driver:
    """An external source for node `node` (default the sonar) of simulation `sim`.

    Declare every subscriber first, then call `announce()`: the token
    `auv/<sim>/@alive/<node>-driver` tells the master the driver is there, and on each link it
    arrives after the subscriptions, so a peer that sees it routes to them. The master waits for
    it before the first tick (`--source-timeout`)."""

    def __init__(self, session, sim: str = "auv", node: str = "sonar"):
        self.session = session
        self.sim = sim
        self.node = node
        self._token = None
        self._subs = []

    def subscribe(self, channel: str, callback: Callable) -> None:
        self._subs.append(self.session.declare_subscriber(key(self.sim, channel), callback))

    def publisher(self, channel: str):
        return self.session.declare_publisher(key(self.sim, channel))

    @property
    def token_key(self) -> str:
        return key(self.sim, f"@alive/{self.node}-driver")

    def announce(self) -> None:
        self._token = self.session.liveliness().declare_token(self.token_key)

    def on_master_gone(self, callback: Callable[[], None]) -> None:
        """Calls `callback` once the master, seen before, is gone (its token
        `auv/<sim>/@alive/master/...` withdrawn): the end of the run."""
        seen = [False]

        def cb(sample):
            if sample.kind == zenoh.SampleKind.PUT:
                seen[0] = True
            elif seen[0]:
                callback()

        self._subs.append(
            self.session.liveliness().declare_subscriber(
                key(self.sim, "@alive/master/**"), cb, history=True
            )
        )

    def withdraw(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None


class StampPairer:
    """Pairs the batches of several channels by their stamps: `add(i, stamps, value)` returns
    the values of every channel once all have a batch with these stamps (then forgets them and
    everything older). Batches arrive on Zenoh threads; this is thread safe."""

    def __init__(self, channels: int, keep: int = 64):
        self.n = channels
        self.keep = keep
        self._lock = threading.Lock()
        self._pending: Dict[Tuple[Stamp, ...], List[Optional[object]]] = {}

    def add(self, channel: int, stamps: Tuple[Stamp, ...], value) -> Optional[list]:
        with self._lock:
            slot = self._pending.setdefault(stamps, [None] * self.n)
            slot[channel] = value
            if all(v is not None for v in slot):
                del self._pending[stamps]
                return slot
            while len(self._pending) > self.keep:
                self._pending.pop(min(self._pending))
            return None
