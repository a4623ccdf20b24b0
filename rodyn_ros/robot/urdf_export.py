"""A MuJoCo robot subtree -> a URDF and its STL meshes, laid out as a ROS description package.

The simulator's arm (metaworld's Sawyer, an MJCF) has no URDF; a real arm's recording carries one on
/robot_description. `rodyn sim --bag` writes this package beside its bags and the URDF text into them, so
the whole real-robot path (URDF from the bag, package:// meshes, joint states, /tf_static) is exercised.

Meshes are written from the *compiled* model: MuJoCo has already scaled them and moved each into its geom's
frame, so the geom's pose is the visual's origin. A link's frame is its body's frame moved onto the joint
axis (URDF joints turn about their child link's origin; MJCF joints may sit anywhere in the body).
"""
from __future__ import annotations

import struct
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..data.point_cloud import quat_xyzw_to_rotation
from .description import RobotModelError

VISIBLE_GROUPS = 3   # geoms in groups 0-2 are drawn by MuJoCo's renderer (3+: collision-only)


def _wxyz_to_matrix(q) -> np.ndarray:
    return quat_xyzw_to_rotation(np.r_[q[1:], q[:1]])


def matrix_to_rpy(r: np.ndarray) -> np.ndarray:
    """URDF's fixed-axis roll, pitch, yaw (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    pitch = np.arcsin(-np.clip(r[2, 0], -1.0, 1.0))
    if abs(r[2, 0]) < 1 - 1e-9:
        return np.array([np.arctan2(r[2, 1], r[2, 2]), pitch, np.arctan2(r[1, 0], r[0, 0])])
    return np.array([0.0, pitch, np.arctan2(-r[0, 1], r[1, 1])])    # gimbal lock: roll folded into yaw


def _origin(parent: ET.Element, pos, rot) -> None:
    ET.SubElement(parent, 'origin', xyz=' '.join(f'{v:.9g}' for v in pos),
                  rpy=' '.join(f'{v:.9g}' for v in matrix_to_rpy(rot)))


def write_stl(path: Path, vert: np.ndarray, face: np.ndarray) -> None:
    """Binary STL (normals left zero: readers recompute them)."""
    tri = np.asarray(vert, np.float32)[np.asarray(face, np.int64)]          # (F, 3, 3)
    rec = np.zeros(len(tri), np.dtype([('n', '<f4', 3), ('v', '<f4', (3, 3)), ('attr', '<u2')]))
    rec['v'] = tri
    with open(path, 'wb') as fh:
        fh.write(b'rodyn_ros urdf_export'.ljust(80, b' '))
        fh.write(struct.pack('<I', len(tri)))
        fh.write(rec.tobytes())


@dataclass(frozen=True)
class Link:
    """One exported link: its body, its parent's, and its frame's offset from the body frame (the joint axis)."""
    name: str
    parent: str          # '' for the root
    body: int
    parent_body: int     # -1 for the root
    shift: tuple         # link frame = body frame moved by this (body coordinates)
    joint: int           # MuJoCo joint id, -1 if fixed to its parent


def robot_links(model, root_body: str) -> list[Link]:
    """The subtree of `root_body`, parents before children."""
    m = model
    names = [m.body(i).name for i in range(m.nbody)]
    if root_body not in names:
        raise RobotModelError(f'root body {root_body!r} is not in the model')
    order = [names.index(root_body)]
    for b in order:
        order.extend(c for c in range(m.nbody) if c != b and m.body_parentid[c] == b)
    out, shift = [], {}
    for b in order:
        nj = int(m.body_jntnum[b])
        if nj > 1:
            raise RobotModelError(f'body {_name(m, b)} has {nj} joints: one per link is what a URDF can hold')
        j = int(m.body_jntadr[b]) if nj else -1
        shift[b] = tuple(float(v) for v in (m.jnt_pos[j] if j >= 0 else np.zeros(3)))
        root = b == order[0]
        out.append(Link(_name(m, b), '' if root else _name(m, int(m.body_parentid[b])), b,
                        -1 if root else int(m.body_parentid[b]), shift[b], j))
    return out


def _link_frame(data, link: Link) -> tuple[np.ndarray, np.ndarray]:
    rot = np.asarray(data.xmat[link.body], np.float64).reshape(3, 3)
    return np.asarray(data.xpos[link.body], np.float64) + rot @ np.asarray(link.shift), rot


def link_transforms(data, links: list[Link]) -> np.ndarray:
    """(n, 7) parent -> child transforms (x, y, z, qx, qy, qz, qw) of the links with a joint, at the current
    pose: what robot_state_publisher puts on /tf from the joint states."""
    from .tf_tree import matrix_to_quat
    frames = {lk.body: _link_frame(data, lk) for lk in links}
    rows = []
    for lk in links:
        if lk.joint < 0:
            continue
        (pp, pr), (cp, cr) = frames[lk.parent_body], frames[lk.body]
        rows.append(np.r_[pr.T @ (cp - pp), matrix_to_quat(pr.T @ cr)])
    return np.asarray(rows, np.float64).reshape(-1, 7)


@dataclass
class ExportedRobot:
    urdf: str                  # the URDF text (what /robot_description carries)
    package_dir: Path | None   # <out>/<package>: package.xml, urdf/, meshes/ (None: nothing written)
    root_link: str
    moving: list[Link]         # links with a revolute / prismatic joint to their parent (link_transforms' rows)
    joint_names: list[str]
    fixed: list[tuple]         # (parent, child, (7,) pose): the fixed joints robot_state_publisher puts on /tf_static


def _name(model, b: int) -> str:
    return model.body(b).name or f'body{b}'


def export_urdf(model, root_body: str, out_dir: str | Path | None, package: str = 'robot_description'
                ) -> ExportedRobot:
    """The subtree of `root_body` as a URDF whose meshes are `package://<package>/meshes/NAME.stl`; with
    `out_dir`, also write <out_dir>/<package>/{package.xml, urdf/robot.urdf, meshes/*.stl}."""
    import mujoco

    m = model
    links = robot_links(m, root_body)
    pkg = Path(out_dir) / package if out_dir is not None else None
    if pkg is not None:
        (pkg / 'meshes').mkdir(parents=True, exist_ok=True)
        (pkg / 'urdf').mkdir(exist_ok=True)
    robot = ET.Element('robot', name=package)
    shift = {lk.body: np.asarray(lk.shift) for lk in links}
    moving, joints, fixed = [], [], []
    written: dict[int, str] = {}
    for lk in links:
        b, j = lk.body, lk.joint
        link = ET.SubElement(robot, 'link', name=lk.name)
        mass = max(float(m.body_mass[b]), 1e-3)
        inertial = ET.SubElement(link, 'inertial')
        _origin(inertial, m.body_ipos[b] - shift[b], _wxyz_to_matrix(m.body_iquat[b]))
        ET.SubElement(inertial, 'mass', value=f'{mass:.9g}')
        ix, iy, iz = np.maximum(m.body_inertia[b], 1e-9)
        ET.SubElement(inertial, 'inertia', ixx=f'{ix:.9g}', iyy=f'{iy:.9g}', izz=f'{iz:.9g}', ixy='0', ixz='0',
                      iyz='0')
        for g in range(int(m.body_geomadr[b]), int(m.body_geomadr[b] + m.body_geomnum[b])):
            if m.geom_group[g] >= VISIBLE_GROUPS or m.geom_rgba[g, 3] <= 0:
                continue
            geometry = _geometry(m, g, pkg, package, written, mujoco)
            if geometry is None:
                continue
            vis = ET.SubElement(link, 'visual')
            _origin(vis, m.geom_pos[g] - shift[b], _wxyz_to_matrix(m.geom_quat[g]))
            vis.append(geometry)
            mat = ET.SubElement(vis, 'material', name=f'{lk.name}_{g}')
            ET.SubElement(mat, 'color', rgba=' '.join(f'{v:.4g}' for v in m.geom_rgba[g]))
        if lk.parent_body < 0:
            continue
        kind = 'fixed'
        if j >= 0:
            kind = {int(mujoco.mjtJoint.mjJNT_HINGE): 'revolute', int(mujoco.mjtJoint.mjJNT_SLIDE): 'prismatic'}.get(
                int(m.jnt_type[j]))
            if kind is None:
                raise RobotModelError(f'body {lk.name}: joint type {int(m.jnt_type[j])} has no URDF form')
        rot = _wxyz_to_matrix(m.body_quat[b])
        pos = m.body_pos[b] - shift[lk.parent_body] + rot @ shift[b]
        jname = m.joint(j).name if j >= 0 else f'{lk.parent}__to__{lk.name}'
        joint = ET.SubElement(robot, 'joint', name=jname, type=kind)
        ET.SubElement(joint, 'parent', link=lk.parent)
        ET.SubElement(joint, 'child', link=lk.name)
        _origin(joint, pos, rot)
        if j >= 0:
            ET.SubElement(joint, 'axis', xyz=' '.join(f'{v:.9g}' for v in m.jnt_axis[j]))
            lo, hi = (m.jnt_range[j] if m.jnt_limited[j] else (-np.pi, np.pi))
            ET.SubElement(joint, 'limit', lower=f'{lo:.9g}', upper=f'{hi:.9g}', effort='100', velocity='10')
            moving.append(lk)
            joints.append(jname)
        else:
            from .tf_tree import matrix_to_quat
            fixed.append((lk.parent, lk.name, np.r_[pos, matrix_to_quat(rot)]))
    ET.indent(robot)
    text = '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding='unicode') + '\n'
    if pkg is not None:
        (pkg / 'urdf' / 'robot.urdf').write_text(text)
        (pkg / 'package.xml').write_text(
            f'<?xml version="1.0"?>\n<package format="3">\n  <name>{package}</name>\n  <version>0.0.0</version>\n'
            f'  <description>Meshes and URDF of a simulated arm, written by rodyn sim</description>\n'
            f'  <maintainer email="nobody@example.com">rodyn_ros</maintainer>\n  <license>MIT</license>\n'
            f'</package>\n')
    return ExportedRobot(text, pkg, links[0].name, moving, joints, fixed)


def _mesh_element(geo: ET.Element, package: str, name: str) -> ET.Element:
    ET.SubElement(geo, 'mesh', filename=f'package://{package}/meshes/{name}')
    return geo


def _geometry(m, g: int, pkg: Path | None, package: str, written: dict[int, str], mujoco) -> ET.Element | None:
    t, size = int(m.geom_type[g]), m.geom_size[g]
    geo = ET.Element('geometry')
    if t == int(mujoco.mjtGeom.mjGEOM_BOX):
        ET.SubElement(geo, 'box', size=' '.join(f'{2 * v:.9g}' for v in size))
    elif t == int(mujoco.mjtGeom.mjGEOM_SPHERE):
        ET.SubElement(geo, 'sphere', radius=f'{size[0]:.9g}')
    elif t == int(mujoco.mjtGeom.mjGEOM_CYLINDER):
        ET.SubElement(geo, 'cylinder', radius=f'{size[0]:.9g}', length=f'{2 * size[1]:.9g}')
    elif t == int(mujoco.mjtGeom.mjGEOM_MESH):
        mid = int(m.geom_dataid[g])
        if mid not in written:
            name = (m.mesh(mid).name or f'mesh{mid}') + '.stl'
            written[mid] = name
            if pkg is not None:
                va, vn = int(m.mesh_vertadr[mid]), int(m.mesh_vertnum[mid])
                fa, fn = int(m.mesh_faceadr[mid]), int(m.mesh_facenum[mid])
                write_stl(pkg / 'meshes' / name, m.mesh_vert[va:va + vn], m.mesh_face[fa:fa + fn])
        return _mesh_element(geo, package, written[mid])
    else:
        return None     # capsules, ellipsoids, planes: none on the arms we export (a URDF has no capsule)
    return geo
