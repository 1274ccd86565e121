"""Surface points sampled once on robot links, stored in each link's local frame.

Choice of geometry: the *visual* geoms (MuJoCo geom group 1 in the robosuite models) are sampled and
the collision duplicates (group 0) are skipped. Visual meshes are the detailed shapes a camera sees,
so robot points line up with the robot's pixels in real and rendered images; each part is sampled once.
Mesh and box geoms are supported (the 2F-85 fingertips are boxes).

Sampling is area-weighted over all triangles of the chosen links together (uniform density on the
surface), with barycentric coordinates drawn uniformly; each point takes its triangle's unit normal
(outward for consistently wound meshes). The same Generator seed gives the same points.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from pointworld.geometry.se3 import quat_to_matrix
from pointworld.robots.assets import VISUAL_GROUP

# Box corners as (sign_x, sign_y, sign_z) bits and its 12 triangles, counter-clockwise seen from outside.
_BOX_CORNERS = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], dtype=np.float64) * 2 - 1
_BOX_FACES = np.array(
    [
        [0, 1, 3], [0, 3, 2],  # -x
        [4, 6, 7], [4, 7, 5],  # +x
        [0, 4, 5], [0, 5, 1],  # -y
        [2, 3, 7], [2, 7, 6],  # +y
        [0, 2, 6], [0, 6, 4],  # -z
        [1, 5, 7], [1, 7, 3],  # +z
    ],
    dtype=np.int64,
)  # fmt: skip


@dataclass(frozen=True)
class SurfaceSample:
    """Points fixed on robot links. points / normals: (R, 3) float64 in their link's frame;
    body: (R,) int64 MuJoCo body index of each point's link."""

    points: np.ndarray
    normals: np.ndarray
    body: np.ndarray

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])


def geom_triangles(model: mujoco.MjModel, geom: int) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of a mesh or box geom in its body's frame: vertices (V, 3) float64, faces (F, 3) int64."""
    gtype = int(model.geom_type[geom])
    if gtype == int(mujoco.mjtGeom.mjGEOM_MESH):
        mesh = int(model.geom_dataid[geom])
        v0, nv = int(model.mesh_vertadr[mesh]), int(model.mesh_vertnum[mesh])
        f0, nf = int(model.mesh_faceadr[mesh]), int(model.mesh_facenum[mesh])
        local = model.mesh_vert[v0 : v0 + nv].astype(np.float64)
        faces = model.mesh_face[f0 : f0 + nf].astype(np.int64)
    elif gtype == int(mujoco.mjtGeom.mjGEOM_BOX):
        local = _BOX_CORNERS * model.geom_size[geom]
        faces = _BOX_FACES
    else:
        raise ValueError(f"geom {model.geom(geom).name!r}: only mesh and box geoms can be sampled, got type {gtype}")
    rot = quat_to_matrix(model.geom_quat[geom])
    return local @ rot.T + model.geom_pos[geom], faces


def sample_triangles(
    vertices: np.ndarray, faces: np.ndarray, num_points: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-weighted uniform samples on a triangle mesh.

    vertices: (V, 3); faces: (F, 3) int -> points (num_points, 3), unit normals (num_points, 3),
    triangle index (num_points,) int64.
    """
    tri = vertices[faces]  # (F, 3 corners, 3)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # (F, 3)
    area2 = np.linalg.norm(cross, axis=-1)
    if area2.sum() <= 0:
        raise ValueError("faces: the mesh has zero total area")
    chosen = rng.choice(len(faces), size=num_points, p=area2 / area2.sum())
    # Uniform barycentric coordinates by the square-root trick.
    r1, r2 = rng.random(num_points), rng.random(num_points)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=-1)  # (num_points, 3)
    points = np.einsum("pc,pcd->pd", w, tri[chosen])
    normals = cross[chosen] / area2[chosen, None]
    return points, normals, chosen.astype(np.int64)


def link_geoms(model: mujoco.MjModel, body_names: list[str] | tuple[str, ...], group: int = VISUAL_GROUP) -> list[int]:
    """Mesh/box geoms of the named bodies in the given geom group, in model order."""
    bodies = {model.body(name).id for name in body_names}
    sampleable = (int(mujoco.mjtGeom.mjGEOM_MESH), int(mujoco.mjtGeom.mjGEOM_BOX))
    return [
        g
        for g in range(model.ngeom)
        if int(model.geom_bodyid[g]) in bodies
        and int(model.geom_group[g]) == group
        and int(model.geom_type[g]) in sampleable
    ]


def sample_link_surfaces(
    model: mujoco.MjModel,
    body_names: list[str] | tuple[str, ...],
    num_points: int,
    rng: np.random.Generator,
    group: int = VISUAL_GROUP,
) -> SurfaceSample:
    """Sample num_points on the union of the named links' visual surfaces, area-weighted, in link frames."""
    if num_points <= 0:
        raise ValueError(f"num_points: must be positive, got {num_points}")
    geoms = link_geoms(model, body_names, group)
    if not geoms:
        raise ValueError(f"body_names: no mesh or box geoms of group {group} on bodies {list(body_names)}")
    verts, faces, owner = [], [], []
    offset = 0
    for g in geoms:
        v, f = geom_triangles(model, g)
        verts.append(v)
        faces.append(f + offset)
        owner.append(np.full(len(f), int(model.geom_bodyid[g]), dtype=np.int64))
        offset += len(v)
    points, normals, tri = sample_triangles(np.concatenate(verts), np.concatenate(faces), num_points, rng)
    return SurfaceSample(points=points, normals=normals, body=np.concatenate(owner)[tri])
