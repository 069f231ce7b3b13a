"""CMU ASF/AMC import (the CMU database's own format), retargeted onto our body.

An ASF file defines a skeleton: per bone a rest direction and length in global axes, an `axis`
(the orientation of the bone's rotation frame at rest, as Euler angles and their order) and its
degrees of freedom; the hierarchy links bones start-to-end. An AMC file lists, per frame, the dof
values of every moving bone and the root's translation and rotation.

Conventions, as in the Acclaim definition and dm_control's CMU converter (`parse_amc.py`):
- rotations listed in an order (`axis ... XYZ`, `dof rx ry rz`, root `order ... RX RY RZ`) turn a
  vector about fixed axes in that order, so `dof rx ry rz` is the matrix Rz @ Ry @ Rx;
- a bone turns about its start by C @ M @ C^T in its parent's frame (C from `axis`, M from the dofs),
  and its end moves its children's starts;
- lengths and root translations are in the unit `:units length L` defines: 1/L inches (CMU files
  say L = 0.45, so one unit is 0.0254 / 0.45 = 0.056444 m, dm_control's factor);
- the CMU world is y up; ours is z up (`kinematic_tree.Y_UP_TO_Z_UP`). CMU captures at 120 fps,
  which AMC files do not record.

Keypoints are bone starts: hip = start of the femur, knee = start of the tibia, and so on
(`KEYPOINT_BONES`). The writers (`write_asf`, `write_amc`, and `skeleton_from_body` /
`amc_values_from_qpos` for our own body, in `comic.mocap.asf_amc_writer`) exist so the reader can be
tested on files of known motion.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from comic.body import Body
from comic.errors import ClipError
from comic.mocap.cleanup import Cleanup, rest_pose_frames
from comic.mocap.clip import FRAME_TIME, Clip, Source
from comic.mocap.kinematic_tree import (
    JointTree,
    forward_kinematics,
    parse_floats,
    resolve_keypoints,
    rotation_product,
    to_source_motion,
)
from comic.mocap.limits import (
    ANGLE_LIMIT_DEG,
    POSITION_LIMIT_M,
    check_frame_count,
    check_values,
    fps_problem,
)
from comic.mocap.source import SourceMotion

CMU_FPS = 120.0
"""Capture rate of the CMU database (AMC files do not store one)."""

INCH = 0.0254

KEYPOINT_BONES: dict[str, tuple[str, ...]] = {
    "pelvis": ("root",),
    "chest": ("upperneck", "lowerneck", "thorax"),
    "head": ("head",),
    "lhip": ("lfemur",),
    "rhip": ("rfemur",),
    "lknee": ("ltibia",),
    "rknee": ("rtibia",),
    "lankle": ("lfoot",),
    "rankle": ("rfoot",),
    "ltoe": ("ltoes",),
    "rtoe": ("rtoes",),
    "lshoulder": ("lhumerus",),
    "rshoulder": ("rhumerus",),
    "lelbow": ("lradius",),
    "relbow": ("rradius",),
    "lwrist": ("lwrist", "lhand"),
    "rwrist": ("rwrist", "rhand"),
}
"""Keypoint -> CMU bones whose start it is, first present wins (the CMU skeleton's bone names).
'chest' is the top of the spine at shoulder height, where the CMU upper neck starts; 'head' is taken
at the middle of the head bone (see `kinematic_tree.to_source_motion`)."""

ROTATION_DOFS = ("rx", "ry", "rz")
ROOT_DOFS = ("tx", "ty", "tz", "rx", "ry", "rz")


@dataclass(frozen=True, eq=False)
class Bone:
    """One bone of an ASF skeleton; vectors in the skeleton's global (y-up) axes."""

    name: str
    parent: str
    """Parent bone name, 'root' for the root's children."""
    direction: np.ndarray
    """[3] unit direction from start to end at rest (zero for a zero-length bone)."""
    length: float
    """File length units."""
    axis: np.ndarray
    """[3] Euler angles (radians) of the bone's rotation frame at rest, in `axis_order`."""
    axis_order: str = "XYZ"
    dofs: tuple[str, ...] = ()
    """Rotational dofs in file order, each 'rx', 'ry' or 'rz'."""
    limits: tuple[tuple[float, float], ...] = ()
    """Per dof (low, high) radians; informative only, never applied."""

    @property
    def vector(self) -> np.ndarray:
        """[3] start-to-end at rest, file units."""
        return self.direction * self.length

    @property
    def axis_rotation(self) -> np.ndarray:
        """[3, 3] C: the bone's rotation frame at rest in global axes."""
        return acclaim_rotation(self.axis_order.lower(), self.axis)


@dataclass(frozen=True, eq=False)
class Skeleton:
    """An ASF skeleton. Bones are ordered parents before children."""

    name: str
    path: str
    """Where it was read from (for error messages)."""
    bones: tuple[Bone, ...]
    units_length: float = 0.45
    """The file's `:units length` (CMU: 0.45, i.e. one unit is 1/0.45 inch)."""
    units_mass: float = 1.0
    angle_unit: str = "deg"
    """'deg' or 'rad': unit of axis and limit angles, and of AMC values without a header."""
    root_order: tuple[str, ...] = ROOT_DOFS
    root_axis: str = "XYZ"
    root_position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """[3] preset root translation, file units."""
    root_orientation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """[3] preset root rotation, radians, Euler in `root_axis` order."""
    unit: float | None = None
    """Metres per file unit; None = CMU convention, 0.0254 / `units_length`."""

    @property
    def metres_per_unit(self) -> float:
        return self.unit if self.unit is not None else INCH / self.units_length

    @property
    def bone_names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.bones)

    def bone(self, name: str) -> Bone:
        for b in self.bones:
            if b.name == name:
                return b
        raise KeyError(name)


