"""Building blocks for an external source of the AUV co-simulation (see docs/drivers.md).

- `auv_driver.frames`: the wire types of schemas/schema.cddl and their CBOR batches;
- `auv_driver.bus`: a Zenoh session, the keys, the readiness token and stamp pairing;
- `auv_driver.exact_sonar`: a reference driver that reproduces the built-in exact sonar;
- `auv_driver.vehicle`: a reference vehicle (pose) driver that reproduces the built-in
  lattice kinematics.
"""

from .frames import (
    SCHEMA_VERSION,
    ActionMsg,
    Control,
    Detection,
    ObstacleState,
    ObstacleTruth,
    Pose,
    SonarFrame,
    Stamp,
    decode_batch,
    encode_batch,
)
from .bus import Driver, StampPairer, key, master_world, open_session

__all__ = [
    "SCHEMA_VERSION",
    "ActionMsg",
    "Control",
    "Detection",
    "Driver",
    "ObstacleState",
    "ObstacleTruth",
    "Pose",
    "SonarFrame",
    "Stamp",
    "StampPairer",
    "decode_batch",
    "master_world",
    "encode_batch",
    "key",
    "open_session",
]
