"""Writing ASF/AMC files, and an ASF skeleton of our own CMU body.

`write_asf` and `write_amc` give back what `comic.mocap.asf_amc`'s readers read exactly;
`skeleton_from_body` and `amc_values_from_qpos` turn our body's motion into such files, so that the
reader can be tested on files of known motion.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from comic.body import Body
from comic.mocap.asf_amc import INCH, Bone, Skeleton
from comic.mocap.clip import atomic_write
from comic.mocap.kinematic_tree import Y_UP_TO_Z_UP, euler_angles
from comic.mocap.mirror import body_mirror


def _num(x: float) -> str:
    return repr(float(x))


def _nums(xs) -> str:
    return " ".join(_num(x) for x in np.asarray(xs, dtype=np.float64).ravel())


def write_asf(path: str | Path, skeleton: Skeleton) -> Path:
    """Write `skeleton` as an ASF file (atomically); `read_asf` gives it back exactly."""
    path = Path(path)
    deg = skeleton.angle_unit == "deg"
    to_file = 180.0 / np.pi if deg else 1.0
    lines = [
        "# written by comic", ":version 1.10", f":name {skeleton.name}", ":units",
        f"  mass {_num(skeleton.units_mass)}", f"  length {_num(skeleton.units_length)}",
        f"  angle {skeleton.angle_unit}", ":documentation", "  comic.mocap.asf_amc_writer.write_asf",
        ":root", f"   order {' '.join(d.upper() for d in skeleton.root_order)}",
        f"   axis {skeleton.root_axis}", f"   position {_nums(skeleton.root_position)}",
        f"   orientation {_nums(np.asarray(skeleton.root_orientation) * to_file)}", ":bonedata",
    ]  # fmt: skip
    for i, b in enumerate(skeleton.bones, start=1):
        lines += ["  begin", f"     id {i}", f"     name {b.name}"]
        lines += [f"     direction {_nums(b.direction)}", f"     length {_num(b.length)}"]
        lines.append(f"     axis {_nums(np.asarray(b.axis) * to_file)} {b.axis_order}")
        if b.dofs:
            lines.append(f"    dof {' '.join(b.dofs)}")
            limits = b.limits or tuple((-np.inf, np.inf) for _ in b.dofs)
            pairs = [f"({_num(lo * to_file)} {_num(hi * to_file)})" for lo, hi in limits]
            lines.append(f"    limits {pairs[0]}")
            lines += [f"           {p}" for p in pairs[1:]]
        lines.append("  end")
    children: dict[str, list[str]] = {}
    for b in skeleton.bones:
        children.setdefault(b.parent, []).append(b.name)
    lines += [":hierarchy", "  begin"]
    lines += [f"    {parent} {' '.join(kids)}" for parent, kids in children.items()]
    lines += ["  end", ""]
    text = "\n".join(lines)
    atomic_write(path, lambda f: f.write(text.encode()))
    return path


def write_amc(
    path: str | Path, skeleton: Skeleton, values: Mapping[str, np.ndarray], degrees: bool = True
) -> Path:
    """Write AMC frames (atomically) from values as `parse_amc` returns them (radians, file units).

    values: 'root' -> [T, len(root_order)], each bone with dofs -> [T, len(dofs)].
    """
    path = Path(path)
    to_file = 180.0 / np.pi if degrees else 1.0
    root = np.array(values["root"], dtype=np.float64)
    root[:, [i for i, d in enumerate(skeleton.root_order) if d.startswith("r")]] *= to_file
    rows = [("root", root)] + [
        (b.name, np.asarray(values[b.name], dtype=np.float64) * to_file)
        for b in skeleton.bones
        if b.dofs
    ]
    lines = ["# written by comic", ":FULLY-SPECIFIED", ":DEGREES" if degrees else ":RADIANS"]
    for t in range(root.shape[0]):
        lines.append(str(t + 1))
        lines += [f"{name} {_nums(v[t])}" for name, v in rows]
    lines.append("")
    text = "\n".join(lines)
    atomic_write(path, lambda f: f.write(text.encode()))
    return path


def skeleton_from_body(body: Body, units_length: float = 0.45) -> Skeleton:
    """An ASF skeleton of our CMU body: one bone per walker body, named as the body.

    Bone starts are the bodies' hinge anchors at rest, `axis` their rest frames, dofs their hinges.
    Where a body's children start at different points, the extra children hang from zero-dof
    connector bones ('<child>_link'), since ASF children must start at their parent's end.
    """
    m = body_mirror(body)
    unit = INCH / units_length
    bones: list[Bone] = []

    def add(name: str, parent: str, start: np.ndarray, end: np.ndarray, j: int | None) -> None:
        vec = (end - start) / unit
        length = float(np.linalg.norm(vec))
        direction = vec / length if length > 0 else np.zeros(3)
        axis = np.zeros(3) if j is None else euler_angles(m.rest_rot[j], "zyx")[::-1]
        dofs = () if j is None else tuple(d for d, _ in m.dofs[j])
        limits = () if j is None else m.limits[j]
        bones.append(Bone(name, parent, direction, length, axis, "XYZ", dofs, limits))

    # Each joint's parent bone and where that bone ends (for the root's children: the root).
    hang: dict[int, str] = {}
    for j, name in enumerate(m.names):
        kids = m.children(j)
        if j == 0:
            name, end = "root", m.rest_pos[0]
        else:
            end = m.rest_pos[kids[0]] if kids else m.tips[j]
            add(name, hang[j], m.rest_pos[j], end, j)
        for c in kids:
            if np.allclose(m.rest_pos[c], end, rtol=0, atol=1e-12):
                hang[c] = name
            else:
                hang[c] = f"{m.names[c]}_link"
                add(hang[c], name, end, m.rest_pos[c], None)
    # Bodies come parents first, and a link is added with its parent: the order is topological.
    return Skeleton(
        name=f"cmu_humanoid_{body.version}",
        path="<comic body>",
        bones=tuple(bones),
        units_length=units_length,
    )


def amc_values_from_qpos(body: Body, skeleton: Skeleton, qpos: np.ndarray) -> dict[str, np.ndarray]:
    """AMC values (radians, file units) of `skeleton_from_body(body)` for qpos [T, nq].

    Root: translation A^T p / unit and the Euler angles (order of `root_order`) of A^T q, A the
    y-up -> z-up map; bones: the hinge angles themselves.
    """
    import mujoco

    qpos = np.asarray(qpos, dtype=np.float64)
    m = body_mirror(body)
    n = qpos.shape[0]
    rot = np.empty((n, 3, 3))
    for t in range(n):
        mujoco.mju_quat2Mat(rot[t].reshape(9), qpos[t, 3:7] / np.linalg.norm(qpos[t, 3:7]))
    rot = Y_UP_TO_Z_UP.T @ rot
    trans = qpos[:, :3] @ Y_UP_TO_Z_UP / skeleton.metres_per_unit
    r_order = [d[1] for d in skeleton.root_order if d.startswith("r")]
    angles = dict(zip(r_order, euler_angles(rot, "".join(r_order)[::-1]).T[::-1], strict=True))
    root = np.stack(
        [
            trans[:, "xyz".index(d[1])] if d.startswith("t") else angles[d[1]]
            for d in skeleton.root_order
        ],
        axis=1,
    )
    values = {"root": root}
    for j, name in enumerate(m.names):
        if m.dofs[j]:
            values[name] = qpos[:, [adr for _, adr in m.dofs[j]]]
    return values