def acclaim_rotation(order: Sequence[str], angles: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotation of Euler angles [..., k] turning about fixed axes in `order` (k of 'xyz').

    The first axis listed acts first on a vector, so ('x', 'y', 'z') gives Rz @ Ry @ Rx.
    """
    angles = np.asarray(angles, dtype=np.float64)
    return rotation_product("".join(order)[::-1], angles[..., ::-1])


# --- reading -----------------------------------------------------------------------------------


def _lines(path: Path) -> list[tuple[int, list[str]]]:
    """Non-empty lines of a text file as (line number, tokens); '#' comments, commas and
    parentheses count as white space (the Acclaim definition)."""
    if not path.is_file():
        raise ClipError(path, "no such file")
    try:
        text = path.read_bytes().removeprefix(b"\xef\xbb\xbf").decode("latin-1")  # a UTF-8 BOM
    except OSError as e:
        raise ClipError(path, f"cannot read file ({e})") from None
    out = []
    for n, line in enumerate(text.splitlines(), start=1):
        tokens = line.split("#", 1)[0].replace(",", " ").replace("(", " ").replace(")", " ").split()
        if tokens:
            out.append((n, tokens))
    return out


def _floats(tokens: Sequence[str], n: int | None, path: Path, line: int, what: str) -> np.ndarray:
    return parse_floats(tokens, path, f"line {line}: {what}", n)


def _sections(path: Path) -> dict[str, tuple[list[str], list[tuple[int, list[str]]]]]:
    """':keyword args' -> (args, following lines up to the next keyword)."""
    sections: dict[str, tuple[list[str], list[tuple[int, list[str]]]]] = {}
    current = None
    for n, tokens in _lines(path):
        if tokens[0].startswith(":"):
            current = tokens[0][1:].lower()
            sections[current] = (tokens[1:], [])
        elif current is None:
            raise ClipError(path, f"line {n}: data before the first ':' keyword; not an ASF file?")
        else:
            sections[current][1].append((n, tokens))
    for required in ("root", "bonedata", "hierarchy"):
        if required not in sections:
            raise ClipError(path, f"no :{required} section (not an ASF file, or truncated)")
    return sections


def read_asf(path: str | Path, unit: float | None = None) -> Skeleton:
    """Parse an ASF skeleton file.

    `unit` overrides the metres per file length unit (default: 0.0254 / `:units length`, the CMU
    convention). Any problem raises `ClipError` naming the file (and line) and what is wrong.
    """
    path = Path(path)
    sections = _sections(path)
    sizes = {"mass": 1.0, "length": 1.0}
    angle = "deg"
    for n, tokens in sections.get("units", ([], []))[1]:
        key = tokens[0].lower()
        if key == "angle" and len(tokens) == 2 and tokens[1].lower() in ("deg", "rad"):
            angle = tokens[1].lower()
        elif key in sizes:
            sizes[key] = float(_floats(tokens[1:], 1, path, n, key)[0])
        else:
            raise ClipError(path, f"line {n}: unknown units entry {' '.join(tokens)}")
    if not sizes["length"] > 0:
        raise ClipError(path, f":units length must be positive, got {sizes['length']}")
    to_rad = np.pi / 180.0 if angle == "deg" else 1.0
    root = _parse_root(sections["root"][1], path, to_rad)
    blocks = _parse_bones(sections["bonedata"][1], path, to_rad)
    parents = _parse_hierarchy(sections["hierarchy"][1], path, set(blocks))
    bones = tuple(
        Bone(parent=parents[name], **blocks[name]) for name in _preorder(parents, blocks, path)
    )
    name_args = sections.get("name", ([], []))[0]
    return Skeleton(
        name=" ".join(name_args) or path.stem,
        path=str(path),
        bones=bones,
        units_length=sizes["length"],
        units_mass=sizes["mass"],
        angle_unit=angle,
        unit=unit,
        **root,
    )


def _parse_root(lines, path: Path, to_rad: float) -> dict:
    root: dict = {}
    for n, tokens in lines:
        key, args = tokens[0].lower(), tokens[1:]
        if key == "order":
            order = tuple(a.lower() for a in args)
            bad = [a for a in order if a not in ROOT_DOFS]
            if bad or not order or len(set(order)) != len(order):
                raise ClipError(path, f"line {n}: bad root order {' '.join(args)}")
            root["root_order"] = order
        elif key == "axis":
            root["root_axis"] = _axis_order(args[0] if len(args) == 1 else "", path, n)
        elif key == "position":
            root["root_position"] = _floats(args, 3, path, n, "root position")
        elif key == "orientation":
            root["root_orientation"] = _floats(args, 3, path, n, "root orientation") * to_rad
        else:
            raise ClipError(path, f"line {n}: unknown root entry {key!r}")
    if "root_order" not in root:
        raise ClipError(path, ":root has no order line")
    return root


def _axis_order(token: str, path: Path, line: int) -> str:
    if len(token) != 3 or set(token.upper()) != {"X", "Y", "Z"}:
        raise ClipError(
            path, f"line {line}: axis order must be a permutation of XYZ, got {token!r}"
        )
    return token.upper()


def _parse_bones(lines, path: Path, to_rad: float) -> dict[str, dict]:
    """Bone name -> Bone fields (all but parent), in file order."""
    blocks: dict[str, dict] = {}
    current: dict | None = None
    start = 0
    i = 0
    while i < len(lines):
        n, tokens = lines[i]
        key, args = tokens[0].lower(), tokens[1:]
        i += 1
        if key == "begin":
            if current is not None:
                raise ClipError(path, f"line {n}: 'begin' inside the bone opened at line {start}")
            current, start = {}, n
        elif key == "end":
            if current is None:
                raise ClipError(path, f"line {n}: 'end' without 'begin'")
            _finish_bone(current, blocks, path, start)
            current = None
        elif current is None:
            raise ClipError(path, f"line {n}: bone data outside begin/end")
        elif key == "name" and len(args) == 1:
            current["name"] = args[0]
        elif key == "direction":
            current["direction"] = _floats(args, 3, path, n, "direction")
        elif key == "length":
            current["length"] = float(_floats(args, 1, path, n, "length")[0])
        elif key == "axis":
            if len(args) != 4:
                raise ClipError(path, f"line {n}: axis needs 3 angles and an order")
            current["axis"] = _floats(args[:3], 3, path, n, "axis") * to_rad
            current["axis_order"] = _axis_order(args[3], path, n)
        elif key == "dof":
            dofs = tuple(a.lower() for a in args)
            bad = [d for d in dofs if d not in ROTATION_DOFS]
            if bad or len(set(dofs)) != len(dofs):
                raise ClipError(
                    path, f"line {n}: unsupported dofs {' '.join(args)} (rx ry rz only)"
                )
            current["dofs"] = dofs
        elif key == "limits":
            # Limits continue on the following lines: one (low high) pair per dof.
            numbers = list(args)
            while i < len(lines) and not lines[i][1][0].isalpha():
                numbers += lines[i][1]
                i += 1
            current["limits_raw"] = (numbers, n)
        elif key in ("id", "bodymass", "cofmass"):
            pass
        else:
            raise ClipError(path, f"line {n}: unknown bone entry {' '.join(tokens)}")
    if current is not None:
        raise ClipError(path, f"bone opened at line {start} has no 'end' (truncated file?)")
    if not blocks:
        raise ClipError(path, ":bonedata defines no bones")
    for b in blocks.values():
        numbers, n = b.pop("limits_raw", (None, 0))
        if numbers is not None:
            pairs = _floats_allow_inf(numbers, path, n).reshape(-1, 2) * to_rad
            if len(pairs) != len(b.get("dofs", ())):
                raise ClipError(path, f"line {n}: bone {b['name']!r} has {len(pairs)} limits")
            b["limits"] = tuple((float(lo), float(hi)) for lo, hi in pairs)
    return blocks


def _floats_allow_inf(tokens: Sequence[str], path: Path, line: int) -> np.ndarray:
    try:
        values = np.array([float(t) for t in tokens])
    except ValueError:
        raise ClipError(path, f"line {line}: limits are not all numbers") from None
    if len(values) % 2 or np.isnan(values).any():
        raise ClipError(path, f"line {line}: limits must be (low high) pairs of numbers")
    return values


def _finish_bone(b: dict, blocks: dict, path: Path, line: int) -> None:
    for required in ("name", "direction", "length"):
        if required not in b:
            raise ClipError(path, f"bone at line {line} has no {required}")
    if b["name"] in blocks or b["name"].lower() == "root":
        raise ClipError(path, f"line {line}: bone name {b['name']!r} used twice")
    norm = np.linalg.norm(b["direction"])
    if norm < 1e-12 and b["length"] != 0.0:
        raise ClipError(path, f"bone {b['name']!r} has a zero direction but length {b['length']}")
    b["direction"] = b["direction"] / norm if norm >= 1e-12 else np.zeros(3)
    b.setdefault("axis", np.zeros(3))
    blocks[b["name"]] = b


def _parse_hierarchy(lines, path: Path, names: set[str]) -> dict[str, str]:
    """Child bone -> parent bone ('root' for the root's children)."""
    parents: dict[str, str] = {}
    opened = closed = False
    for n, tokens in lines:
        if tokens[0].lower() == "begin":
            opened = True
        elif tokens[0].lower() == "end":
            closed = True
            break
        elif opened:
            parent, children = tokens[0], tokens[1:]
            for name in (parent, *children):
                if name != "root" and name not in names:
                    raise ClipError(path, f"line {n}: hierarchy names unknown bone {name!r}")
            for c in children:
                if c in parents:
                    raise ClipError(path, f"line {n}: bone {c!r} has two parents")
                parents[c] = parent
    if not (opened and closed):
        raise ClipError(path, ":hierarchy has no begin/end block (truncated file?)")
    orphans = sorted(names - set(parents))
    if orphans:
        raise ClipError(path, f"bones not in the hierarchy: {orphans}")
    return parents


def _preorder(parents: Mapping[str, str], blocks: Mapping[str, dict], path: Path) -> list[str]:
    """Bones reachable from the root, parents first: the file's order where it allows, else
    depth-first with siblings in file order."""
    children: dict[str, list[str]] = {}
    for name in blocks:  # file order
        children.setdefault(parents[name], []).append(name)
    order: list[str] = []
    stack = list(reversed(children.get("root", [])))
    while stack:
        name = stack.pop()
        order.append(name)
        stack.extend(reversed(children.get(name, [])))
    unreached = sorted(set(blocks) - set(order))
    if unreached:
        raise ClipError(path, f"bones not connected to the root (a cycle?): {unreached}")
    seen = {"root"}
    for name in blocks:
        if parents[name] not in seen:
            return order
        seen.add(name)
    return list(blocks)  # the file's own order already puts parents first: keep it


def parse_amc(path: str | Path, skeleton: Skeleton) -> dict[str, np.ndarray]:
    """Per-frame dof values of an AMC file for `skeleton`.

    Returns 'root' -> [T, len(root_order)] and each bone with dofs -> [T, len(dofs)], angles in
    radians (the file's ':DEGREES' / ':RADIANS' header, else the ASF's angle unit), translations in
    file units. Every frame must list every bone with dofs once, with one value per dof.
    """
    path = Path(path)
    dof_counts = {"root": len(skeleton.root_order)}
    dof_counts.update({b.name: len(b.dofs) for b in skeleton.bones})
    angle_unit = skeleton.angle_unit
    frames: list[dict[str, list[str]]] = []
    frame_lines: list[int] = []
    first = 1
    for n, tokens in _lines(path):
        head = tokens[0]
        if head.startswith(":"):
            if head.upper() in (":DEGREES", ":RADIANS"):
                angle_unit = "deg" if head.upper() == ":DEGREES" else "rad"
            continue
        if len(tokens) == 1 and head.isdigit():
            number = int(head)
            if frames and number != len(frames) + first:
                raise ClipError(
                    path, f"line {n}: frame number {number} after {len(frames) - 1 + first}"
                )
            if not frames:
                first = number
            check_frame_count(path, len(frames) + 1)
            frames.append({})
            frame_lines.append(n)
            continue
        if not frames:
            raise ClipError(path, f"line {n}: bone values before the first frame number")
        k = len(frames) - 1 + first
        if head not in dof_counts:
            raise ClipError(path, f"frame {k} (line {n}): unknown bone {head!r}")
        if head in frames[-1]:
            raise ClipError(path, f"frame {k} (line {n}): bone {head!r} listed twice")
        if len(tokens) - 1 != dof_counts[head]:
            raise ClipError(
                path,
                f"frame {k} (line {n}): bone {head!r} has {len(tokens) - 1} values, "
                f"expected {dof_counts[head]}",
            )
        frames[-1][head] = tokens[1:]
    if not frames:
        raise ClipError(path, "no frames (not an AMC file, or empty)")
    moving = [name for name, c in dof_counts.items() if c]
    values = {name: np.empty((len(frames), dof_counts[name])) for name in moving}
    for t, (frame, line) in enumerate(zip(frames, frame_lines, strict=True)):
        k = t + first
        missing = [name for name in moving if name not in frame]
        if missing:
            raise ClipError(
                path, f"frame {k} (line {line}) lacks bones {missing} (truncated file?)"
            )
        for name in moving:
            values[name][t] = _frame_values(frame[name], path, k, name)
    to_rad = np.pi / 180.0 if angle_unit == "deg" else 1.0
    rot_cols = [i for i, d in enumerate(skeleton.root_order) if d.startswith("r")]
    values["root"][:, rot_cols] *= to_rad
    for b in skeleton.bones:
        if b.dofs:
            values[b.name] *= to_rad
    return values


def _frame_values(tokens: Sequence[str], path: Path, frame: int, bone: str) -> np.ndarray:
    return parse_floats(tokens, path, f"frame {frame}: bone {bone!r}")


# --- forward kinematics ------------------------------------------------------------------------


def joint_tree(skeleton: Skeleton) -> JointTree:
    """The skeleton as a joint tree (file units): joint 0 the root, joint i+1 the start of bone i,
    then one joint '<bone>_end' at the end of each bone without children."""
    names = ["root", *skeleton.bone_names]
    parents = [-1] + [names.index(b.parent) for b in skeleton.bones]
    offsets = [np.asarray(skeleton.root_position, dtype=np.float64)]
    for b in skeleton.bones:
        # The root has no length: its children start where it is.
        offsets.append(np.zeros(3) if b.parent == "root" else skeleton.bone(b.parent).vector)
    has_child = {b.parent for b in skeleton.bones}
    for i, b in enumerate(skeleton.bones, start=1):
        if b.name not in has_child:
            names.append(f"{b.name}_end")
            parents.append(i)
            offsets.append(b.vector)
    return JointTree(tuple(names), np.array(parents), np.array(offsets))


def local_motion(
    skeleton: Skeleton, values: Mapping[str, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Root translation [T, 3] (file units) and local joint rotations [T, J, 3, 3] of `joint_tree`
    from AMC values as returned by `parse_amc` (bone ends do not turn: identity)."""
    root = np.asarray(values["root"], dtype=np.float64)
    n = root.shape[0]
    order = skeleton.root_order
    translation = np.zeros((n, 3))
    for i, d in enumerate(order):
        if d.startswith("t"):
            translation[:, "xyz".index(d[1])] = root[:, i]
    rot_idx = [i for i, d in enumerate(order) if d.startswith("r")]
    preset = acclaim_rotation(skeleton.root_axis.lower(), skeleton.root_orientation)
    n_joints = len(joint_tree(skeleton).names)
    rot = np.broadcast_to(np.eye(3), (n, n_joints, 3, 3)).copy()
    rot[:, 0] = acclaim_rotation([order[i][1] for i in rot_idx], root[:, rot_idx]) @ preset
    for j, b in enumerate(skeleton.bones, start=1):
        if b.dofs:
            c = b.axis_rotation
            m = acclaim_rotation([d[1] for d in b.dofs], values[b.name])
            rot[:, j] = c @ m @ c.T
    return translation, rot


def read_amc(
    path: str | Path,
    skeleton: Skeleton,
    fps: float = CMU_FPS,
    joint_map: Mapping[str, str] | None = None,
) -> SourceMotion:
    """The motion of an AMC file on `skeleton` as keypoints (z up, metres) and orientations.

    `fps`: the capture rate (CMU: 120). `joint_map`: keypoint -> bone name whose start it is; by
    default `KEYPOINT_BONES`.
    """
    path = Path(path)
    if fps_problem(fps):
        raise ClipError(path, f"fps {fps:g}: the capture rate {fps_problem(fps)}")
    values = parse_amc(path, skeleton)
    rest = _check_values(values, skeleton, path)
    tree = joint_tree(skeleton)
    translation, local = local_motion(skeleton, values)
    pos, rot = forward_kinematics(tree, translation, local)
    keypoints = resolve_keypoints(tree.names, joint_map, KEYPOINT_BONES, path, str.lower)
    source = Source("asf_amc", path.name, path.stem)
    unit = skeleton.metres_per_unit
    motion = to_source_motion(
        path.stem, 1.0 / fps, tree, pos, rot, keypoints, unit, "y", source, path
    )
    return dataclasses.replace(motion, rest_pose=rest)


def _check_values(values: Mapping[str, np.ndarray], skeleton: Skeleton, path: Path) -> np.ndarray:
    """Refuse AMC values far out of range (`limits.check_values`); the rest-pose frames [T]."""
    order = skeleton.root_order
    dofs = {"root": order, **{b.name: b.dofs for b in skeleton.bones if b.dofs}}
    names = [f"{bone} {d}" for bone, ds in dofs.items() for d in ds]
    flat = np.concatenate([values[bone] for bone in dofs], axis=1)
    is_rot = np.array([n.split()[1].startswith("r") for n in names])
    where = [n for n, r in zip(names, is_rot, strict=True) if not r]
    unit = skeleton.metres_per_unit
    check_values(path, flat[:, ~is_rot] * unit, where, POSITION_LIMIT_M, "m")
    angles = np.degrees(flat[:, is_rot])
    check_values(
        path,
        angles,
        [n for n, r in zip(names, is_rot, strict=True) if r],
        ANGLE_LIMIT_DEG,
        "degrees",
    )
    return rest_pose_frames(angles)


def import_asf_amc(
    asf_path: str | Path,
    amc_path: str | Path,
    body: Body,
    dt: float = FRAME_TIME,
    fps: float = CMU_FPS,
    repeat: int = 1,
    joint_map: Mapping[str, str] | None = None,
    cleanup: Cleanup | None = None,
) -> Clip:
    """Read an ASF/AMC pair and retarget it onto `body` at frame time `dt` (`cleanup`: see
    `cleanup.clean_source`)."""
    from comic.mocap.retarget import retarget

    motion = read_amc(amc_path, read_asf(asf_path), fps=fps, joint_map=joint_map)
    return retarget(motion, body, dt=dt, repeat=repeat, cleanup=cleanup)
