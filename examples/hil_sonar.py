#!/usr/bin/env python3
"""An external sonar driver for `--sonar external` (hardware in the loop), written against the
wire contract only (schemas/schema.cddl), with the official eclipse-zenoh client and cbor2:

    pip install eclipse-zenoh cbor2

It follows the vehicle on `auv/<sim>/vehicle/pose` (as a real sonar rides on the vehicle) and
publishes, for every pose, one SonarFrame batch on `auv/<sim>/sonar/frame`, stamped with the
pose's stamp. The obstacles are a scripted scenario that the co-simulation itself does not know:
four cubes shuttling across the straight line to the target. Positions depend on the tick
only, so the scenario is reproducible.

    python3 examples/hil_sonar.py --sim auv --connect tcp/127.0.0.1:7447
"""

import argparse
import json
import math
import signal
import sys
import threading

import cbor2
import zenoh

SCHEMA_VERSION = 1


def shuttle_x(tick, speed, phase):
    """Uniform round trip between x = -5 and x = +5, `speed` m per step."""
    return 5.0 - abs(((speed * tick + phase) % 20.0) - 10.0)


def scenario(tick):
    """(track, centre, half_extents) of every scripted obstacle at `tick`, metres: four cubes
    shuttling across the straight line to the target."""
    return [
        (1, [shuttle_x(tick, 0.10, 0.0), 12.0, 6.0], [1.0, 1.0, 1.0]),
        (2, [shuttle_x(tick, 0.06, 7.0), 22.0, 6.0], [1.0, 1.0, 1.0]),
        (3, [shuttle_x(tick, 0.08, 3.0), 31.0, 6.0], [1.0, 1.0, 1.0]),
        (4, [shuttle_x(tick, 0.12, 12.0), 40.0, 6.0], [1.0, 1.0, 1.0]),
    ]


def surface_distance(p, c, h):
    d = [max(abs(p[i] - c[i]) - h[i], 0.0) for i in range(3)]
    return math.sqrt(sum(x * x for x in d))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sim", default="auv", help="simulation name, the <sim> of the keys")
    ap.add_argument("--connect", action="append", default=[], help="zenoh endpoint (repeatable)")
    ap.add_argument("--range", type=float, default=15.0, help="sonar range to the obstacle surface, m")
    ap.add_argument("--max-seconds", type=float, default=600.0, help="exit after this long")
    args = ap.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    session = zenoh.open(conf)
    frames = session.declare_publisher(f"auv/{args.sim}/sonar/frame")
    sent = [0]

    def on_pose(sample):
        try:
            batch = cbor2.loads(sample.payload.to_bytes())
            if batch.get("v") != SCHEMA_VERSION:
                return
            items = []
            for pose in batch["items"]:
                p = [float(x) for x in pose["position"]]
                tick = pose["stamp"]["tick"]
                dets = [
                    {"track": t, "center": c, "half_extents": h}
                    for (t, c, h) in scenario(tick)
                    if surface_distance(p, c, h) <= args.range
                ]
                items.append({"stamp": pose["stamp"], "origin": p, "detections": dets})
            frames.put(cbor2.dumps({"v": SCHEMA_VERSION, "items": items}))
            sent[0] += 1
        except Exception as e:  # a bad pose must not kill the driver
            print(f"hil_sonar: skipped a pose: {e}", file=sys.stderr)

    _sub = session.declare_subscriber(f"auv/{args.sim}/vehicle/pose", on_pose)
    # Announced after subscribing: whoever sees the token knows poses will be answered. The
    # master waits for this name (`<node>-driver`) before the first tick.
    _token = session.liveliness().declare_token(f"auv/{args.sim}/@alive/sonar-driver")
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    done.wait(args.max_seconds)
    print(f"hil_sonar: sent {sent[0]} frames", file=sys.stderr)
    session.close()


if __name__ == "__main__":
    main()
