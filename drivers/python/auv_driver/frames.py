"""The messages a sonar driver reads and writes (schemas/schema.cddl, schema version 1).

A batch on the wire is the CBOR map {"v": 1, "items": [...]}, one item per environment.
Readers ignore unknown keys; floats may have any CBOR width.
"""

from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple

import cbor2

SCHEMA_VERSION = 1

Vec3 = Tuple[float, float, float]


class SchemaError(ValueError):
    """A batch that does not follow the schema (wrong version, missing or bad field)."""


def _vec3(v) -> Vec3:
    if not isinstance(v, (list, tuple)) or len(v) != 3:
        raise SchemaError(f"expected 3 numbers, got {v!r}")
    x = tuple(float(c) for c in v)
    if any(c != c or c in (float("inf"), float("-inf")) for c in x):
        raise SchemaError(f"non-finite number in {v!r}")
    return x  # type: ignore[return-value]


@dataclass(frozen=True, order=True)
class Stamp:
    """Which environment, episode and tick a message belongs to. A frame must carry the stamp
    of the tick it answers (the pose's), or the master treats the tick as without input."""

    env: int
    episode: int
    tick: int

    @staticmethod
    def from_wire(m) -> "Stamp":
        try:
            return Stamp(int(m["env"]), int(m["episode"]), int(m["tick"]))
        except (KeyError, TypeError, ValueError) as e:
            raise SchemaError(f"bad stamp {m!r}") from e

    def to_wire(self) -> dict:
        return {"env": self.env, "episode": self.episode, "tick": self.tick}


@dataclass(frozen=True)
class Pose:
    stamp: Stamp
    lattice: Tuple[int, int, int]
    position: Vec3
    last_action: Optional[int]

    @staticmethod
    def from_wire(m) -> "Pose":
        try:
            la = m.get("last_action")
            return Pose(
                Stamp.from_wire(m["stamp"]),
                tuple(int(c) for c in m["lattice"]),  # type: ignore[arg-type]
                _vec3(m["position"]),
                None if la is None else int(la),
            )
        except (KeyError, TypeError) as e:
            raise SchemaError(f"bad pose {m!r}") from e

    def to_wire(self) -> dict:
        return {
            "stamp": self.stamp.to_wire(),
            "lattice": list(self.lattice),
            "position": list(self.position),
            "last_action": self.last_action,
        }


@dataclass(frozen=True)
class Control:
    """The master's command for one environment and tick: "reset" (tick 0, with the episode
    seed), "step" (apply the agent's action of the same stamp), "hold" (keep station: no
    action) or "close"."""

    stamp: Stamp
    kind: str
    seed: int

    @staticmethod
    def from_wire(m) -> "Control":
        try:
            kind = str(m["kind"])
            if kind not in ("reset", "step", "hold", "close"):
                raise SchemaError(f"unknown control kind {kind!r}")
            return Control(Stamp.from_wire(m["stamp"]), kind, int(m.get("seed", 0)))
        except (KeyError, TypeError, ValueError) as e:
            raise SchemaError(f"bad control {m!r}") from e


@dataclass(frozen=True)
class ActionMsg:
    """The agent's action for one stamp: 0:+x 1:-x 2:+y 3:-y 4:+z 5:-z, one lattice step."""

    stamp: Stamp
    action: int

    @staticmethod
    def from_wire(m) -> "ActionMsg":
        try:
            a = int(m["action"])
        except (KeyError, TypeError, ValueError) as e:
            raise SchemaError(f"bad action {m!r}") from e
        if not 0 <= a <= 5:
            raise SchemaError(f"action {a} out of 0..5")
        return ActionMsg(Stamp.from_wire(m["stamp"]), a)


@dataclass(frozen=True)
class ObstacleState:
    id: int
    center: Vec3
    half_extents: Vec3
    velocity: Vec3

    @staticmethod
    def from_wire(m) -> "ObstacleState":
        try:
            return ObstacleState(
                int(m["id"]), _vec3(m["center"]), _vec3(m["half_extents"]), _vec3(m["velocity"])
            )
        except (KeyError, TypeError) as e:
            raise SchemaError(f"bad obstacle {m!r}") from e


@dataclass(frozen=True)
class ObstacleTruth:
    stamp: Stamp
    obstacles: List[ObstacleState]

    @staticmethod
    def from_wire(m) -> "ObstacleTruth":
        try:
            return ObstacleTruth(
                Stamp.from_wire(m["stamp"]), [ObstacleState.from_wire(o) for o in m["obstacles"]]
            )
        except (KeyError, TypeError) as e:
            raise SchemaError(f"bad obstacle truth {m!r}") from e


@dataclass(frozen=True)
class Detection:
    """One detected obstacle: a stable track id (the CPM's velocity is per track), its
    measured centre and half-extents, metres, world frame."""

    track: int
    center: Vec3
    half_extents: Vec3

    def to_wire(self) -> dict:
        return {
            "track": self.track,
            "center": list(self.center),
            "half_extents": list(self.half_extents),
        }


@dataclass(frozen=True)
class SonarFrame:
    """The detections of one tick, in the order the reward sums them. `origin` is where the
    sonar was (world frame); the co-simulation reads the pose of the same stamp instead."""

    stamp: Stamp
    origin: Vec3
    detections: List[Detection] = field(default_factory=list)

    def to_wire(self) -> dict:
        return {
            "stamp": self.stamp.to_wire(),
            "origin": list(self.origin),
            "detections": [d.to_wire() for d in self.detections],
        }


def encode_batch(items: Sequence) -> bytes:
    """A CBOR batch of `items` (objects with `to_wire`, or plain dicts)."""
    return cbor2.dumps(
        {"v": SCHEMA_VERSION, "items": [i.to_wire() if hasattr(i, "to_wire") else i for i in items]}
    )


def decode_batch(payload: bytes, item_type) -> list:
    """The items of a CBOR batch as `item_type` (which has `from_wire`); SchemaError when the
    batch is of another version or malformed."""
    try:
        b = cbor2.loads(payload)
    except Exception as e:  # cbor2 raises several types on garbage
        raise SchemaError(f"not CBOR: {e}") from e
    if not isinstance(b, dict) or b.get("v") != SCHEMA_VERSION:
        raise SchemaError(f"not a version-{SCHEMA_VERSION} batch")
    items = b.get("items")
    if not isinstance(items, list):
        raise SchemaError("batch without items")
    return [item_type.from_wire(m) for m in items]
