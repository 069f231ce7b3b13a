"""The viewer's geometry: each geom type as a mesh, posed from qpos, lies on MuJoCo's own surface."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from comic.viz.scene import geom_mesh, geom_poses, model_meshes, world_vertices

EVERY_TYPE = """
<mujoco>
  <asset>
    <mesh name="tet" vertex="0 0 0  0.3 0 0  0 0.2 0  0 0 0.25"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="4 3 0.1" pos="0.1 -0.2 0" euler="3 -2 5"/>
    <geom name="wall" type="box" size="0.3 0.5 1" pos="2 0 1" euler="0 0 30"/>
    <body name="b" pos="0 0 1">
      <freejoint/>
      <geom name="sphere" type="sphere" size="0.11" pos="0.1 0 0"/>
      <geom name="capsule" type="capsule" fromto="0 0 0  0.2 0.1 -0.3" size="0.05"/>
      <geom name="ellipsoid" type="ellipsoid" size="0.1 0.05 0.2" euler="10 20 30"/>
      <geom name="cylinder" type="cylinder" size="0.04 0.15" pos="0 0.3 0" euler="45 0 0"/>
      <geom name="box" type="box" size="0.1 0.2 0.05" pos="-0.3 0 0" euler="0 30 0"/>
      <body name="c" pos="0 0 -0.4">
        <joint type="hinge" axis="0 1 0"/>
        <geom name="mesh" type="mesh" mesh="tet" pos="0.05 0 0"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def _surface_distance(model, data, g, vertex_world, pos, mat):
    """Distance along a ray from outside through `vertex_world` toward the geom's centre to where
    MuJoCo's own ray test meets geom `g` (posed by MuJoCo at pos, mat): 0 when the vertex lies
    on MuJoCo's surface."""
    t = model.geom_type[g]
    # aimed a hair inside the vertex, so that a ray through a corner or edge cannot slip past it
    vertex_world = pos + (1 - 1e-7) * (vertex_world - pos)
    if t == mujoco.mjtGeom.mjGEOM_PLANE:  # from above, along the normal
        normal = mat.reshape(3, 3)[:, 2]
        start, direction = vertex_world + normal, -normal
    else:
        out = vertex_world - pos
        start, direction = pos + 3.0 * out, -out / np.linalg.norm(out)
    if t == mujoco.mjtGeom.mjGEOM_MESH:
        hit = mujoco.mj_rayMesh(model, data, g, start, direction)
    else:
        hit = mujoco.mju_rayGeom(pos, mat, model.geom_size[g], start, direction, t)
    assert hit >= 0, f"{model.geom(g).name}: the ray missed"
    return abs(hit - np.linalg.norm(vertex_world - start))


def test_every_geom_type_lies_on_mujocos_surface_at_mujocos_pose():
    """For each geom type, in poses a free and a hinge joint give it: every vertex of our mesh,
    placed at the pose `geom_poses` gives, is on the surface MuJoCo's ray test finds for the geom
    where mj_kinematics puts it."""
    model = mujoco.MjModel.from_xml_string(EVERY_TYPE)
    meshes = model_meshes(model)
    types = {mujoco.mjtGeom(int(model.geom_type[m.geom])).name for m in meshes}
    assert types == {
        f"mjGEOM_{t}" for t in "PLANE BOX SPHERE CAPSULE ELLIPSOID CYLINDER MESH".split()
    }
    rng = np.random.default_rng(0)
    qpos = np.tile(model.qpos0, (3, 1))
    qpos[:, :3] += rng.normal(size=(3, 3))
    quat = rng.normal(size=(3, 4))
    qpos[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    qpos[:, 7] = [0.0, 0.7, -1.2]
    pos, wxyz = geom_poses(model, qpos)
    data = mujoco.MjData(model)
    for t in range(len(qpos)):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(pos[t], data.geom_xpos)
        for m in meshes:
            verts = world_vertices(m, pos[t, m.geom], wxyz[t, m.geom])
            if m.name == "mesh":  # flat faces: their centres (a ray may slip past a sharp corner)
                verts = verts[m.faces].mean(axis=1)
            far = [
                _surface_distance(
                    model, data, m.geom, v, data.geom_xpos[m.geom], data.geom_xmat[m.geom]
                )
                for v in verts
            ]
            assert max(far) < 1e-5, f"{m.name}: a vertex {max(far):.2g} m off MuJoCo's surface"
    moving = {m.name: m.moving for m in meshes}
    assert moving == {n: n not in ("floor", "wall") for n in moving}


def test_meshes_cover_the_geoms_extent():
    """The meshes are not just on the surface but span it: a box's corners, a capsule's ends."""
    model = mujoco.MjModel.from_xml_string(EVERY_TYPE)
    box = geom_mesh(model, model.geom("box").id)
    np.testing.assert_allclose(np.abs(box.vertices).max(0), [0.1, 0.2, 0.05], rtol=1e-6)
    capsule = geom_mesh(model, model.geom("capsule").id)
    half = model.geom_size[model.geom("capsule").id][1]
    np.testing.assert_allclose(capsule.vertices[:, 2].max(), half + 0.05, rtol=1e-5)
    floor = geom_mesh(model, model.geom("floor").id)
    np.testing.assert_allclose(np.abs(floor.vertices).max(0), [4, 3, 0])


def test_the_walker_in_its_arena_converts_with_its_colours():
    """Our own model (body, floor, a box, a ball) converts geom for geom; the body is drawn in its
    material's colour, and only the floor and the box stand still."""
    from comic.sim.model import Arena, Ball, Box, build_model

    wm = build_model(arena=Arena(boxes=(Box((2, 0, 0.5), (0.5, 0.5, 0.5)),), ball=Ball()))
    meshes = model_meshes(wm.model)
    assert len(meshes) == wm.model.ngeom
    still = [m.name for m in meshes if not m.moving]
    assert still == ["groundplane", "box_0"]
    root = next(m for m in meshes if m.name.endswith("root_geom"))
    np.testing.assert_allclose(root.rgba, wm.model.mat_rgba[wm.model.geom_matid[root.geom]])


def test_bad_input_is_one_clear_error():
    model = mujoco.MjModel.from_xml_string(EVERY_TYPE)
    with pytest.raises(ValueError, match=r"qpos must be \[T, 8\]"):
        geom_poses(model, np.zeros((2, 7)))
    hfield = mujoco.MjModel.from_xml_string(
        '<mujoco><asset><hfield name="h" nrow="2" ncol="2" size="1 1 0.1 0.1"/></asset>'
        '<worldbody><geom type="hfield" hfield="h"/></worldbody></mujoco>'
    )
    with pytest.raises(ValueError, match="mjGEOM_HFIELD is not drawn"):
        geom_mesh(hfield, 0)
