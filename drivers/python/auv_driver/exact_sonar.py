"""The reference exact sonar as an external driver: for each (pose, obstacle truth) pair of
one stamp it publishes the frame the built-in emulator gives with default settings (every
obstacle whose surface is within range, inclusive; centre and half-extents exact; track id =
obstacle id; in the truth's order). With it, `auv run --sonar external` reproduces the in-process
episode bit for bit.

    python3 -m auv_driver.exact_sonar --sim auv --connect tcp/127.0.0.1:7447
"""

import argparse
import random
import signal
import sys
import threading

from .bus import Driver, StampPairer, open_session
from .frames import Detection, ObstacleTruth, Pose, SchemaError, SonarFrame, decode_batch, encode_batch


def surface_distance_sq(p, center, half):
    """Squared distance from point `p` to the box, summed in axis order as the emulator does
    (the range test compares squares, so the result is bit-identical)."""
    d2 = 0.0
    for i in range(3):
        e = max(abs(p[i] - center[i]) - half[i], 0.0)
        d2 += e * e
    return d2


def frame(pose: Pose, truth: ObstacleTruth, max_range: float = 15.0) -> SonarFrame:
    r2 = max_range * max_range
    dets = [
        Detection(o.id, o.center, o.half_extents)
        for o in truth.obstacles
        if surface_distance_sq(pose.position, o.center, o.half_extents) <= r2
    ]
    return SonarFrame(pose.stamp, pose.position, dets)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sim", default="auv", help="simulation name, the <sim> of the keys")
    ap.add_argument("--connect", action="append", default=[], help="zenoh endpoint to connect to (repeatable)")
    ap.add_argument("--listen", action="append", default=[], help="zenoh endpoint to listen on (repeatable)")
    ap.add_argument("--no-gossip", action="store_true", help="only the explicit endpoints")
    ap.add_argument("--range", type=float, default=15.0, help="range to the obstacle surface, m (inclusive)")
    ap.add_argument("--stop-after", type=int, default=None, help="fault injection: answer this many ticks, then none (the token stays)")
    ap.add_argument("--skip", type=int, default=None, help="with --stop-after: answer again after skipping this many ticks")
    ap.add_argument("--jitter-ms", type=float, default=0.0, help="soak: delay each frame by a uniform 0..J ms")
    ap.add_argument("--drop", type=float, default=0.0, help="soak: drop this fraction of the frames (0..1)")
    ap.add_argument("--seed", type=int, default=0, help="soak: seed of the jitter and the drops")
    ap.add_argument("--stay", action="store_true", help="keep running when the master goes (default: exit)")
    ap.add_argument("--max-seconds", type=float, default=600.0, help="exit after this long")
    args = ap.parse_args(argv)

    session = open_session(args.connect, args.listen, gossip=not args.no_gossip)
    driver = Driver(session, args.sim, "sonar")
    out = driver.publisher("sonar/frame")
    pairs = StampPairer(2)
    sent = [0]
    dropped = [0]
    rng = random.Random(args.seed)
    answered = set()
    skipped = set()
    lock = threading.Lock()

    def on(channel, item_type):
        def cb(sample):
            try:
                items = decode_batch(sample.payload.to_bytes(), item_type)
            except SchemaError as e:
                print(f"exact_sonar: skipped a batch: {e}", file=sys.stderr)
                return
            both = pairs.add(channel, tuple(i.stamp for i in items), items)
            if both is None:
                return
            poses, truths = both
            stamps = tuple(p.stamp for p in poses)
            with lock:
                # A repeated tick (the master re-sends its first round) is answered again and
                # not counted.
                if stamps in skipped:
                    return
                if stamps not in answered:
                    if args.stop_after is not None and len(answered) >= args.stop_after:
                        if args.skip is None or len(skipped) < args.skip:
                            skipped.add(stamps)
                            return
                    answered.add(stamps)
                payload = encode_batch([frame(p, t, args.range) for p, t in zip(poses, truths)])
                if args.drop > 0 and rng.random() < args.drop:
                    dropped[0] += 1
                    return
                delay = rng.uniform(0.0, args.jitter_ms) / 1000.0 if args.jitter_ms > 0 else 0.0
                sent[0] += 1
            if delay > 0:
                threading.Timer(delay, out.put, (payload,)).start()
            else:
                out.put(payload)

        return cb

    driver.subscribe("vehicle/pose", on(0, Pose))
    driver.subscribe("obstacles/truth", on(1, ObstacleTruth))
    driver.announce()
    done = threading.Event()
    if not args.stay:
        driver.on_master_gone(done.set)
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    done.wait(args.max_seconds)
    print(f"exact_sonar: sent {sent[0]} frames, dropped {dropped[0]}", file=sys.stderr)
    session.close()


if __name__ == "__main__":
    main()
