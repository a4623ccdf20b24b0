"""Load an arm's model from a URDF (a file, or the text robot_state_publisher latches on /robot_description)
or an MJCF file, the way the camera sees it, and pose it from joint states (forward kinematics).

MuJoCo compiles the model; nothing here simulates dynamics. What a URDF needs before MuJoCo takes it:
- mesh URIs resolved: `package://PKG/rel` against a package search path (folders holding PKG/ as a
  sub-folder: the `package_path` argument, then $AMENT_PREFIX_PATH's share/ folders, then $ROS_PACKAGE_PATH),
  `file://` and absolute paths as they are, relative paths against the URDF's folder; a mesh that cannot be
  found is one error naming it and where it was looked for;
- what the camera sees: a link's <visual> elements (MuJoCo would also keep its <collision> geometry, which is
  usually a coarser, larger hull); collisions stand in only for links without a usable visual;
- mimic joints (a gripper's second finger), which MuJoCo's URDF import ignores: they follow their leader here.
"""
from __future__ import annotations

import logging
import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import unquote, urlparse

import numpy as np

log = logging.getLogger(__name__)

MESH_FORMATS = ('.stl', '.obj', '.msh')     # what MuJoCo loads (COLLADA .dae and others it cannot)
MAX_DESCRIPTION_BYTES = 16 * 1024 * 1024     # a robot description larger than this is refused, not parsed


class RobotModelError(ValueError):
    """The robot model, its meshes, the joint map or the camera pose cannot be used (one clear reason)."""


@dataclass(frozen=True)
class Mimic:
    leader: str
    multiplier: float = 1.0
    offset: float = 0.0


def package_search_path(extra: Iterable[str | Path] = ()) -> list[Path]:
    """Folders that hold ROS packages as sub-folders, in lookup order."""
    dirs = [Path(p) for p in extra if str(p)]
    for prefix in filter(None, os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep)):
        dirs.append(Path(prefix) / 'share')
    dirs += [Path(p) for p in filter(None, os.environ.get('ROS_PACKAGE_PATH', '').split(os.pathsep))]
    return dirs


def resolve_uri(uri: str, base_dir: Path | None, search: Sequence[Path], mesh_dir: Path | None = None) -> Path:
    """A URDF mesh filename -> an existing file, or RobotModelError saying where it was looked for."""
    tried: list[Path] = []
    parsed = urlparse(uri)
    if parsed.scheme == 'package':
        rel = Path(unquote(parsed.path).lstrip('/'))
        tried = [d / parsed.netloc / rel for d in search]
    elif parsed.scheme == 'file':
        tried = [Path(unquote(parsed.path))]
    elif parsed.scheme in ('', ) or re.fullmatch(r'[A-Za-z]', parsed.scheme):   # a path (or C:\ on Windows)
        p = Path(uri)
        tried = [p] if p.is_absolute() else ([base_dir / p] if base_dir else []) + [Path.cwd() / p]
    else:
        raise RobotModelError(f'mesh {uri!r}: URI scheme {parsed.scheme!r} is not supported (package://, file:// '
                              'or a path)')
    if mesh_dir is not None:   # the override folder: the file's name looked up there
        tried.insert(0, mesh_dir / Path(unquote(parsed.path or uri)).name)
    for p in tried:
        if p.is_file():
            return p.resolve()
    where = ', '.join(str(p) for p in tried[:6]) or 'nowhere: no package search path (set package_path, ' \
                                                     'AMENT_PREFIX_PATH or ROS_PACKAGE_PATH)'
    raise RobotModelError(f'mesh {uri!r} not found (looked for {where})')


GEOMETRY = ('visual', 'collision')


