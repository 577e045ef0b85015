"""Fuse a URDF's capsule decompositions (cylinder + two end spheres) into PyBullet's native capsules.

URDF 1.0 has no capsule, so tools/make_mecanum_urdf.py writes each roller as the exact
decomposition. Loaded as is, PyBullet builds a three-child compound per roller; the fused native
btCapsuleShape is the same solid, steps 20-25 % faster and gives one contact per roller
instead of a cylinder edge and a sphere fighting (docs/sim.md has the measurement).
"""

from __future__ import annotations

import hashlib
import os
import stat
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

_TOL = 1e-8  # m and rad: the generator writes numbers to 1e-9


def _xyz(el: ET.Element | None) -> tuple[float, float, float]:
    if el is None:
        return (0.0, 0.0, 0.0)
    return tuple(float(v) for v in el.get("xyz", "0 0 0").split())  # type: ignore[return-value]


def _rpy(el: ET.Element | None) -> tuple[float, float, float]:
    if el is None:
        return (0.0, 0.0, 0.0)
    return tuple(float(v) for v in el.get("rpy", "0 0 0").split())  # type: ignore[return-value]


def _fuse_link(link: ET.Element) -> bool:
    """Replace [cylinder at identity, sphere at +L/2, sphere at -L/2] (equal radii) by one capsule."""
    cols = link.findall("collision")
    if len(cols) != 3:
        return False
    cyl = [c for c in cols if c.find("geometry/cylinder") is not None]
    sph = [c for c in cols if c.find("geometry/sphere") is not None]
    if len(cyl) != 1 or len(sph) != 2:
        return False
    body = cyl[0]
    g = body.find("geometry/cylinder")
    r, length = float(g.get("radius")), float(g.get("length"))
    origin = body.find("origin")
    if any(abs(v) > _TOL for v in _rpy(origin)):
        return False
    cx, cy, cz = _xyz(origin)
    for sphere in sph:
        x, y, _ = _xyz(sphere.find("origin"))
        same_radius = abs(float(sphere.find("geometry/sphere").get("radius")) - r) <= _TOL
        upright = all(abs(v) <= _TOL for v in _rpy(sphere.find("origin")))
        if not (same_radius and upright and abs(x - cx) <= _TOL and abs(y - cy) <= _TOL):
            return False
    ends = sorted(_xyz(sphere.find("origin"))[2] for sphere in sph)
    if abs(ends[0] - (cz - length / 2)) > _TOL or abs(ends[1] - (cz + length / 2)) > _TOL:
        return False
    for c in sph:
        link.remove(c)
    g.tag = "capsule"
    return True


def _anchor_meshes(root: ET.Element, base: Path) -> None:
    """Relative mesh filenames resolved against the source's directory: the copy lives elsewhere."""
    for mesh in root.iter("mesh"):
        name = mesh.get("filename", "")
        if name and "://" not in name and not Path(name).is_absolute():
            mesh.set("filename", str((base / name).resolve()))


def _private_cache() -> Path:
    """This user's directory in the temp directory, which nobody else can write: no other user can plant a copy."""
    uid = os.getuid() if hasattr(os, "getuid") else None
    d = Path(tempfile.gettempdir()) / ("csmc-sim" if uid is None else f"csmc-sim-{uid}")
    d.mkdir(mode=0o700, exist_ok=True)
    st = d.lstat()
    if uid is not None and (not stat.S_ISDIR(st.st_mode) or st.st_uid != uid or st.st_mode & 0o022):
        raise PermissionError(
            f"{d}: expected a directory of uid {uid} that only it can write, for the fused URDF copies; "
            "remove it, or set TMPDIR to a directory of your own"
        )
    return d


def pybullet_urdf(path: str | Path, cache_dir: str | Path | None = None) -> tuple[Path, int]:
    """A copy of the URDF for PyBullet with capsules fused; returns its path and how many were fused.

    The copy lives in cache_dir (by default this user's own directory in the temp directory)
    under a name derived from its content, so every backend of a process (and of later
    processes) reuses it, and a change to the source or to the fusing gives a new file. A copy
    whose bytes differ (a torn or edited file) is written again. Relative mesh filenames in the
    copy point back to the source's directory.
    """
    src = Path(path)
    root = ET.fromstring(src.read_bytes())
    fused = sum(_fuse_link(link) for link in root.iter("link"))
    _anchor_meshes(root, src.parent)
    data = ET.tostring(root, encoding="utf-8", xml_declaration=True)
    digest = hashlib.sha256(data).hexdigest()[:16]
    out = Path(cache_dir if cache_dir is not None else _private_cache()) / f"csmc-sim-{src.stem}-{digest}.urdf"
    if not (out.is_file() and out.read_bytes() == data):
        fd, part = tempfile.mkstemp(suffix=".part", dir=out.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(part, out)  # atomic: a concurrent process sees the whole file or none
        except BaseException:
            Path(part).unlink(missing_ok=True)
            raise
    return out, fused
