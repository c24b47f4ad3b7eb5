"""The PyBullet engine: :mod:`curate.sim.scene` behind the engine interface."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from curate.bullet import import_pybullet
from curate.sim import scene as sc


class PyBulletEngine:
    """One PyBullet client, reused across episodes (each load resets the world)."""

    name = "pybullet"

    def __init__(self) -> None:
        self.client: int | None = None
        self.scene: sc.Scene | None = None

    def load(self, entry: dict[str, Any], manifest_path: Path, spec: Any, physics: sc.PhysicsConfig,
             position: np.ndarray, quaternion: np.ndarray, drive_force_n: float) -> None:
        from curate.manifest import resolve_path

        if self.client is None:
            self.client = sc.connect()
        urdf = resolve_path(manifest_path, entry["urdf"])
        self.scene = sc.build_scene(self.client, urdf, spec, physics, position, quaternion, drive_force_n)
        self.faces_palm = self.scene.faces_palm
        self.signs = self.scene.signs
        self.n_drives = len(self.scene.drive_joints)
        self.travel_m = spec.travel_m

    def step(self) -> None:
        p = import_pybullet()
        p.stepSimulation(physicsClientId=self.scene.client)

    def set_drive_targets(self, targets: np.ndarray) -> None:
        sc.set_drive_targets(self.scene, targets)

    def set_lift_target(self, z: float) -> None:
        sc.set_lift_target(self.scene, z)

    def object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return sc.object_pose(self.scene)

    def object_com(self) -> np.ndarray:
        return sc.object_com(self.scene)

    def palm_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return sc.palm_pose(self.scene)

    def slot_extensions(self) -> np.ndarray:
        return sc.slot_extensions(self.scene)

    def cast_rays(self, starts: np.ndarray, dirs: np.ndarray, length: float) -> tuple[np.ndarray, np.ndarray]:
        p = import_pybullet()
        ends = starts + dirs * length
        res = p.rayTestBatch(starts.tolist(), ends.tolist(), collisionFilterMask=sc.OBJECT_GROUP,
                             physicsClientId=self.scene.client)
        hits = ends.copy()
        dist = np.full(len(starts), length)
        for i, r in enumerate(res):
            if r[0] == self.scene.obj:
                hits[i] = r[3]
                dist[i] = r[2] * length
        return hits, dist

    def contacts(self) -> list[dict[str, Any]]:
        return sc.contacts(self.scene)

    def deepest_penetration(self) -> float:
        return sc.deepest_penetration(self.scene)

    def touching(self) -> bool:
        return sc.object_gripper_touching(self.scene)

    def render_camera(self, view: np.ndarray, proj: np.ndarray, width: int, height: int,
                      near: float, far: float) -> tuple[np.ndarray, np.ndarray]:
        """TinyRenderer on the CPU (no GPU or display): rgb (H, W, 3) uint8 and z-depth
        (H, W) float32 metres from the z-buffer (curate.sim.camera.zbuffer_to_depth)."""
        from curate.sim.camera import gl_list, zbuffer_to_depth

        p = import_pybullet()
        _, _, rgba, zbuf, _ = p.getCameraImage(
            width, height, gl_list(view), gl_list(proj), renderer=p.ER_TINY_RENDERER, shadow=0,
            flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=self.scene.client)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3].copy()
        depth = zbuffer_to_depth(np.asarray(zbuf, dtype=np.float64).reshape(height, width), near, far)
        return rgb, depth

    def reach_gap(self) -> float:
        """The gripper's lowest point above the highest the object can still reach (m)."""
        return sc.reach_gap(self.scene)

    def close(self) -> None:
        if self.client is not None:
            sc.disconnect(self.client)
            self.client = None
            self.scene = None