def _prepare_urdf(root: ET.Element, base_dir: Path | None, search: Sequence[Path], mesh_dir: Path | None,
                  geometry: str = 'visual') -> tuple[str, dict[str, Mimic]]:
    """Rewrite a parsed URDF for MuJoCo (see the module docstring); returns the XML text and the mimic joints.
    geometry 'collision': each link's collision geometry instead of its visuals (lighter meshes, or a
    description package installed without its visual meshes)."""
    if geometry not in GEOMETRY:
        raise RobotModelError(f'geometry must be one of {GEOMETRY}, got {geometry!r}')
    if root.tag != 'robot':
        raise RobotModelError(f'not a URDF: the root element is <{root.tag}>, expected <robot>')
    links = root.findall('link')
    if not links:
        raise RobotModelError('the URDF has no <link>')
    for link in links:
        name = link.get('name') or '?'
        if geometry == 'collision' and link.findall('collision'):
            for vis in link.findall('visual'):
                link.remove(vis)
        usable, unreadable = [], []
        for vis in link.findall('visual'):
            mesh = vis.find('geometry/mesh')
            if mesh is not None and Path(urlparse(mesh.get('filename', '')).path).suffix.lower() not in MESH_FORMATS:
                unreadable.append(mesh.get('filename', ''))
                link.remove(vis)
                continue
            usable.append(vis)
        if unreadable and not usable:
            if not link.findall('collision'):
                raise RobotModelError(f'link {name}: mesh {unreadable[0]!r} is not a format MuJoCo reads '
                                      f'({", ".join(MESH_FORMATS)}) and the link has no collision geometry to stand '
                                      'in for it; convert it (e.g. to STL)')
            log.warning('link %s: visual mesh %s is not a format MuJoCo reads (%s): its collision geometry '
                        'stands in for it', name, unreadable[0], '/'.join(MESH_FORMATS))
        if usable:
            for col in link.findall('collision'):
                link.remove(col)
        for i, el in enumerate(link.findall('visual') + link.findall('collision')):
            el.set('name', f'{name}__{el.tag}{i}')     # unique names: MuJoCo warns about duplicates otherwise
            mesh = el.find('geometry/mesh')
            if mesh is None:
                continue
            uri = mesh.get('filename', '')
            if Path(urlparse(uri).path).suffix.lower() not in MESH_FORMATS:
                raise RobotModelError(f'link {name}: mesh {uri!r} is not a format MuJoCo reads '
                                      f'({", ".join(MESH_FORMATS)}); convert it (e.g. to STL)')
            mesh.set('filename', str(resolve_uri(uri, base_dir, search, mesh_dir)))
    mimic: dict[str, Mimic] = {}
    for joint in root.findall('joint'):
        m = joint.find('mimic')
        if m is not None and m.get('joint'):
            try:
                mimic[joint.get('name', '')] = Mimic(m.get('joint'), float(m.get('multiplier', 1.0)),
                                                     float(m.get('offset', 0.0)))
            except ValueError as exc:
                raise RobotModelError(f'joint {joint.get("name")}: bad <mimic>: {exc}') from exc
    for old in root.findall('mujoco'):
        root.remove(old)
    ext = ET.SubElement(root, 'mujoco')
    # kinematics only: bound masses so links without <inertial> still compile; keep every link a body
    ET.SubElement(ext, 'compiler', strippath='false', discardvisual='false', balanceinertia='true',
                  fusestatic='false', boundmass='1e-6', boundinertia='1e-9')
    return ET.tostring(root, encoding='unicode'), mimic


def _compile(text: str | None, path: Path | None, what: str):
    import mujoco

    try:
        if text is None:
            return mujoco.MjModel.from_xml_path(str(path))
        return mujoco.MjModel.from_xml_string(text)
    except ValueError as exc:        # MuJoCo reports every compile error as ValueError
        msg = str(exc).strip().splitlines()
        raise RobotModelError(f'cannot compile {what}: {" ".join(msg)[:500]}') from exc


