"""URDF files as XML: checks that a file is a URDF robot, capsules written the URDF way, package folders and
meshes of a URDF, before and after Newton's importer reads it (``mgwarp.robot.Robot.from_file`` calls these).

Nothing here knows Newton or ``Robot``: the functions take a file or an ``xml.etree`` tree and raise
``UrdfError`` (``Robot.from_file`` turns it into ``RobotError`` with the same message).
"""

from __future__ import annotations

import re
from pathlib import Path
from xml.etree import ElementTree

import numpy as np


class UrdfError(ValueError):
    """A file that is not a URDF robot (or cannot be read)."""


#: Tolerances of ``fuse_urdf_capsules``: sphere centre off the cylinder's end-cap centre [m], radius mismatch [m]
CAPSULE_FUSE_ATOL = 1e-6


def fuse_urdf_capsules(root: ElementTree.Element) -> int:
    """Replace, in a URDF tree, each capsule written the URDF way by one ``<capsule>`` element; returns how many.

    URDF has no capsule: a capsule is written as a ``<cylinder radius="r" length="l">`` plus two
    ``<sphere radius="r">`` collisions of the same link centred on the cylinder's end caps (``±l/2`` along its
    axis). Such a triple becomes one collision, the cylinder's, with ``<capsule radius="r" height="l">`` (Newton's
    URDF dialect: ``height`` is the cylinder part), so that Newton builds one capsule shape (the same solid, one
    contact surface, skin without points inside the union). The sphere collisions are removed.
    """
    fused = 0
    for link in root.iter("link"):
        collisions = link.findall("collision")
        spheres = []
        for c in collisions:
            geo = c.find("geometry")
            kids = list(geo) if geo is not None else []
            if len(kids) == 1 and kids[0].tag == "sphere":
                spheres.append((c, float(kids[0].get("radius") or "1"), origin_transform(c)[0]))
        for c in collisions:
            geo = c.find("geometry")
            kids = list(geo) if geo is not None else []
            if len(kids) != 1 or kids[0].tag != "cylinder" or c.find("material") is not None:
                continue
            radius, length = float(kids[0].get("radius") or "1"), float(kids[0].get("length") or "1")
            centre, rotation = origin_transform(c)
            ends = [centre + rotation[:, 2] * (sign * length / 2) for sign in (1.0, -1.0)]
            caps = []
            for end in ends:
                match = next(
                    (
                        s
                        for s in spheres
                        if s not in caps
                        and abs(s[1] - radius) <= CAPSULE_FUSE_ATOL
                        and np.linalg.norm(s[2] - end) <= CAPSULE_FUSE_ATOL
                    ),
                    None,
                )
                if match is None:
                    break
                caps.append(match)
            if len(caps) != 2:
                continue
            cylinder = kids[0]
            geo.remove(cylinder)
            ElementTree.SubElement(
                geo, "capsule", radius=cylinder.get("radius") or "1", height=cylinder.get("length") or "1"
            )
            for cap in caps:
                link.remove(cap[0])
                spheres.remove(cap)
            fused += 1
    return fused


def origin_transform(element: ElementTree.Element) -> tuple[np.ndarray, np.ndarray]:
    """Position and rotation matrix of a URDF element's ``<origin xyz rpy>`` (fixed-axis roll, pitch, yaw)."""
    origin = element.find("origin")
    xyz = np.zeros(3) if origin is None else np.array([float(v) for v in (origin.get("xyz") or "0 0 0").split()])
    r, p, y = (0.0, 0.0, 0.0) if origin is None else (float(v) for v in (origin.get("rpy") or "0 0 0").split())
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return xyz, rz @ ry @ rx


