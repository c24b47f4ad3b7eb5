"""The policy registry: one name resolves to one policy object, whatever kind it is.

``get_policy`` takes

- a baseline name (``wsg50``, ``wsg50-f2f``, ``imprint``, ``imprint-f2f``, ``passive``, ``random``, ``passive-1step``,
  ``wsg50-1step``, ``passive-fixed:N``, ...; ``curate.evaluation.baselines``);
- ``scripted:<strategy>`` (``curate.evaluation.scripted``);
- a trained policy folder, ``config.json`` + ``policy.safetensors``: a SAC actor
  (``curate.rl.policy``), or a camera student when config.json says ``"kind": "student"``
  (``curate.rl.student``; it asks the env for ``observation="student"`` and its camera
  through ``env_overrides``), or a chooser over the expert's candidates when it says
  ``"kind": "chooser"`` (``curate.rl.expert.chooser``);
- a bare folder name (``pin4x4-sac``) that is none of those but names exactly one folder
  among ``./policies/NAME`` and the repository's ``policies/NAME``: that folder.

It sits above both the baselines and ``rl/``, so neither imports the other to resolve a name;
``curate eval`` resolves its ``--policy`` here and hands ``evaluate`` the object.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from curate.errors import CurateError

POLICY_HELP = ("a baseline (wsg50, wsg50-f2f, imprint, imprint-f2f, passive, random, passive-1step, ...), "
               "scripted:<strategy>, or a policy folder (a bare name NAME finds policies/NAME)")

REPO_POLICIES = Path(__file__).resolve().parent.parent / "policies"
"""The repository's ``policies/`` folder: there in a source checkout, absent in a wheel."""


def get_policy(name_or_path: str) -> Any:
    """The policy ``name_or_path`` names (a ``curate.evaluation.baselines.Policy``).

    A folder given with a ``/`` in it keeps that string as its ``label`` (the name its tables
    and logs carry, ``curate.rl.policy.load_policy``); every other policy goes by its ``name``.

    A bare name that is no baseline and no folder here is looked for as ``./policies/NAME``
    and in the repository's ``policies/NAME``. It resolves only when that is unambiguous:
    exactly one such folder exists (both paths may lead to the same one, from the repository's
    root). The policy is then loaded as if that path had been given (``policies/NAME`` from
    the current folder, else the repository's absolute path), so its tables carry that path as
    their label. Two different folders are refused with both named.

    Raises: CurateError for an unknown name, an unknown strategy, a path with a ``/`` where no
    folder is, two folders of a bare name, or a file that is not a policy folder.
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
        return _load_folder(name_or_path)
    if p.exists():
        raise CurateError(f"{p}: a trained policy is a folder (config.json + policy.safetensors), not a file")
    if "/" in name_or_path:
        raise CurateError(_no_such_folder(p))
    found = policy_folders(name_or_path)
    if len(found) == 1:
        return _load_folder(str(found[0]))
    if found:
        raise CurateError(f"policy {name_or_path!r} is ambiguous: did you mean "
                          f"{' or '.join(map(str, found))}?")
    raise CurateError(f"unknown policy {name_or_path!r}: use one of {', '.join(BASELINES)}, "
                      "scripted:<strategy>, or a policy folder")


def policy_folders(name: str) -> list[Path]:
    """The distinct existing folders a bare policy ``name`` may mean: ``policies/NAME`` under
    the current folder, then under the repository (one entry where both are the same)."""
    found: list[Path] = []
    for cand in (Path("policies") / name, REPO_POLICIES / name):
        if cand.is_dir() and not any(cand.samefile(f) for f in found):
            found.append(cand)
    return found


def _no_such_folder(path: Path) -> str:
    """The message for a policy path with a ``/`` that leads nowhere."""
    msg = f"{path}: no such policy folder (from {Path.cwd()})"
    in_repo = REPO_POLICIES.parent / path
    if not path.is_absolute() and in_repo.is_dir():
        msg += f"; did you mean {in_repo}?"
    return msg


def _load_folder(path: str) -> Any:
    from curate.rl.expert.chooser import is_chooser_folder, load_chooser
    from curate.rl.policy import load_policy

    if is_chooser_folder(path):
        return load_chooser(path)
    return load_policy(path)