class RobotModel:
    """A compiled arm model and one pose of it. `set_joints` from JointState names / positions, then
    `link_pose` (forward kinematics) or the mask renderer (robot.mask) read the posed bodies."""

    def __init__(self, model, mimic: Mapping[str, Mimic] | None = None, joint_map: Mapping[str, str] | None = None,
                 what: str = 'robot model', root_link: str = ''):
        import mujoco

        self.mj, self.model, self.what = mujoco, model, what
        self.data = mujoco.MjData(model)
        m = model
        joints = {m.joint(i).name: i for i in range(m.njnt)
                  if m.jnt_type[i] in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)}
        self.mimic = {k: v for k, v in (mimic or {}).items() if k in joints and v.leader in joints}
        jmap = dict(joint_map or {})
        missing = sorted(set(jmap.values()) - set(joints))
        if missing:
            raise RobotModelError(f'joint map names model joints that do not exist: {missing} '
                                  f'(model joints: {", ".join(joints) or "none"})')
        self.qpos_of = {src: int(m.jnt_qposadr[joints[dst]]) for src, dst in jmap.items()}
        for name, j in joints.items():       # unmapped model joints match state names equal to theirs
            self.qpos_of.setdefault(name, int(m.jnt_qposadr[j]))
        self._adr = {name: int(m.jnt_qposadr[j]) for name, j in joints.items()}
        self._model_name = {src: dst for src, dst in jmap.items()}
        self.joint_names = list(joints)              # the model's movable joints
        self.driven_joints = [j for j in joints if j not in self.mimic]   # those a JointState must give
        self.root_link = root_link or 'world'     # MJCF: the world frame; URDF: its root link
        mujoco.mj_kinematics(m, self.data)

    # -- construction ----------------------------------------------------------------------------------------
    @classmethod
    def from_file(cls, path: str | Path, mesh_dir: str | Path | None = None, package_path: Iterable = (),
                  joint_map: Mapping[str, str] | None = None, geometry: str = 'visual') -> RobotModel:
        """A URDF or MJCF file. For a URDF, package:// is also looked up beside the file and up to two folders
        above it (a description package's urdf/ folder, or a package:// URI that names a sub-folder)."""
        path = Path(path)
        if not path.is_file():
            raise RobotModelError(f'robot model {path} does not exist')
        if path.stat().st_size > MAX_DESCRIPTION_BYTES:
            raise RobotModelError(f'robot model {path} is larger than {MAX_DESCRIPTION_BYTES >> 20} MiB')
        if path.suffix.lower() != '.urdf':
            return cls(_compile(None, path, str(path)), None, joint_map, str(path))
        meshes = Path(mesh_dir) if mesh_dir else next(
            (d for d in (path.parent / 'meshes', path.parent.parent / 'meshes') if d.is_dir()), None)
        here = path.resolve().parent
        return cls.from_urdf(path.read_text(errors='replace'), base_dir=path.parent, mesh_dir=meshes,
                             package_path=[*package_path, here, here.parent, here.parent.parent],
                             joint_map=joint_map, what=str(path), geometry=geometry)

    @classmethod
    def from_urdf(cls, text: str, base_dir: str | Path | None = None, mesh_dir: str | Path | None = None,
                  package_path: Iterable = (), joint_map: Mapping[str, str] | None = None,
                  what: str = 'the URDF', geometry: str = 'visual') -> RobotModel:
        if len(text.encode()) > MAX_DESCRIPTION_BYTES:
            raise RobotModelError(f'{what} is larger than {MAX_DESCRIPTION_BYTES >> 20} MiB')
        try:
            root = ET.fromstring(text)
        except ET.ParseError as exc:
            raise RobotModelError(f'{what} is not valid XML: {exc}') from exc
        xml, mimic = _prepare_urdf(root, Path(base_dir) if base_dir else None, package_search_path(package_path),
                                   Path(mesh_dir) if mesh_dir else None, geometry)
        return cls(_compile(xml, None, what), mimic, joint_map, what, _urdf_root_link(root))

    # -- posing ----------------------------------------------------------------------------------------------
    def missing_joints(self, names: Iterable[str]) -> list[str]:
        """Driven model joints that a JointState with these names would leave unset."""
        given = {self._model_name.get(n, n) for n in names}
        return [j for j in self.driven_joints if j not in given]

    def set_joints(self, names: Iterable[str], positions: Iterable[float]) -> int:
        """Set the joints named in a JointState (unknown names are ignored, mimic joints follow their leader);
        returns how many were set."""
        n = 0
        for name, value in zip(names, positions):
            adr = self.qpos_of.get(name)
            if adr is not None and np.isfinite(value):
                self.data.qpos[adr] = float(value)
                n += 1
        for joint, mm in self.mimic.items():
            self.data.qpos[self._adr[joint]] = mm.multiplier * self.data.qpos[self._adr[mm.leader]] + mm.offset
        self.mj.mj_kinematics(self.model, self.data)
        return n

    def body_names(self) -> list[str]:
        return [self.model.body(i).name for i in range(self.model.nbody)]

    def link_pose(self, link: str) -> np.ndarray:
        """(7,) x, y, z, qx, qy, qz, qw of a link (body) in the model's root frame, at the current joints."""
        names = self.body_names()
        if link not in names:
            raise RobotModelError(f'link {link!r} is not in {self.what} (links: {", ".join(n for n in names if n)})')
        b = names.index(link)
        q = self.data.xquat[b]                      # MuJoCo: w, x, y, z
        return np.r_[self.data.xpos[b], q[1:], q[:1]].astype(np.float64)


def _urdf_root_link(root: ET.Element) -> str:
    children = {j.find('child').get('link') for j in root.findall('joint') if j.find('child') is not None}
    roots = [lk.get('name') for lk in root.findall('link') if lk.get('name') not in children]
    if len(roots) != 1:
        raise RobotModelError(f'the URDF must have one root link, found {len(roots)}: {roots[:5]}')
    return roots[0]


def parse_joint_map(text: str) -> dict[str, str]:
    """'msg_name:model_joint, ...' -> {JointState name: model joint}; '' = the names are the model's."""
    out = {}
    for item in filter(None, (s.strip() for s in re.split(r'[,\s]+', text.strip()))):
        src, sep, dst = item.partition(':')
        if not sep or not src or not dst:
            raise RobotModelError(f'joint map: expected "state_name:model_joint" items, got {item!r}')
        out[src] = dst
    return out
