"""The policy registry: one name resolves to one policy object, whatever kind it is.

``get_policy`` takes

- a baseline name (``wsg50``, ``wsg50-f2f``, ``passive``, ``random``, ``passive-1step``,
  ``wsg50-1step``, ``passive-fixed:N``, ...; ``curate.evaluation.baselines``);
- ``scripted:<strategy>`` (``curate.evaluation.scripted``);
- a trained policy folder, ``config.json`` + ``policy.safetensors``: a SAC actor
  (``curate.rl.policy``), or a camera student when config.json says ``"kind": "student"``
  (``curate.rl.student``; it asks the env for ``observation="student"`` and its camera
  through ``env_overrides``).

It sits above both the baselines and ``rl/``, so neither imports the other to resolve a name;
``curate eval`` resolves its ``--policy`` here and hands ``evaluate`` the object.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from curate.errors import CurateError

POLICY_HELP = ("a baseline (wsg50, wsg50-f2f, passive, random, passive-1step, ...), "
               "scripted:<strategy>, or a policy folder")


def get_policy(name_or_path: str) -> Any:
    """The policy ``name_or_path`` names (a ``curate.evaluation.baselines.Policy``).

    A folder given with a ``/`` in it keeps that string as its ``label`` (the name its tables
    and logs carry, ``curate.rl.policy.load_policy``); every other policy goes by its ``name``.

    Raises: CurateError for an unknown name, an unknown strategy, or a file that is not a
    policy folder.
    """
    from curate.evaluation.baselines import BASELINES, get_baseline

    base = get_baseline(name_or_path)
    if base is not None:
        return base
    if name_or_path.startswith("scripted:"):
        from curate.evaluation.scripted import LIBRARY, ScriptedPolicy

        if name_or_path[9:] not in LIBRARY:
            raise CurateError(f"unknown scripted strategy {name_or_path[9:]!r}; choose from {', '.join(LIBRARY)}")
        return ScriptedPolicy(name_or_path[9:])
    p = Path(name_or_path)
    if p.is_dir():
        from curate.rl.policy import load_policy

        return load_policy(name_or_path)
    if p.exists():
        raise CurateError(f"{p}: a trained policy is a folder (config.json + policy.safetensors), not a file")
    raise CurateError(f"unknown policy {name_or_path!r}: use one of {', '.join(BASELINES)}, "
                      "scripted:<strategy>, or a policy folder")
