"""The reference vehicle as an external driver (`auv run --vehicle external`): it publishes the
pose the built-in vehicle gives, from the master's controls and the agent's actions, on the
0.2 m lattice (SPEC §1-2). A real vehicle's navigation publishes its measured pose the same way.

- reset: the start (`--start`, metres, the scene's `world.start`), `last_action` null;
- step: the action of the same stamp moves one lattice step, `last_action` is its index;
- hold: the same lattice point at the new tick, `last_action` null.

    python3 -m auv_driver.vehicle --sim auv --start 0,0,6 --connect tcp/127.0.0.1:7447

In wall-clock mode (`auv run --clock wall`) the vehicle reads the master's decision on
`action/lockstep` (give `--clock wall`), never the agent's `action` directly: a late action
must not move it.
"""

import argparse
import signal
import sys
import threading

from .bus import Driver, open_session
from .frames import ActionMsg, Control, Pose, SchemaError, decode_batch, encode_batch

LATTICE_M = 0.2
# Lattice step per action index: +x -x +y -y +z -z.
DELTAS = ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))


def lattice_from_metres(m):
    out = []
    for c in m:
        l = round(c / LATTICE_M)
        if abs(l * LATTICE_M - c) > 1e-9:
            raise ValueError(f"{c} m is not on the {LATTICE_M} m lattice")
        out.append(int(l))
    return tuple(out)


def pose(stamp, lattice, last_action):
    # The same product as the Rust side (`l as f64 * 0.2`): bit-identical positions.
    return Pose(stamp, lattice, tuple(l * LATTICE_M for l in lattice), last_action)


class Vehicle:
    """Per-environment lattice state; `on_control` and `on_actions` return the pose batch to
    publish once a control has everything it needs (a step waits for its action)."""

    def __init__(self, start):
        self.start = start
        self.lattice = {}
        self.pending = None  # the control batch waiting for its actions
        self.actions = {}  # stamp -> action index, for the pending steps
        self.done = None  # (stamps, poses) of the last answered control
        self.lock = threading.Lock()

    def on_control(self, items):
        with self.lock:
            items = [c for c in items if c.kind != "close"]
            stamps = tuple(c.stamp for c in items)
            if self.done is not None and self.done[0] == stamps:
                # The master re-sends a control whose outputs it lacks: the same poses again,
                # never the action applied twice.
                return self.done[1]
            # A newer control supersedes a pending one (a held tick replaces its step).
            self.pending = items
            return self._try()

    def on_actions(self, items):
        with self.lock:
            for a in items:
                self.actions[a.stamp] = a.action
            return self._try()

    def _try(self):
        if not self.pending:
            return None
        steps = [c.stamp for c in self.pending if c.kind == "step"]
        if any(s not in self.actions for s in steps):
            return None
        out = []
        for c in self.pending:
            env = c.stamp.env
            if c.kind == "reset":
                self.lattice[env] = self.start
                out.append(pose(c.stamp, self.start, None))
            elif c.kind == "hold":
                out.append(pose(c.stamp, self.lattice[env], None))
            else:
                a = self.actions[c.stamp]
                d = DELTAS[a]
                self.lattice[env] = tuple(l + x for l, x in zip(self.lattice[env], d))
                out.append(pose(c.stamp, self.lattice[env], a))
        self.done = (tuple(c.stamp for c in self.pending), out)
        self.pending = None
        # Actions of this tick or older can never be used again.
        newest = max(c.stamp.tick for c in out) if out else 0
        self.actions = {s: a for s, a in self.actions.items() if s.tick > newest}
        return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sim", default="auv", help="simulation name, the <sim> of the keys")
    ap.add_argument("--connect", action="append", default=[], help="zenoh endpoint to connect to (repeatable)")
    ap.add_argument("--listen", action="append", default=[], help="zenoh endpoint to listen on (repeatable)")
    ap.add_argument("--no-gossip", action="store_true", help="only the explicit endpoints")
    ap.add_argument("--start", default="0,0,6", help="the scene's world.start, metres (x,y,z)")
    ap.add_argument("--clock", choices=("lockstep", "wall"), default="lockstep",
                    help="the master's --clock: in wall-clock mode read the actions on action/lockstep")
    ap.add_argument("--stay", action="store_true", help="keep running when the master goes (default: exit)")
    ap.add_argument("--max-seconds", type=float, default=600.0, help="exit after this long")
    args = ap.parse_args(argv)

    start = lattice_from_metres(float(c) for c in args.start.split(","))
    session = open_session(args.connect, args.listen, gossip=not args.no_gossip)
    driver = Driver(session, args.sim, "vehicle")
    out = driver.publisher("vehicle/pose")
    vehicle = Vehicle(start)
    sent = [0]

    def publish(poses):
        if poses is not None:
            out.put(encode_batch(poses))
            sent[0] += 1

    def on_control(sample):
        try:
            items = decode_batch(sample.payload.to_bytes(), Control)
        except SchemaError as e:
            print(f"vehicle: skipped a control batch: {e}", file=sys.stderr)
            return
        publish(vehicle.on_control(items))

    def on_actions(sample):
        try:
            items = decode_batch(sample.payload.to_bytes(), ActionMsg)
        except SchemaError as e:
            print(f"vehicle: skipped an action batch: {e}", file=sys.stderr)
            return
        publish(vehicle.on_actions(items))

    driver.subscribe("control", on_control)
    driver.subscribe("action/lockstep" if args.clock == "wall" else "action", on_actions)
    driver.announce()
    done = threading.Event()
    if not args.stay:
        driver.on_master_gone(done.set)
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    done.wait(args.max_seconds)
    print(f"vehicle: sent {sent[0]} pose batches", file=sys.stderr)
    session.close()


if __name__ == "__main__":
    main()