def urdf_source(path: Path, importer_kwargs: dict, fuse: bool = True) -> tuple[str, dict]:
    """What to hand Newton's URDF importer, after checking that the file is a URDF robot: the file path, or, when
    ``fuse`` and ``fuse_urdf_capsules`` changed the tree, the changed XML text with relative mesh paths made
    absolute and the folder Newton searches beside a URDF file for ``package://`` URIs (three levels up) added to
    ``package_dirs``, so that meshes resolve as from the file."""
    try:
        root = ElementTree.parse(path).getroot()
    except ElementTree.ParseError as exc:
        raise UrdfError(f"{path}: not a URDF: the file is not well-formed XML ({exc})") from None
    except OSError as exc:
        raise UrdfError(f"{path}: cannot read robot file ({exc})") from None
    check_urdf_tree(path, root)
    if not fuse or not fuse_urdf_capsules(root):
        return str(path), importer_kwargs
    for mesh in root.iter("mesh"):
        name = mesh.get("filename")
        if name and "://" not in name and not name.lower().startswith("file:") and not Path(name).is_absolute():
            mesh.set("filename", str(path.parent / name))
    if any((mesh.get("filename") or "").startswith("package://") for mesh in root.iter("mesh")):
        beside = str(path.parents[2]) if len(path.parents) > 2 else str(path.anchor)
        dirs = [str(d) for d in importer_kwargs.get("package_dirs") or []]
        importer_kwargs = {**importer_kwargs, "package_dirs": dirs + ([beside] if beside not in dirs else [])}
    return ElementTree.tostring(root, encoding="unicode"), importer_kwargs


def check_urdf_tree(path: Path, root: ElementTree.Element) -> None:
    """Raise ``UrdfError`` for XML that is not a URDF robot: another root element, no link, or a joint naming a
    link that does not exist (Newton's importer fails on them with ``StopIteration`` or ``KeyError``)."""
    if root.tag != "robot":
        raise UrdfError(f"{path}: not a URDF: the root element is <{root.tag}>, expected <robot>")
    links = [link.get("name") for link in root.findall("link")]
    if not links:
        raise UrdfError(f"{path}: the URDF robot has no <link>")
    known = set(links)
    for joint in root.findall("joint"):
        for end in ("parent", "child"):
            el = joint.find(end)
            name = el.get("link") if el is not None else None
            if name not in known:
                raise UrdfError(
                    f"{path}: joint {joint.get('name')!r} names {end} link {name!r}, which the URDF does not define"
                    + ("" if el is not None else f" (no <{end}> element)")
                )


def enclosing_package_dirs(urdf: Path) -> list[str]:
    """For every ``package://NAME/`` the URDF names, the folder above an enclosing folder called NAME (a URDF inside
    its package tree finds its own meshes without ``ROS_PACKAGE_PATH``)."""
    try:
        names = set(re.findall(r"package://([^/\"']+)/", urdf.read_text(errors="replace")))
    except OSError:
        return []
    dirs = []
    for name in sorted(names):
        for folder in urdf.parents:
            if folder.name == name:
                dirs.append(str(folder.parent))
                break
    return dirs


def mesh_links(urdf: Path, files: list[str]) -> dict[str, list[tuple[str, str]]]:
    """For each of ``files`` (a URI as the URDF writes it, or a mesh path the importer looked for), the links whose
    ``<visual>`` / ``<collision>`` ``<mesh filename>`` names it, as ``(link, "visual" | "collision")``: the same
    string, the same resolved path, or failing both the same file name."""
    try:
        root = ElementTree.parse(urdf).getroot()
    except (OSError, ElementTree.ParseError):
        return {}
    meshes = []  # (link, kind, filename)
    for link in root.iter("link"):
        for kind in ("visual", "collision"):
            for element in link.findall(kind):
                for mesh in element.iter("mesh"):
                    meshes.append((link.get("name", "?"), kind, mesh.get("filename", "")))

    def same_file(name: str, f: str) -> bool:
        if name == f:
            return True
        if "://" in name or "://" in f or not name:
            return False
        return (urdf.parent / name).resolve() == Path(f).resolve()

    found: dict[str, list[tuple[str, str]]] = {}
    for f in files:
        hits = [(link, kind) for link, kind, name in meshes if same_file(name, f)]
        if not hits:
            hits = [(link, kind) for link, kind, name in meshes if name and Path(name).name == Path(f).name]
        if hits:
            found[f] = list(dict.fromkeys(hits))
    return found
