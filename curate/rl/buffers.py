"""Replay buffers: a self-exploration FIFO and a fixed pre-collected buffer, sampled together.

A transition holds the object by reference: an index into the buffer's object table, whose
rows are the object's id and its cached 512-d feature. The stored observations are compact
(:meth:`ObsLayout.compact`: no feature, no pin one-hots), so a 4x4 transition is
2 x 483 float32 values of observation plus the action, two rewards, the done flag and the
object index: see :func:`bytes_per_transition`.

State round-trips through plain arrays (``state_dict`` / ``load_state_dict``), saved with
``numpy.savez`` and read back with ``allow_pickle=False``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from curate.rl.networks import ObsLayout


class Batch(NamedTuple):
    """A training batch; B transitions, full observations rebuilt from the compact ones."""

    obs: torch.Tensor
    """(B, obs_size) float32."""
    action: torch.Tensor
    """(B, A) float32, env units (metres for pins, [0, 1] for chi)."""
    reward: torch.Tensor
    """(B, 2) float32: (r_grasp, r_effici), already scaled for learning."""
    next_obs: torch.Tensor
    """(B, obs_size) float32."""
    done: torch.Tensor
    """(B,) float32: 1 where the episode ended at this transition."""
    object_index: torch.Tensor
    """(B,) int64 rows of the object table (the end-to-end mode encodes their clouds)."""
    demo: torch.Tensor
    """(B,) bool: the transition comes from a scripted demonstration (the warm start)."""


class Transition(NamedTuple):
    """One env step as the rollout workers send it (numpy, compact observations)."""

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    done: float
    object_id: str


class ObjectTable:
    """Object id -> row, with each object's cached feature (rows, 512) float32."""

    def __init__(self) -> None:
        self.ids: list[str] = []
        self._row: dict[str, int] = {}
        self.features = np.zeros((0, 512), dtype=np.float32)

    def add(self, object_id: str, feature: np.ndarray) -> int:
        row = self._row.get(object_id)
        if row is not None:
            return row
        self._row[object_id] = len(self.ids)
        self.ids.append(object_id)
        self.features = np.concatenate([self.features, np.asarray(feature, np.float32)[None]], axis=0)
        return len(self.ids) - 1

    def row(self, object_id: str) -> int:
        return self._row[object_id]

    def __contains__(self, object_id: str) -> bool:
        return object_id in self._row

    def state_dict(self) -> dict[str, np.ndarray]:
        return {"object_ids": np.array(self.ids, dtype=np.str_), "object_features": self.features}

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        self.ids = [str(x) for x in d["object_ids"]]
        self._row = {k: i for i, k in enumerate(self.ids)}
        self.features = np.asarray(d["object_features"], dtype=np.float32).reshape(len(self.ids), -1)


class ReplayBuffer:
    """A ring buffer of ``capacity`` transitions; when full the oldest is overwritten (FIFO)."""

    def __init__(self, capacity: int, layout: ObsLayout):
        self.capacity = int(capacity)
        self.layout = layout
        c, k, a = self.capacity, layout.compact_size(), layout.action_size
        self.obs = np.zeros((c, k), np.float32)
        self.next_obs = np.zeros((c, k), np.float32)
        self.action = np.zeros((c, a), np.float32)
        self.reward = np.zeros((c, 2), np.float32)
        self.done = np.zeros(c, np.float32)
        self.object_index = np.zeros(c, np.int32)
        self.demo = np.zeros(c, np.bool_)
        self.order = np.zeros(c, np.int64)
        """Insertion number of each slot (tests and debugging read the FIFO order from it)."""
        self.ptr = 0
        self.size = 0
        self.added = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs: np.ndarray, action: np.ndarray, reward: np.ndarray, next_obs: np.ndarray,
            done: float, object_index: int, demo: bool = False) -> None:
        i = self.ptr
        self.obs[i] = obs
        self.next_obs[i] = next_obs
        self.action[i] = action
        self.reward[i] = reward
        self.done[i] = done
        self.object_index[i] = object_index
        self.demo[i] = demo
        self.order[i] = self.added
        self.added += 1
        self.ptr = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def indices(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.integers(0, self.size, size=n)

    def state_dict(self) -> dict[str, np.ndarray]:
        n = self.size
        return {"obs": self.obs[:n], "next_obs": self.next_obs[:n], "action": self.action[:n],
                "reward": self.reward[:n], "done": self.done[:n], "object_index": self.object_index[:n],
                "demo": self.demo[:n], "order": self.order[:n], "meta": np.array([self.capacity, self.ptr, self.size, self.added])}

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        cap, ptr, size, added = (int(x) for x in d["meta"])
        if cap != self.capacity:
            raise ValueError(f"buffer capacity {cap} in the checkpoint, {self.capacity} configured")
        for name in ("obs", "next_obs", "action", "reward", "done", "object_index", "demo", "order"):
            getattr(self, name)[:size] = d[name]
        self.ptr, self.size, self.added = ptr, size, added


def bytes_per_transition(layout: ObsLayout) -> int:
    """Bytes one stored transition takes in :class:`ReplayBuffer` (object table excluded)."""
    return 4 * (2 * layout.compact_size() + layout.action_size + 2 + 1 + 1) + 1 + 8


class MixedSampler:
    """Samples a batch from several buffers in proportion to their capacities (the paper: 50,000
    self-exploration and 5,000 pre-collected transitions, so about 1 in 11 comes from the
    fixed buffer), or in fixed ``shares``. An empty buffer gives its share to the others."""

    def __init__(self, buffers: list[ReplayBuffer], table: ObjectTable, layout: ObsLayout, seed: int,
                 shares: list[float] | None = None):
        self.buffers = buffers
        self.table = table
        self.layout = layout
        self.rng = np.random.default_rng(seed)
        self.shares = shares
        """Fixed share of each batch per buffer (None: by capacity)."""

    def counts(self, batch_size: int) -> list[int]:
        """How many of ``batch_size`` each buffer gives (a multinomial draw over capacities or
        the fixed shares)."""
        live = [b for b in self.buffers if len(b) > 0]
        if not live:
            raise ValueError("all replay buffers are empty")
        base = self.shares if self.shares is not None else [b.capacity for b in self.buffers]
        w = np.array([float(x) if len(b) > 0 else 0.0 for b, x in zip(self.buffers, base)], dtype=np.float64)
        if w.sum() <= 0:
            w = np.array([1.0 if len(b) > 0 else 0.0 for b in self.buffers])
        return [int(x) for x in self.rng.multinomial(batch_size, w / w.sum())]

    def sample(self, batch_size: int) -> Batch:
        parts: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "next_obs", "action", "reward", "done", "object_index", "demo")}
        for buf, n in zip(self.buffers, self.counts(batch_size)):
            if n == 0:
                continue
            idx = buf.indices(n, self.rng)
            for k in parts:
                parts[k].append(getattr(buf, k)[idx])
        cat = {k: np.concatenate(v) for k, v in parts.items()}
        feat = torch.as_tensor(self.table.features[cat["object_index"]])
        return Batch(
            obs=self.layout.expand(torch.as_tensor(cat["obs"]), feat),
            action=torch.as_tensor(cat["action"]),
            reward=torch.as_tensor(cat["reward"]),
            next_obs=self.layout.expand(torch.as_tensor(cat["next_obs"]), feat),
            done=torch.as_tensor(cat["done"]),
            object_index=torch.as_tensor(cat["object_index"].astype(np.int64)),
            demo=torch.as_tensor(cat["demo"]),
        )
