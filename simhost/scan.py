"""2D LiDAR-like 360° scans by MuJoCo ray casting (one batched ``mj_multiRay`` per scan).

The rays are cast in a scene of their own: a MuJoCo model of only the geoms a scan can
see, posed from the world's data before each scan. ``mj_multiRay`` visits every geom of
the model it is given, and a world of legged robots is mostly legs it must skip; the
scene gives the same ranges, bit for bit.

The scan plane is horizontal (a levelled LiDAR) at the trunk centre height plus
``height_offset``. Rays see geom groups 0 (walls, boxes, cylinders, moving obstacles) and
1 (robot trunks); the floor (group 3), every robot's legs (group 2) and the scanning
robot's own trunk are not seen. Beam angles are in the body frame, counter-clockwise from
body +x, covering [-π, π). Ranges in m; beams with no return within ``range_max`` report
``range_max`` and ``hit`` False.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from simhost.mjcf import GROUP_OBSTACLE, GROUP_TRUNK

# Geom types the scan scene rebuilds: MJCF type name and how many size values it takes.
_PRIMITIVES = {
    mujoco.mjtGeom.mjGEOM_SPHERE: ("sphere", 1),
    mujoco.mjtGeom.mjGEOM_CAPSULE: ("capsule", 2),
    mujoco.mjtGeom.mjGEOM_ELLIPSOID: ("ellipsoid", 3),
    mujoco.mjtGeom.mjGEOM_CYLINDER: ("cylinder", 2),
    mujoco.mjtGeom.mjGEOM_BOX: ("box", 3),
}


@dataclass(frozen=True)
class ScanConfig:
    """``beams`` per revolution; ``range_max``/``range_min`` m; ``height_offset`` m above the
    trunk centre; ``noise_std`` m of Gaussian range noise (0: exact), drawn from ``seed`` and the
    scenario seed."""

    beams: int = 180
    range_max: float = 8.0
    range_min: float = 0.05
    height_offset: float = 0.0
    noise_std: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class Scan:
    """One scan: ``sim_time`` s, ``angles`` (B,) rad body frame, ``ranges`` (B,) m, ``hit`` (B,)."""

    sim_time: float
    angles: np.ndarray
    ranges: np.ndarray
    hit: np.ndarray
    range_max: float

    def points_body(self) -> np.ndarray:
        """(K,2) body-frame points (m) of the beams that hit something."""
        a, r = self.angles[self.hit], self.ranges[self.hit]
        return np.column_stack((r * np.cos(a), r * np.sin(a)))


class ScanScene:
    """The geoms of ``model`` in ``groups``, alone in a model of their own: each world
    geom in the scene's world body, the others one scene body per source body (so a
    robot's own trunk is excluded as in the source). ``pose`` copies their current world
    poses from the source data. None from ``build`` when a seen geom is not a primitive
    (a mesh, a height field, a plane): then rays go to the source model itself."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray, body_of: dict[int, int]):
        self.model, self.data = model, data
        self._geoms = geoms
        self._body_of = body_of

    @classmethod
    def build(cls, source: mujoco.MjModel, groups: np.ndarray) -> "ScanScene | None":
        geoms = np.flatnonzero(groups[np.clip(source.geom_group, 0, len(groups) - 1)] != 0)
        if any(int(source.geom_type[g]) not in _PRIMITIVES for g in geoms):
            return None
        # Scene body 0 (the world) holds the world's geoms, then one body per source body.
        by_body: dict[int, list[tuple[int, str]]] = {0: []}
        for g in geoms:
            name, n = _PRIMITIVES[int(source.geom_type[g])]
            size = " ".join(repr(float(v)) for v in source.geom_size[g][:n])
            xml = f'<geom type="{name}" size="{size}" group="0" contype="0" conaffinity="0"/>'
            by_body.setdefault(int(source.geom_bodyid[g]), []).append((int(g), xml))
        world = by_body.pop(0)
        xml = "".join(x for _, x in world) + "".join(
            f'<body name="b{b}">{"".join(x for _, x in members)}</body>' for b, members in by_body.items())
        model = mujoco.MjModel.from_xml_string(f"<mujoco><worldbody>{xml}</worldbody></mujoco>")
        order = np.array([g for members in (world, *by_body.values()) for g, _ in members], dtype=int)
        body_of = {b: k + 1 for k, b in enumerate(by_body)}
        return cls(model, mujoco.MjData(model), order, body_of)

    def pose(self, source: mujoco.MjData) -> None:
        self.data.geom_xpos[:] = source.geom_xpos[self._geoms]
        self.data.geom_xmat[:] = source.geom_xmat[self._geoms]

    def body(self, source_body: int) -> int:
        """The scene body of a source body (-1: it has no seen geom)."""
        return self._body_of.get(source_body, -1)


class Scanner:
    """Casts scans for the robots of one MuJoCo model."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, trunk_bodies: np.ndarray,
                 config: ScanConfig | None = None, world_seed: int = 0):
        self.cfg = config or ScanConfig()
        if self.cfg.beams < 1 or self.cfg.range_max <= 0:
            raise ValueError("scan needs beams ≥ 1 and range_max > 0")
        self.model, self.data = model, data
        self.trunk_bodies = np.asarray(trunk_bodies, dtype=int)
        n = self.cfg.beams
        self.angles = -np.pi + 2.0 * np.pi * np.arange(n) / n
        self._geomgroup = np.zeros(6, dtype=np.uint8)
        self._geomgroup[[GROUP_OBSTACLE, GROUP_TRUNK]] = 1
        self._geomid = np.zeros(n, dtype=np.int32)
        self._dist = np.zeros(n, dtype=np.float64)
        self._rng = np.random.default_rng((world_seed, self.cfg.seed))  # noise only
        self._scene = ScanScene.build(model, self._geomgroup)
        if self._scene is not None:  # the scene's geoms are all in its group 0
            self._scene_groups = np.zeros(6, dtype=np.uint8)
            self._scene_groups[0] = 1

    def scan(self, i: int, sim_time: float) -> Scan:
        """Scan of robot i (index in the world) at the current physics state."""
        cfg, d = self.cfg, self.data
        body = int(self.trunk_bodies[i])
        pos = d.xpos[body]
        rot = d.xmat[body].reshape(3, 3)
        yaw = np.arctan2(rot[1, 0], rot[0, 0])
        pnt = np.array([pos[0], pos[1], pos[2] + cfg.height_offset])
        world = self.angles + yaw
        vec = np.column_stack((np.cos(world), np.sin(world), np.zeros_like(world))).ravel()
        if self._scene is None:
            mujoco.mj_multiRay(self.model, d, pnt, vec, self._geomgroup, 1, body, self._geomid,
                               self._dist, None, cfg.beams, cfg.range_max)
        else:
            self._scene.pose(d)
            mujoco.mj_multiRay(self._scene.model, self._scene.data, pnt, vec, self._scene_groups, 1,
                               self._scene.body(body), self._geomid, self._dist, None, cfg.beams, cfg.range_max)
        dist = self._dist.copy()
        hit = (dist >= 0.0) & (dist <= cfg.range_max)
        if cfg.noise_std > 0.0:
            dist = dist + self._rng.normal(0.0, cfg.noise_std, dist.shape)
        ranges = np.where(hit, np.clip(dist, cfg.range_min, cfg.range_max), cfg.range_max)
        return Scan(sim_time=sim_time, angles=self.angles.copy(), ranges=ranges, hit=hit,
                    range_max=cfg.range_max)
