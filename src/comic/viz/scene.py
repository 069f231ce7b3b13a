"""MuJoCo geoms as triangle meshes for the browser viewer (`comic view`), posed per frame.

Each geom of a model (sphere, capsule, ellipsoid, cylinder, box, plane, mesh) becomes one mesh in
the geom's own frame; `geom_poses` places it from recorded qpos by forward kinematics
(`mj_kinematics`), so the viewer shows exactly where MuJoCo puts each geom. Nothing is simulated
here: the poses are those the CPU simulation recorded.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

SPHERE_SUBDIVISIONS = 2
"""Icosphere refinement of spheres and ellipsoids (320 faces)."""
SECTIONS = 16
"""Segments around capsules and cylinders."""


@dataclass(frozen=True, eq=False)
class GeomMesh:
    """One geom as a triangle mesh in the geom's frame."""

    geom: int
    """Geom id in the model."""
    name: str
    vertices: np.ndarray
    """[V, 3] float32, in the geom's frame (geom_xpos, geom_xmat place it in the world)."""
    faces: np.ndarray
    """[F, 3] uint32 vertex indices, counter-clockwise seen from outside."""
    rgba: tuple[float, float, float, float]
    """The geom's colour (its material's where it has one)."""
    moving: bool
    """The geom moves with qpos (not welded to the world)."""


def geom_rgba(model: mujoco.MjModel, g: int) -> tuple[float, float, float, float]:
    """The colour MuJoCo draws geom `g` in: its material's rgba if it has a material."""
    mat = int(model.geom_matid[g])
    rgba = model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g]
    return tuple(float(c) for c in rgba)  # type: ignore[return-value]


def geom_mesh(model: mujoco.MjModel, g: int) -> GeomMesh:
    """Geom `g` of `model` as a triangle mesh; one clear error for geom types we do not draw."""
    import trimesh

    t = mujoco.mjtGeom(int(model.geom_type[g]))
    size = np.asarray(model.geom_size[g], np.float64)
    if t in (mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_ELLIPSOID):
        m = trimesh.creation.icosphere(SPHERE_SUBDIVISIONS, radius=1.0)
        scale = size if t == mujoco.mjtGeom.mjGEOM_ELLIPSOID else np.full(3, size[0])
        verts, faces = m.vertices * scale, m.faces
    elif t == mujoco.mjtGeom.mjGEOM_CAPSULE:  # radius size[0], half-length size[1] along z
        m = trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=[SECTIONS, SECTIONS])
        verts, faces = m.vertices, m.faces
    elif t == mujoco.mjtGeom.mjGEOM_CYLINDER:
        m = trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=SECTIONS)
        verts, faces = m.vertices, m.faces
    elif t == mujoco.mjtGeom.mjGEOM_BOX:  # half-sizes
        m = trimesh.creation.box(extents=2 * size)
        verts, faces = m.vertices, m.faces
    elif t == mujoco.mjtGeom.mjGEOM_PLANE:
        verts, faces = _plane(model, g)
    elif t == mujoco.mjtGeom.mjGEOM_MESH:
        mesh = int(model.geom_dataid[g])
        v0, nv = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        f0, nf = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
        verts, faces = model.mesh_vert[v0 : v0 + nv], model.mesh_face[f0 : f0 + nf]
    else:
        raise ValueError(f"geom {model.geom(g).name!r}: type {t.name} is not drawn by the viewer")
    moving = bool(model.body_weldid[model.geom_bodyid[g]] != 0)
    return GeomMesh(
        g, model.geom(g).name, np.asarray(verts, np.float32), np.asarray(faces, np.uint32),
        geom_rgba(model, g), moving,
    )  # fmt: skip


def _plane(model: mujoco.MjModel, g: int) -> tuple[np.ndarray, np.ndarray]:
    """A plane's rectangle (half-sizes size[0], size[1]; 0 draws MuJoCo's default 20 m), two
    triangles facing +z of the geom frame."""
    hx, hy = (float(s) if s > 0 else 10.0 for s in model.geom_size[g][:2])
    verts = np.array([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0]], np.float64)
    return verts, np.array([[0, 1, 2], [0, 2, 3]])


def model_meshes(model: mujoco.MjModel) -> list[GeomMesh]:
    """Every geom of `model` that MuJoCo shows by default (groups 0-2) as a mesh, in id order."""
    return [geom_mesh(model, g) for g in range(model.ngeom) if model.geom_group[g] <= 2]


def geom_poses(model: mujoco.MjModel, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World poses of every geom at each pose of `qpos` [T, nq], by `mj_kinematics`: positions
    [T, ngeom, 3] and orientations [T, ngeom, 4] (w, x, y, z)."""
    qpos = np.asarray(qpos, np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != model.nq:
        raise ValueError(f"qpos must be [T, {model.nq}], got {qpos.shape}")
    data = mujoco.MjData(model)
    pos = np.empty((len(qpos), model.ngeom, 3))
    wxyz = np.empty((len(qpos), model.ngeom, 4))
    for t, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        pos[t] = data.geom_xpos
        for g in range(model.ngeom):
            mujoco.mju_mat2Quat(wxyz[t, g], data.geom_xmat[g])
    return pos, wxyz


def world_vertices(mesh: GeomMesh, pos: np.ndarray, wxyz: np.ndarray) -> np.ndarray:
    """[V, 3] the mesh's vertices in the world for the geom pose (pos [3], wxyz [4])."""
    rot = np.empty(9)
    mujoco.mju_quat2Mat(rot, np.asarray(wxyz, np.float64))
    return mesh.vertices.astype(np.float64) @ rot.reshape(3, 3).T + pos
