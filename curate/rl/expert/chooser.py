"""The chooser: from the first observation, P(hold) for every candidate of the expert's table.

    curate train-chooser --table DIR [--table DIR ...] --fit-split train/fit --val-table DIR \
        --out policies/NAME [--workers N]

A Dex-Net-style grasp scorer over a fixed candidate set. The network maps the observation at
reset (the object's pose and DGCNN feature, the gripper's pose in the object frame, every
pin's ray distance and hit point in the object frame) to one logit per candidate; it is
fitted with a masked binary cross-entropy on the table's episodes of the ``--fit-split``
objects, each (object, yaw) unit a row and each candidate run there a label.

At reset the policy scores the candidates and runs the best closed-loop, as ``curate eval``
runs that candidate alone. Passive is a candidate, and another is taken only when its
P(hold) beats passive's by ``margin``, chosen by 5-fold cross-validation over the fit objects
(grouped by object): each fold's held-out units are scored by the candidate the network
fitted on the other folds picks, with that candidate's recorded outcome on that very episode.
No candidate is ever tried in the simulator at evaluation: an episode is one episode.

Files of a chooser folder: ``config.json`` (``"kind": "chooser"``, the candidates, the
feature layout, the margin, the fit record), ``policy.safetensors`` (the network and the
feature normalisation), ``validation.json`` and ``README.md``.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from curate.errors import CurateError

KIND = "chooser"
FEATURES = ("object_position", "object_quaternion", "gripper_position_object", "gripper_quaternion_object",
            "pin_distance", "pin_hit_object", "object_feature")
"""The parts of the first observation the network reads (curate.sim.env.split_observation)."""


@dataclass
class ChooserConfig:
    """Settings of ``curate train-chooser`` (each field is a flag)."""

    table: list[str] = field(default_factory=list)
    """Expert tables (curate expert --out folders) to fit on; only their --fit-split objects are used."""
    fit_split: str = "train/fit"
    """The objects the network is fitted on (a split expression of the tables' manifest)."""
    val_table: str = ""
    """An expert table on the validation objects: the chooser runs on its episodes, paired with its passive and its oracle."""
    out: str = ""
    """The policy folder to write."""
    min_share: float = 0.9
    """A candidate is kept if it was run on at least this share of the fit units."""
    hidden: int = 128
    """Width of the network's two hidden layers."""
    epochs: int = 400
    """Full-batch Adam steps."""
    lr: float = 3e-3
    """Adam's learning rate."""
    weight_decay: float = 1e-3
    """AdamW weight decay."""
    dropout: float = 0.2
    """Dropout after each hidden layer."""
    margins: list[float] = field(default_factory=lambda: [0.0, 0.05, 0.1, 0.2, 0.3, 1.0])
    """Margins over passive's P(hold) that cross-validation chooses from (1.0 = always passive)."""
    seed: int = 0
    """Seeds the folds, the initialisation and dropout."""
    workers: int = 2
    """Simulator processes for the first observations and the validation episodes."""


UNIT_STRIDE = 1000
"""Unit numbers per table in :func:`load_units`: a table has fewer units per object."""


class Units(NamedTuple):
    """The table as arrays: one row per (object, yaw) unit."""

    keys: list[tuple[str, int]]
    """(object, yaw_index) of each row."""
    x: np.ndarray
    """(n, d) float32 features of the first observation."""
    y: np.ndarray
    """(n, k) float32 held (1) or dropped (0) per candidate."""
    mask: np.ndarray
    """(n, k) bool: whether the candidate was run on the unit."""


# --------------------------------------------------------------------------- features
def features(obs: np.ndarray) -> np.ndarray:
    """(obs_size,) state observation -> (d,) float32 chooser input (:data:`FEATURES`)."""
    from curate.sim.env import grid_from_observation_size, split_observation

    obs = np.asarray(obs, dtype=np.float32)
    parts = split_observation(obs, grid_from_observation_size(obs.shape[-1]))
    return np.concatenate([np.asarray(parts[k], np.float32).ravel() for k in FEATURES])


_W: dict[str, Any] = {}


def _init_reset(manifest: str, split: str) -> None:
    from curate.rl.expert.table import expert_env

    _W["env"] = expert_env(manifest, split)


def _first_obs(unit: tuple[str, int, float, int]) -> tuple[str, int, np.ndarray]:
    oid, j, yaw, seed = unit
    obs, _ = _W["env"].reset(seed=int(seed), options={"object": oid, "yaw_deg": yaw})
    return oid, j, features(obs)


def first_features(table: Path, workers: int) -> dict[tuple[str, int], np.ndarray]:
    """The chooser input of every unit of an expert table, from a reset of the env at the
    unit's object, yaw and seed; cached in ``table/first_features.npz``."""
    from curate.build.backends import LOCAL, map_unordered
    from curate.rl.expert.table import Table

    meta = json.loads((table / "expert.json").read_text())["settings"]
    units = sorted({(r["object"], r["yaw_index"], r["yaw_deg"], r["seed"]) for r in Table(table, 256).load()})
    cache = table / "first_features.npz"
    have: dict[tuple[str, int], np.ndarray] = {}
    if cache.is_file():
        z = np.load(cache, allow_pickle=False)
        have = {(o, int(j)): x for o, j, x in zip(z["object"], z["yaw_index"], z["x"])}
    todo = [u for u in units if (u[0], u[1]) not in have]
    if todo:
        for oid, j, x in map_unordered(_first_obs, todo, workers, _init_reset, (meta["manifest"], meta["split"]), LOCAL):
            have[(oid, j)] = x
        keys = sorted(have)
        np.savez(cache, object=np.array([k[0] for k in keys]), yaw_index=np.array([k[1] for k in keys]),
                 x=np.stack([have[k] for k in keys]))
    return have


def load_units(tables: list[Path], candidates: list[str] | None, objects: set[str] | None, workers: int,
               min_share: float = 0.9) -> tuple[Units, list[str], dict[tuple[str, int], dict[str, dict[str, Any]]]]:
    """The units of ``tables`` whose object is in ``objects`` (all when None), with the named
    candidates (those run on at least ``min_share`` of the units when None, passive first).
    Also returns every row by unit and candidate, for scoring choices."""
    from curate.rl.expert.paired import table_units

    rows_by: dict[tuple[str, int], dict[str, dict[str, Any]]] = {}
    feats: dict[tuple[str, int], np.ndarray] = {}
    for i, t in enumerate(tables):
        if not (t / "expert.json").is_file():
            raise CurateError(f"{t}: not an expert table (no expert.json)")
        # Two tables number their units alike (unit 0, 1, ...) but run other episodes (another
        # --seed gives other yaws and seeds): the i-th table's unit j is unit j + i * UNIT_STRIDE.
        off = i * UNIT_STRIDE
        rows_by.update({(o, j + off): by for (o, j), by in table_units(t)[1].items()
                        if objects is None or o in objects})
        feats.update({(o, j + off): x for (o, j), x in first_features(t, workers).items()})
    keys = sorted(k for k in rows_by if "passive" in rows_by[k])
    if not keys:
        raise CurateError(f"{', '.join(map(str, tables))}: no unit with a passive episode among the chosen objects")
    if candidates is None:
        counts: dict[str, int] = {}
        for k in keys:
            for c in rows_by[k]:
                if not c.startswith("pattern:"):
                    counts[c] = counts.get(c, 0) + 1
        candidates = ["passive", *sorted(c for c, n in counts.items() if c != "passive" and n >= min_share * len(keys))]
    y = np.zeros((len(keys), len(candidates)), np.float32)
    mask = np.zeros_like(y, dtype=bool)
    for i, k in enumerate(keys):
        for j, c in enumerate(candidates):
            if c in rows_by[k]:
                y[i, j] = float(rows_by[k][c]["success"])
                mask[i, j] = True
    x = np.stack([feats[k] for k in keys]).astype(np.float32)
    return Units(keys, x, y, mask), candidates, rows_by


# --------------------------------------------------------------------------- the network
def make_net(d: int, k: int, hidden: int, dropout: float) -> Any:
    import torch.nn as nn

    return nn.Sequential(nn.Linear(d, hidden), nn.LayerNorm(hidden), nn.ReLU(), nn.Dropout(dropout),
                         nn.Linear(hidden, hidden), nn.LayerNorm(hidden), nn.ReLU(), nn.Dropout(dropout),
                         nn.Linear(hidden, k))


def fit_net(u: Units, cfg: ChooserConfig, seed: int) -> tuple[Any, np.ndarray, np.ndarray]:
    """The network fitted on ``u`` (full batch, masked BCE), with the normalisation (mean, std)."""
    import torch

    torch.manual_seed(seed)
    mean = u.x.mean(0)
    std = u.x.std(0) + 1e-6
    x = torch.as_tensor((u.x - mean) / std)
    y = torch.as_tensor(u.y)
    m = torch.as_tensor(u.mask, dtype=torch.float32)
    net = make_net(x.shape[1], y.shape[1], cfg.hidden, cfg.dropout)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    net.train()
    for _ in range(cfg.epochs):
        loss = (torch.nn.functional.binary_cross_entropy_with_logits(net(x), y, reduction="none") * m).sum() / m.sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    return net, mean, std


def predict(net: Any, mean: np.ndarray, std: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(n, d) features -> (n, k) P(hold)."""
    import torch

    with torch.no_grad():
        return torch.sigmoid(net(torch.as_tensor((np.atleast_2d(x) - mean) / std, dtype=torch.float32))).numpy()


def choose(p: np.ndarray, margin: float, mask: np.ndarray | None = None) -> np.ndarray:
    """(n, k) P(hold), passive in column 0 -> (n,) chosen column: the best, if it beats passive
    by more than ``margin``, else passive. ``mask`` limits each row to the candidates run there."""
    q = p if mask is None else np.where(mask, p, -np.inf)
    best = q.argmax(1)
    return np.where(q[np.arange(len(q)), best] > p[:, 0] + margin, best, 0)


def _folds(keys: list[tuple[str, int]], n: int, seed: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    objs = sorted({k[0] for k in keys})
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(objs))
    fold_of = {objs[i]: f % n for f, i in enumerate(order)}
    f = np.array([fold_of[k[0]] for k in keys])
    for i in range(n):
        yield np.flatnonzero(f != i), np.flatnonzero(f == i)


def cross_validate(u: Units, cfg: ChooserConfig) -> dict[str, Any]:
    """5-fold (by object; fewer folds with fewer objects) held-out S of the choice at every
    margin, beside passive and the oracle on the same units."""
    n_obj = len({k[0] for k in u.keys})
    res: dict[str, Any] = {"units": len(u.keys), "objects": n_obj,
                           "passive_S": round(100 * float(u.y[:, 0].mean()), 1),
                           "oracle_S": round(100 * float((u.y * u.mask).max(1).mean()), 1)}
    if n_obj < 2:
        # nothing to hold out: the choice falls back on passive everywhere
        return {**res, "by_margin": None, "margin": max(cfg.margins), "note": "one object: no cross-validation"}
    held: dict[float, list[float]] = {m: [] for m in cfg.margins}
    for tr, te in _folds(u.keys, min(5, n_obj), cfg.seed):
        sub = Units([u.keys[i] for i in tr], u.x[tr], u.y[tr], u.mask[tr])
        net, mean, std = fit_net(sub, cfg, cfg.seed)
        p = predict(net, mean, std, u.x[te])
        for m in cfg.margins:
            c = choose(p, m, u.mask[te])
            held[m] += list(u.y[te][np.arange(len(te)), c])
    res["by_margin"] = {str(m): round(100 * float(np.mean(v)), 1) for m, v in held.items()}
    # the largest S, and on a tie the largest margin (the choice closest to passive)
    res["margin"] = max(cfg.margins, key=lambda m: (res["by_margin"][str(m)], m))
    return res


# --------------------------------------------------------------------------- the policy
class ChooserPolicy:
    """Scores the candidates on the first observation, then runs the best one's episode."""

    gripper = "pin"

    def __init__(self, net: Any, mean: np.ndarray, std: np.ndarray, candidates: list[str], margin: float,
                 name: str = "chooser"):
        self.net, self.mean, self.std = net, mean, std
        self.candidates = list(candidates)
        self.margin = float(margin)
        self.name = name
        self.label: str | None = None
        self._pols: dict[str, Any] = {}
        self._chosen: Any = None
        self._seed: int | None = None
        self._info: dict[str, Any] | None = None
        self.last_choice: str | None = None
        self.last_p: np.ndarray | None = None

    def reset(self, seed: int | None) -> None:
        self._seed, self._chosen, self._info = seed, None, None

    def begin_episode(self, info: dict[str, Any]) -> None:
        self._info = info

    def _policy(self, name: str) -> Any:
        if name not in self._pols:
            from curate.rl.expert.candidates import make_policy

            self._pols[name] = make_policy(name)
        return self._pols[name]

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self._chosen is None:
            p = predict(self.net, self.mean, self.std, features(obs)[None])
            c = int(choose(p, self.margin)[0])
            self.last_choice, self.last_p = self.candidates[c], p[0]
            self._chosen = self._policy(self.last_choice)
            self._chosen.reset(self._seed)
            if self._info is not None and hasattr(self._chosen, "begin_episode"):
                self._chosen.begin_episode(self._info)
        return self._chosen.act(obs)


def is_chooser_folder(path: str | Path) -> bool:
    """Whether ``path/config.json`` says ``"kind": "chooser"``."""
    try:
        return json.loads((Path(path) / "config.json").read_text()).get("kind") == KIND
    except (OSError, json.JSONDecodeError, AttributeError):
        return False


def load_chooser(path: str | Path) -> ChooserPolicy:
    """The chooser in folder ``path``; a ``path`` with a ``/`` becomes its ``label``."""
    from curate.rl.checkpoint import load_tensors, loaded_from, policy_files

    p = Path(path)
    cfg_path, w_path = policy_files(p)
    try:
        cfg = json.loads(cfg_path.read_text())
        net = make_net(int(cfg["input_dim"]), len(cfg["candidates"]), int(cfg["hidden"]), 0.0)
    except (json.JSONDecodeError, KeyError, OSError, TypeError) as e:
        raise CurateError(f"{cfg_path}: cannot read the chooser's config ({e})") from e
    state = load_tensors(w_path)
    try:
        net.load_state_dict({k[4:]: v for k, v in state.items() if k.startswith("net.")})
    except RuntimeError as e:
        raise CurateError(f"{w_path}: weights do not match config.json ({e})") from e
    net.eval()
    pol = ChooserPolicy(net, state["mean"].numpy(), state["std"].numpy(), cfg["candidates"], cfg["margin"],
                        name=p.name)
    return loaded_from(pol, path)


# --------------------------------------------------------------------------- validation
def validate(folder: Path, val_table: Path, workers: int) -> dict[str, Any]:
    """The chooser on every unit of ``val_table`` (its object, yaw and seed), paired with the
    table's passive episode there, beside the table's per-episode oracle
    (:func:`curate.rl.expert.paired.validate_policy`; ``chooser`` is its ``policy``)."""
    from curate.rl.expert.paired import validate_policy

    v = validate_policy(str(folder), val_table, workers, load_chooser)
    return {"chooser": v["policy"], **v}


# --------------------------------------------------------------------------- the command
def train_chooser(cfg: ChooserConfig) -> dict[str, Any]:
    """Fit, cross-validate, write the folder, and validate on ``cfg.val_table`` if given."""
    import torch

    from curate.rl.checkpoint import save_tensors, write_json
    from curate.sim.env import select_objects

    if not cfg.table or not cfg.out:
        raise CurateError("curate train-chooser needs --table and --out")
    tables = [Path(t) for t in cfg.table]
    manifest = json.loads((tables[0] / "expert.json").read_text())["settings"]["manifest"]
    doc = json.loads(Path(manifest).read_text())
    fit_objects = {o["id"] for o in select_objects(doc, cfg.fit_split, manifest)}
    if cfg.val_table:
        vmeta = json.loads((Path(cfg.val_table) / "expert.json").read_text())["settings"]
        val_objects = {o["id"] for o in select_objects(json.loads(Path(vmeta["manifest"]).read_text()),
                                                      vmeta["split"], vmeta["manifest"])}
        if fit_objects & val_objects:
            raise CurateError(f"--fit-split {cfg.fit_split} and the validation table share "
                              f"{len(fit_objects & val_objects)} objects; fit on others")
    u, candidates, _ = load_units(tables, None, fit_objects, cfg.workers, cfg.min_share)
    cv = cross_validate(u, cfg)
    net, mean, std = fit_net(u, cfg, cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    state = {f"net.{k}": v for k, v in net.state_dict().items()}
    state.update(mean=torch.as_tensor(mean), std=torch.as_tensor(std))
    save_tensors(state, out / "policy.safetensors")
    config = {"kind": KIND, "candidates": candidates, "margin": cv["margin"], "input_dim": int(u.x.shape[1]),
              "hidden": cfg.hidden, "features": list(FEATURES), "env": {"gripper": "pin", "mode": "gwl"},
              "fit": {"tables": [str(t) for t in tables], "fit_split": cfg.fit_split, "units": len(u.keys),
                      "objects": len({k[0] for k in u.keys}), "cross_validation": cv,
                      "settings": {k: v for k, v in asdict(cfg).items() if k not in ("out", "workers")}}}
    write_json(out / "config.json", config)
    report: dict[str, Any] = {"fit": config["fit"]}
    if cfg.val_table:
        report["validation"] = validate(out, Path(cfg.val_table), cfg.workers)
        write_json(out / "validation.json", report["validation"])
    return report


def configure_train_chooser(p: argparse.ArgumentParser) -> None:
    from curate.cliutil import add_dataclass_args

    add_dataclass_args(p, ChooserConfig)


def run_train_chooser(args: argparse.Namespace) -> int:
    from curate.cliutil import dataclass_from_args

    cfg = dataclass_from_args(ChooserConfig, args)
    rep = train_chooser(cfg)
    cv = rep["fit"]["cross_validation"]
    print(f"fit: {rep['fit']['units']} units on {rep['fit']['objects']} objects; 5-fold held-out S by margin "
          f"{cv['by_margin']} (passive {cv['passive_S']}, oracle {cv['oracle_S']}); margin {cv['margin']}")
    v = rep.get("validation")
    if v:
        print(f"validation: {v['units']} episodes on {v['objects']} objects: chooser {v['chooser']['S']}%, "
              f"passive {v['passive']['S']}%, oracle {v['oracle']['S']}%; {v['wins']} wins / {v['losses']} losses "
              f"against passive (McNemar p = {v['mcnemar_p']}); choices {v['choices']}")
    return 0
