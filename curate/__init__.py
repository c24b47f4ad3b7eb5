"""curate: simulation-ready grasping object sets and a pin-pression gripper bench."""

__version__ = "0.1.0"

# Bumped whenever a stage changes what it writes: it is part of every store key, so a bump
# rebuilds every object instead of serving stale results from the cache.
# "2": repair drops stray fragments, splits separate parts and flags normals it fixes (issue
# #10), which changes what it writes for some meshes (8 of pybullet's random_urdfs split).
# "3": the collision stage decimates CoACD's input, merges hulls by the error they add instead
# of re-running CoACD with a cap, refines results over a 1.5 mm error limit and measures the
# hulls after thinning (issue #10, point 9).
PIPELINE_VERSION = "3"


def _register_envs() -> None:
    # Registration stores only the entry-point string, so `import curate` stays free of
    # pybullet; gymnasium itself is imported only if installed.
    try:
        from gymnasium.envs.registration import register, registry
    except ImportError:
        return
    if "curate/PinPression-v0" not in registry:
        register(id="curate/PinPression-v0", entry_point="curate.sim.env:PinPressionEnv")


_register_envs()
