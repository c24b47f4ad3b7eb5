"""Task-specific imprint fingers for the WSG50 (docs/fingers.md).

Per object: the WSG50's flat 30 x 73 x 23 mm jaw blocks close on the object at its bench start
pose (its resting pose at the design yaw, centred between the jaws as the bench places it), and
the object, grown by a clearance and swept along the closing axis, is cut out of each block with
manifold3d. Each finger is decomposed for collision with the project's CoACD stage, and the pair
is stored content-addressed beside the manifest's objects, keyed by the object's key, the block,
the clearance and the yaw. The bench (``EnvConfig.fingers = "imprint"``, the ``imprint`` and
``imprint-f2f`` baselines) loads the pair in place of the flat pads.

Modules: ``imprint`` (the design, one pair, the store), ``build`` (a manifest split on a worker
pool), ``cli`` (``curate fingers imprint``).
"""

from __future__ import annotations

from curate.sim.fingers.imprint import (
    FINGER_VERSION,
    FingerConfig,
    FingerStore,
    PairResult,
    find_pair,
    finger_key,
    imprint_pair,
    require_pair,
)

__all__ = ["FINGER_VERSION", "FingerConfig", "FingerStore", "PairResult", "finger_key", "find_pair",
           "imprint_pair", "require_pair"]
