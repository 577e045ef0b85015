"""The generated Mecanum URDF: reproducible, well-formed, physically plausible, and consistent with the IK."""

from __future__ import annotations

import importlib.util
import math
import os
import re
import shutil
import site
import stat
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

import numpy as np
import pybullet as p
import pytest
import yourdfpy
from hypothesis import given, settings
from hypothesis import strategies as st

from csmc import robot_description
from csmc.kinematics import WHEELS
from csmc.robot_description import SHARE_DIR, default_urdf_path, load_geometry, wheel_hulls
from csmc.types import Pose2D, Twist2D
from sim.capsules import pybullet_urdf

ROOT = Path(__file__).resolve().parent.parent
URDF = ROOT / "urdf" / "mecanum.urdf"


def _generator():
    spec = importlib.util.spec_from_file_location("make_mecanum_urdf", ROOT / "tools" / "make_mecanum_urdf.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def robot():
    return yourdfpy.URDF.load(str(URDF), build_scene_graph=False, load_meshes=False).robot


def _tf(origin) -> np.ndarray:
    return np.eye(4) if origin is None else np.asarray(origin, dtype=float)


def test_regenerating_gives_the_committed_file(tmp_path):
    out = tmp_path / "mecanum.urdf"
    assert _generator().main(["--out", str(out)]) == 0
    assert out.read_bytes() == URDF.read_bytes(), "urdf/mecanum.urdf is stale: run tools/make_mecanum_urdf.py"


def test_default_path_is_the_packaged_urdf():
    assert default_urdf_path() == URDF


def test_a_wheel_ships_the_urdf_where_the_lookup_finds_it():
    tomllib = pytest.importorskip("tomllib")
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["data-files"]
    assert config == {f"share/{SHARE_DIR}/urdf": ["urdf/mecanum.urdf"]}


@pytest.mark.parametrize("where", ["prefix", "data", "user"])
def test_without_a_source_tree_the_installed_copy_is_used(tmp_path, monkeypatch, where):
    installed = tmp_path / where / "share" / SHARE_DIR / "urdf" / "mecanum.urdf"
    installed.parent.mkdir(parents=True)
    installed.write_bytes(URDF.read_bytes())
    monkeypatch.setattr(robot_description, "__file__", str(tmp_path / "site" / "csmc" / "robot_description.py"))
    monkeypatch.setattr(sys, "prefix", str(tmp_path / "prefix"))  # a venv or system install
    monkeypatch.setattr(sysconfig, "get_path", lambda name: str(tmp_path / name))  # the scheme's data path
    monkeypatch.setattr(site, "getuserbase", lambda: str(tmp_path / "user"))  # pip install --user
    assert default_urdf_path() == installed
    installed.unlink()
    with pytest.raises(FileNotFoundError, match=r"site/urdf/mecanum\.urdf or .*prefix/share/csmc-formation.* or "):
        default_urdf_path()


@pytest.mark.skipif(shutil.which("check_urdf") is None, reason="check_urdf (liburdfdom-tools) not installed")
def test_check_urdf_accepts_it():
    res = subprocess.run(["check_urdf", str(URDF)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "Error" not in res.stderr and "Error" not in res.stdout, res.stderr
    assert "root Link: base_link" in res.stdout


def test_links_joints_and_rollers(robot):
    links = {link.name for link in robot.links}
    joints = {j.name: j for j in robot.joints}
    assert {"base_link", "lidar_link"} <= links
    for w in WHEELS:
        hub = joints[f"wheel_{w}_joint"]
        assert hub.type == "continuous" and hub.parent == "base_link"
        assert hub.limit.effort > 0 and hub.limit.velocity > 0
        rollers = [j for j in robot.joints if j.parent == hub.child]
        assert len(rollers) == 12
        assert all(j.type == "continuous" for j in rollers)
    assert joints["lidar_joint"].type == "fixed" and joints["lidar_joint"].child == "lidar_link"


def test_mass_and_size(robot):
    mass = sum(link.inertial.mass for link in robot.links)
    assert mass == pytest.approx(3.0, abs=1e-6)
    g = load_geometry()
    assert g.wheel_radius == pytest.approx(0.04, abs=0.001)
    assert (g.lx, g.ly) == (pytest.approx(0.1), pytest.approx(0.1))


def test_every_inertia_is_physical_and_sized_to_its_link(robot):
    for link in robot.links:
        m, inertia = link.inertial.mass, np.asarray(link.inertial.inertia, dtype=float)
        ev = np.linalg.eigvalsh(inertia)
        assert m > 0 and np.all(ev > 0), link.name
        a, b, c = sorted(ev)
        assert c <= a + b + 1e-12, f"{link.name}: principal moments break the triangle inequality"
        # a solid of this mass inside a 0.3 m box has moments of at most m (0.3^2) / 6
        assert c <= m * 0.3**2 / 6, link.name
        # and none is implausibly light for a part at least 5 mm across
        assert a >= m * 0.005**2 / 12, link.name


def _unit_moments(inside, half: tuple[float, float, float], n: int = 101) -> np.ndarray:
    """Inertia tensor per unit mass about the centroid of a uniform solid, by a midpoint grid over its box."""
    axes = [(np.arange(n) + 0.5) / n * 2 * h - h for h in half]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    q = grid[inside(grid)]
    q -= q.mean(axis=0)
    c = q.T @ q / len(q)
    return np.trace(c) * np.eye(3) - c


def _solid(link) -> tuple[np.ndarray, np.ndarray]:
    """A link's solid, as the generator sizes it (rollers: the collision capsule; the rest: the first visual):
    its unit moments in its own frame and that frame's rotation on the link."""
    if link.name.startswith("roller_"):
        cyl = next(c.geometry.cylinder for c in link.collisions if c.geometry.cylinder is not None)
        r, h = cyl.radius, cyl.length / 2
        return _unit_moments(
            lambda q: np.hypot(np.hypot(q[:, 0], q[:, 1]), q[:, 2] - np.clip(q[:, 2], -h, h)) <= r, (r, r, h + r)
        ), np.eye(3)
    visual = link.visuals[0]
    turn, g = _tf(visual.origin)[:3, :3], visual.geometry
    if g.box is not None:
        return _unit_moments(lambda q: np.ones(len(q), dtype=bool), tuple(np.asarray(g.box.size) / 2)), turn
    r, h = g.cylinder.radius, g.cylinder.length / 2
    return _unit_moments(lambda q: np.hypot(q[:, 0], q[:, 1]) <= r, (r, r, h)), turn


def test_every_inertia_is_its_solids_own(robot):
    """Each link's inertia is that of its solid (box, cylinder along its turned axis, capsule) about its centre,
    integrated numerically here: a formula slip or a hub's moments about the wrong axis differs by percents."""
    solids = {}
    for link in robot.links:
        key = link.name.split("_")[0]  # base, wheel, roller, lidar: one solid each
        if key not in solids:
            solids[key] = _solid(link)
        unit, turn = solids[key]
        want = link.inertial.mass * turn @ unit @ turn.T
        np.testing.assert_allclose(link.inertial.inertia, want, rtol=0.01, atol=1e-3 * np.abs(want).max())


def test_a_total_mass_the_wheels_and_lidar_use_up_is_refused():
    """A base of zero or negative mass is no body pybullet can move: the generator must say so, not write it."""
    with pytest.raises(ValueError, match=r"total_mass 0.5 kg leaves no mass for the base"):
        _generator().generate(_generator().Dimensions(total_mass=0.5))


def _roller_axes(robot, wheel: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """(centre, axis) of each roller of a wheel, in the hub frame."""
    hub = next(j for j in robot.joints if j.name == f"wheel_{wheel}_joint")
    out = []
    for j in robot.joints:
        if j.parent == hub.child:
            tf = _tf(j.origin)
            out.append((tf[:3, 3], tf[:3, :3] @ np.asarray(j.axis, dtype=float)))
    return out


def test_roller_axes_sit_at_45_degrees_to_the_hub_axis(robot):
    for w in WHEELS:
        for _, axis in _roller_axes(robot, w):
            angle = math.degrees(math.acos(abs(axis @ (0, 1, 0)) / np.linalg.norm(axis)))
            assert angle == pytest.approx(45.0, abs=1e-6)


def test_ground_contact_roller_axes(robot):
    expected = {"fl": (1, -1), "fr": (1, 1), "rl": (1, 1), "rr": (1, -1)}
    for w in WHEELS:
        centre, axis = min(_roller_axes(robot, w), key=lambda ca: ca[0][2])  # the lowest roller
        ground = axis[:2] / np.linalg.norm(axis[:2])
        want = np.array(expected[w]) / math.sqrt(2)
        assert abs(ground @ want) == pytest.approx(1.0, abs=1e-9), (w, ground)


@settings(max_examples=50, deadline=None)
@given(
    st.floats(-0.5, 0.5),
    st.floats(-0.5, 0.5),
    st.floats(-2.0, 2.0),
)
def test_ik_wheel_speeds_roll_without_sliding_along_the_contact_rollers(robot, vx, vy, w):
    """The DESIGN.md IK is the no-slip condition of the URDF's ground-contact rollers."""
    g = load_geometry()
    wheels = g.inverse(Twist2D(vx, vy, w))
    joints = {j.name: j for j in robot.joints}
    for name, ww in zip(WHEELS, wheels, strict=True):
        x, y = _tf(joints[f"wheel_{name}_joint"].origin)[:2, 3]
        _, axis = min(_roller_axes(robot, name), key=lambda ca: ca[0][2])
        # velocity of the contact point's material: base motion at the wheel, minus the rim speed
        v = np.array([vx - w * y - ww * g.wheel_radius, vy + w * x])
        assert abs(v @ axis[:2]) < 1e-9


def test_hull_is_round_and_its_mean_is_the_wheel_radius():
    hulls = wheel_hulls()
    g = load_geometry()
    for h in hulls.values():
        assert h.radius.min() <= g.wheel_radius <= h.radius.max()
        assert h.ripple < 0.5e-3  # the capsule span is chosen to keep out-of-roundness small
    # the rolling radius is the hull's mean over a turn (what a hub angle rolls out), not its peak or trough
    assert g.wheel_radius == pytest.approx(np.mean([h.radius.mean() for h in hulls.values()]), rel=1e-12)


def test_loads_in_pybullet_raw_and_with_fused_capsules():
    fused, count = pybullet_urdf(URDF)
    assert count == 48
    cid = p.connect(p.DIRECT)
    try:
        # raw: the decomposition (pybullet meshes the cylinder) plus two spheres; fused: one capsule
        for path, want in ((URDF, 3), (fused, 1)):
            body = p.loadURDF(str(path), physicsClientId=cid)
            n = p.getNumJoints(body, physicsClientId=cid)
            assert n == 53
            names = {p.getJointInfo(body, j, physicsClientId=cid)[1].decode() for j in range(n)}
            assert {f"wheel_{w}_joint" for w in WHEELS} <= names
            roller = next(j for j in range(n) if p.getJointInfo(body, j, physicsClientId=cid)[1].startswith(b"roller_"))
            shapes = [s[2] for s in p.getCollisionShapeData(body, roller, physicsClientId=cid)]
            assert len(shapes) == want
            assert shapes == [p.GEOM_CAPSULE] if want == 1 else shapes.count(p.GEOM_SPHERE) == 2
    finally:
        p.disconnect(physicsClientId=cid)


def _link(
    cyl_len: float, sphere_z: tuple[float, float], sphere_r: float, cyl_rpy: str = "0 0 0", sphere_x: float = 0.0
) -> str:
    cols = (
        f'<collision><origin rpy="{cyl_rpy}"/><geometry><cylinder radius="0.01" length="{cyl_len}"/></geometry>'
        "</collision>"
    )
    for z in sphere_z:
        cols += (
            f'<collision><origin xyz="{sphere_x} 0 {z}"/><geometry><sphere radius="{sphere_r}"/></geometry></collision>'
        )
    inertia = '<inertial><mass value="1"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial>'
    return f'<link name="l">{inertia}{cols}</link>'


@pytest.mark.parametrize(
    ("link", "fused"),
    [
        (_link(0.02, (0.01, -0.01), 0.01), 1),
        (_link(0.02, (0.01, -0.01), 0.012), 0),  # caps of another radius: not a capsule
        (_link(0.02, (0.02, -0.01), 0.01), 0),  # a cap off the cylinder's end
        (_link(0.02, (0.01, -0.01), 0.01, cyl_rpy="1.570796327 0 0"), 0),  # a cylinder across its caps' line
        (_link(0.02, (0.01, -0.01), 0.01, sphere_x=0.005), 0),  # caps beside the cylinder's axis
    ],
)
def test_only_exact_capsule_decompositions_are_fused(tmp_path, link, fused):
    path = tmp_path / "r.urdf"
    path.write_text(f'<?xml version="1.0"?><robot name="r">{link}</robot>')
    out, count = pybullet_urdf(path, cache_dir=tmp_path)
    assert out.parent == tmp_path
    assert count == fused
    assert ("<capsule" in out.read_text()) == bool(fused)


def test_a_failed_write_leaves_no_partial_copy(tmp_path, monkeypatch):
    def fail(*_):
        raise OSError("disk full")

    monkeypatch.setattr("sim.capsules.os.replace", fail)
    with pytest.raises(OSError, match="disk full"):
        pybullet_urdf(URDF, cache_dir=tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_the_default_copy_lives_in_a_private_directory_and_a_changed_copy_is_rewritten(tmp_path, monkeypatch):
    monkeypatch.setattr("sim.capsules.tempfile.gettempdir", lambda: str(tmp_path))
    out, _ = pybullet_urdf(URDF)
    assert out.parent == tmp_path / f"csmc-sim-{os.getuid()}"
    assert stat.S_IMODE(out.parent.stat().st_mode) == 0o700  # nobody else can plant a copy under the digest's name
    good = out.read_bytes()
    out.write_bytes(good.replace(b'radius="0.012"', b'radius="0.5"'))  # edited (or torn) under the same name
    again, _ = pybullet_urdf(URDF)
    assert again == out and again.read_bytes() == good


@pytest.mark.parametrize("mode", [0o777, 0o770])  # anyone, or the user's group
def test_a_cache_directory_others_can_write_is_refused(tmp_path, monkeypatch, mode):
    monkeypatch.setattr("sim.capsules.tempfile.gettempdir", lambda: str(tmp_path))
    shared = tmp_path / f"csmc-sim-{os.getuid()}"
    shared.mkdir(mode=mode)
    shared.chmod(mode)
    with pytest.raises(PermissionError, match="expected a directory of uid .* that only it can write.*set TMPDIR"):
        pybullet_urdf(URDF)
    monkeypatch.undo()  # the advice: a temp directory of one's own
    mine = tmp_path / "mine"
    mine.mkdir()
    monkeypatch.setenv("TMPDIR", str(mine))
    monkeypatch.setattr(tempfile, "tempdir", None)  # gettempdir() reads TMPDIR again
    copy, _ = pybullet_urdf(URDF)
    assert Path(copy).parent == mine / f"csmc-sim-{os.getuid()}"


@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        (  # a hub turning the other way would flip every wheel speed the IK sends
            '<child link="wheel_fl_link"/>\n    <origin xyz="0.1 0.1 0" rpy="0 0 0"/>\n    <axis xyz="0 1 0"/>',
            '<child link="wheel_fl_link"/>\n    <origin xyz="0.1 0.1 0" rpy="0 0 0"/>\n    <axis xyz="0 -1 0"/>',
            r"wheel_fl_joint: expected the hub axis along \+y \(0 1 0\), got \[0.0, -1.0, 0.0\]",
        ),
        (  # the same reversed hub, written as the joint origin's turn
            '<child link="wheel_fl_link"/>\n    <origin xyz="0.1 0.1 0" rpy="0 0 0"/>',
            '<child link="wheel_fl_link"/>\n    <origin xyz="0.1 0.1 0" rpy="0 0 3.141592654"/>',
            r"wheel_fl_joint: expected an origin turned about y only .*axis points along \[.*-1.0, 0.0\] there",
        ),
        (  # the ground-contact roller mirrored: FL's (1, -1) would become (1, 1)
            '<child link="roller_fl_00_link"/>\n    <origin xyz="0 0 -0.028" rpy="0 1.570796327 -0.785398163"/>',
            '<child link="roller_fl_00_link"/>\n    <origin xyz="0 0 -0.028" rpy="0 1.570796327 0.785398163"/>',
            r"wheel_fl_joint: expected its ground-contact roller's axis along \(1, -1\) .*got \[-0.707, -0.707\]",
        ),
        (  # two spheres alone are not the capsule their hull would be
            '<collision name="capsule_body">\n      <origin xyz="0 0 0" rpy="0 0 0"/>\n'
            '      <geometry><cylinder radius="0.012" length="0.010426346"/></geometry>\n    </collision>',
            "",
            r"roller link 'roller_fl_00_link': expected a cylinder \(the capsule's segment\) and a sphere at each end, "
            "got 0",
        ),
        (  # a cap pulled 0.8 mm off the cylinder's end: the solid is no capsule, and its hull another wheel
            '<origin xyz="0 0 0.005213173" rpy="0 0 0"/>\n      <geometry><sphere radius="0.012"/></geometry>',
            '<origin xyz="0 0 0.006" rpy="0 0 0"/>\n      <geometry><sphere radius="0.012"/></geometry>',
            r"roller link 'roller_fl_00_link': expected a sphere centred on each end of the cylinder \(a capsule\), "
            r"got a sphere 0.000787 m off its end",
        ),
        (  # a third sphere
            '<collision name="capsule_cap_top">',
            '<collision name="extra"><geometry><sphere radius="0.012"/></geometry></collision>\n'
            '    <collision name="capsule_cap_top">',
            r"roller link 'roller_fl_00_link': expected a cylinder .* got 1 cylinder\(s\) and 3 sphere\(s\)",
        ),
        (  # one hub higher than the others: the robot would stand tilted
            '<origin xyz="0.1 0.1 0" rpy="0 0 0"/>',
            '<origin xyz="0.1 0.1 0.01" rpy="0 0 0"/>',
            r"hub joints: expected all four hubs at one height on base_link, got z \[0.01, 0.0, 0.0, 0.0\]",
        ),
        (  # a plain wheel's roller, along x: no Mecanum pattern at all
            '<child link="roller_fl_00_link"/>\n    <origin xyz="0 0 -0.028" rpy="0 1.570796327 -0.785398163"/>',
            '<child link="roller_fl_00_link"/>\n    <origin xyz="0 0 -0.028" rpy="0 1.570796327 0"/>',
            r"wheel_fl_joint: expected its ground-contact roller's axis along \(1, -1\)",
        ),
        (  # one hub farther out in y: the IK's single ly would be wrong for it
            '<origin xyz="0.1 0.1 0" rpy="0 0 0"/>',
            '<origin xyz="0.1 0.12 0" rpy="0 0 0"/>',
            r"hub joints: expected a symmetric base \(equal \|x\| and \|y\|\)",
        ),
        (  # a hub on another link: its origin would not be its place on base_link
            '<parent link="base_link"/>\n    <child link="wheel_fl_link"/>',
            '<parent link="lidar_link"/>\n    <child link="wheel_fl_link"/>',
            r"wheel_fl_joint: expected its parent link to be base_link, got 'lidar_link'",
        ),
    ],
)
def test_a_description_the_kinematics_would_misread_is_refused(tmp_path, old, new, match):
    bad = _edited(tmp_path, "bad", (old, new))
    with pytest.raises(ValueError, match=match):
        load_geometry(bad)


def test_a_description_that_is_not_a_readable_urdf_is_refused_naming_the_file(tmp_path):
    cases = {
        "": r"empty.urdf: not a readable URDF \(XMLSyntaxError: .*\); expected a URDF robot description",
        "not xml at all": r"text.urdf: not a readable URDF \(TypeError: .*\); expected a URDF robot description",
        '<robot name="x"></robot>': r"nolinks.urdf: no links in it; expected a URDF robot description",
    }
    for (text, match), name in zip(cases.items(), ("empty", "text", "nolinks"), strict=True):
        (tmp_path / f"{name}.urdf").write_text(text)
        with pytest.raises(ValueError, match=match):
            load_geometry(tmp_path / f"{name}.urdf")
    nan = _edited(tmp_path, "nan", ('<origin xyz="0 0 0.16" rpy="0 0 0"/>', '<origin xyz="nan 0 0.16" rpy="0 0 0"/>'))
    with pytest.raises(ValueError, match=r"nan.urdf: joint lidar_joint: its origin holds a NaN or an infinity"):
        load_geometry(nan)
    with pytest.raises(FileNotFoundError, match=r"none.urdf: no such robot description; expected a URDF file"):
        load_geometry(tmp_path / "none.urdf")


def _footprint_as_mesh(tmp_path: Path) -> Path:
    """The robot with its footprint box as an OBJ mesh beside it, named by a relative filename."""
    (tmp_path / "meshes").mkdir()
    hx, hy, z0, z1 = 0.145, 0.12, -0.025, 0.045
    v = [(x, y, z) for z in (z0, z1) for x, y in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))]
    faces = [(1, 3, 2), (1, 4, 3), (5, 6, 7), (5, 7, 8), (1, 2, 6), (1, 6, 5)]
    faces += [(2, 3, 7), (2, 7, 6), (3, 4, 8), (3, 8, 7), (4, 1, 5), (4, 5, 8)]
    obj = "".join(f"v {x} {y} {z}\n" for x, y, z in v) + "".join(f"f {a} {b} {c}\n" for a, b, c in faces)
    (tmp_path / "meshes" / "footprint.obj").write_text(obj)
    box = '<origin xyz="0 0 0.01" rpy="0 0 0"/>\n      <geometry><box size="0.29 0.24 0.07"/></geometry>'
    text = URDF.read_text()
    assert box in text
    mesh = '<origin xyz="0 0 0" rpy="0 0 0"/>\n      <geometry><mesh filename="meshes/footprint.obj"/></geometry>'
    path = tmp_path / "meshbot.urdf"
    path.write_text(text.replace(box, mesh, 1))
    return path


def test_relative_mesh_filenames_still_resolve_from_the_fused_copy(tmp_path):
    src = _footprint_as_mesh(tmp_path)
    cache = tmp_path / "cache"
    cache.mkdir()
    copy, _ = pybullet_urdf(src, cache_dir=cache)
    assert f'filename="{tmp_path / "meshes" / "footprint.obj"}"' in copy.read_text()
    cid = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(copy), physicsClientId=cid)
        (shape,) = p.getCollisionShapeData(body, -1, physicsClientId=cid)
        assert shape[2] == p.GEOM_MESH
    finally:
        p.disconnect(physicsClientId=cid)


def test_mesh_filenames_that_are_urls_or_absolute_are_left_as_they_are(tmp_path):
    """Only a relative filename is the source's own: package:// and file:// URLs and absolute paths mean the same
    from the copy, and made absolute against the source's directory they would name nothing."""
    names = ("package://robot/meshes/a.obj", "file:///opt/robot/b.obj", "/opt/robot/c.obj")
    visuals = "".join(f'<visual><geometry><mesh filename="{n}"/></geometry></visual>' for n in names)
    src = tmp_path / "urls.urdf"
    src.write_text(f'<?xml version="1.0"?><robot name="r"><link name="l">{visuals}</link></robot>')
    copy, _ = pybullet_urdf(src, cache_dir=tmp_path)
    assert all(f'filename="{n}"' in copy.read_text() for n in names)


def test_the_backends_urdf_errors_name_the_users_file_not_the_fused_copy(tmp_path):
    from sim.backend import PyBulletBackend
    from tests.test_sim_backend import scenario

    no_lidar = tmp_path / "no_lidar.urdf"
    no_lidar.write_text(URDF.read_text().replace('lidar_link"', 'sensor_link"'))
    with pytest.raises(ValueError, match=rf"^{re.escape(str(no_lidar))}: expected joints/links lidar_link"):
        PyBulletBackend(scenario(), urdf=no_lidar)
    unreadable = _footprint_as_mesh(tmp_path)
    (tmp_path / "meshes" / "footprint.obj").unlink()
    with pytest.raises(ValueError, match=rf"^{re.escape(str(unreadable))}: pybullet cannot load it"):
        PyBulletBackend(scenario(), urdf=unreadable)


def _edited(tmp_path: Path, name: str, *edits: tuple[str, str]) -> Path:
    """The shipped URDF with each (old, new) replaced once; each old text must be there."""
    text = URDF.read_text()
    for old, new in edits:
        assert old in text
        text = text.replace(old, new, 1)
    path = tmp_path / f"{name}.urdf"
    path.write_text(text)
    return path


HUBS = ("0.1 0.1 0", "0.1 -0.1 0", "-0.1 0.1 0", "-0.1 -0.1 0")


def test_hubs_above_the_base_origin_spawn_the_robot_on_its_rollers(tmp_path):
    from sim.backend import PyBulletBackend
    from tests.test_sim_backend import scenario

    raised = _edited(tmp_path, "raised", *((f'xyz="{h}"', f'xyz="{h[:-1]}0.01"') for h in HUBS))
    assert robot_description.touch_height(raised) == pytest.approx(robot_description.touch_height() - 0.01, abs=1e-12)
    heights = []
    for urdf in (None, raised):
        b = PyBulletBackend(scenario(), urdf=urdf, starts=[Pose2D(0, 0, 0)])
        try:
            body, cid = b.robots[0].body, b._cid
            z0 = p.getBasePositionAndOrientation(body, physicsClientId=cid)[0][2]
            for _ in range(25):
                b.step(0.02)
            heights.append((z0, p.getBasePositionAndOrientation(body, physicsClientId=cid)[0][2]))
        finally:
            b.close()
    (ship0, ship1), (up0, up1) = heights
    assert abs(up1 - up0) < 20e-6  # settled on its rollers at t = 0, not dropping onto them or pushed up
    assert up1 == pytest.approx(ship1 - 0.01, abs=1e-4)  # the same wheels on the ground, base_link 1 cm lower


@pytest.mark.parametrize(
    ("old", "new"),
    [
        ('ixx="0.004571689" ixy="0"', 'ixx="0.004571689" ixy="0.001"'),  # products of inertia, as CAD exports them
        (
            '<origin xyz="0 0 0" rpy="0 0 0"/>\n      <mass value="1.878776147"/>',
            '<origin xyz="0 0 0" rpy="0 0 0.3"/>\n      <mass value="1.878776147"/>',
        ),
    ],
)
def test_a_base_whose_principal_axes_are_turned_is_refused(tmp_path, old, new):
    """pybullet reports the base by its principal axes: the yaw would be theirs, not base_link's."""
    from sim.backend import PyBulletBackend
    from tests.test_sim_backend import scenario

    bad = _edited(tmp_path, "turned", (old, new))
    with pytest.raises(ValueError, match=rf"^{re.escape(str(bad))}: expected base_link's principal axes along"):
        PyBulletBackend(scenario(), urdf=bad)


def test_wheels_of_different_rolling_radii_are_refused(tmp_path):
    """One wheel's rollers 0.5 mm fatter roll that wheel 1 % farther a turn: the IK's one radius would be wrong."""
    text = URDF.read_text()
    start, end = text.index('<link name="roller_fl_00_link">'), text.index('<link name="wheel_fr_link">')
    fat = text[:start] + text[start:end].replace('radius="0.012"', 'radius="0.0125"') + text[end:]
    path = tmp_path / "fat.urdf"
    path.write_text(fat)
    with pytest.raises(ValueError, match=r"fat.urdf: wheels: expected equal rolling radii"):
        load_geometry(path)


@pytest.mark.parametrize("offset", ["0.01 0 0", "0 0 0.01"])
def test_a_base_whose_centre_of_mass_is_off_its_origin_is_refused(tmp_path, offset):
    """pybullet reports the base by its centre of mass: poses and twists would be that point's, not base_link's."""
    from sim.backend import PyBulletBackend
    from tests.test_sim_backend import scenario

    com = '<origin xyz="0 0 0" rpy="0 0 0"/>\n      <mass value="1.878776147"/>'
    bad = _edited(tmp_path, "offset", (com, com.replace('xyz="0 0 0"', f'xyz="{offset}"')))
    with pytest.raises(ValueError, match=rf"^{re.escape(str(bad))}: expected base_link's inertial origin at the link"):
        PyBulletBackend(scenario(), urdf=bad)


def test_a_hub_motor_without_torque_is_refused_and_one_without_a_speed_limit_is_not_capped(tmp_path):
    """effort 0 is a motor that cannot turn its wheel; velocity 0 is no no-load speed, so the others' bounds hold."""
    from sim.backend import PyBulletBackend
    from tests.test_sim_backend import scenario

    limit = '<limit effort="0.4" velocity="34.5"/>'
    for effort in ("0", "nan", "inf"):
        weak = _edited(tmp_path, f"weak-{effort}", (limit, f'<limit effort="{effort}" velocity="34.5"/>'))
        with pytest.raises(ValueError, match=rf"^{re.escape(str(weak))}: expected a positive, finite <limit effort>"):
            PyBulletBackend(scenario(), urdf=weak)
    free = _edited(tmp_path, "free", *[(limit, '<limit effort="0.4" velocity="0"/>')] * 4)
    b = PyBulletBackend(scenario(), urdf=free)
    try:
        assert all(r.wheel_cap == math.inf for r in b.robots)
    finally:
        b.close()
    mixed = _edited(tmp_path, "mixed", (limit, '<limit effort="0.4" velocity="0"/>'))
    b = PyBulletBackend(scenario(), urdf=mixed)
    try:
        assert all(r.wheel_cap == 34.5 for r in b.robots)  # one hub without a limit lifts no other hub's
    finally:
        b.close()


@pytest.mark.parametrize("velocity", ["-5", "nan"])
def test_a_hub_speed_limit_below_0_is_refused_not_taken_for_none(tmp_path, velocity):
    """pybullet passes a negative <limit velocity> on as it is: no motor has one, and read as "no limit" (0) it
    would leave every hub unclipped without a word; NaN is no speed either."""
    from sim.backend import PyBulletBackend
    from tests.test_sim_backend import scenario

    bad = _edited(
        tmp_path, "negative", ('<limit effort="0.4" velocity="34.5"/>', f'<limit effort="0.4" velocity="{velocity}"/>')
    )
    with pytest.raises(
        ValueError,
        match=rf"^{re.escape(str(bad))}: expected a <limit velocity> >= 0 on the hub joints \(0: none\), got \[",
    ):
        PyBulletBackend(scenario(), urdf=bad)


LIDAR_JOINT = (
    '<joint name="lidar_joint" type="fixed">\n    <parent link="base_link"/>\n    <child link="lidar_link"/>\n'
    '    <origin xyz="0 0 0.16" rpy="0 0 0"/>\n  </joint>'
)
MAST = (
    '<joint name="mast_joint" type="fixed">\n    <parent link="base_link"/>\n    <child link="mast_link"/>\n'
    '    <origin xyz="0.05 0 0.1" rpy="0 0 0.3"/>\n  </joint>\n'
    '  <link name="mast_link"><inertial><origin xyz="0.01 0.02 0.03" rpy="0 0 0"/><mass value="0.05"/>'
    '<inertia ixx="1e-5" ixy="0" ixz="0" iyy="1e-5" iyz="0" izz="1e-5"/></inertial></link>\n'
    '  <joint name="lidar_joint" type="fixed">\n    <parent link="mast_link"/>\n    <child link="lidar_link"/>\n'
    '    <origin xyz="0.02 0 0.06" rpy="0 0 0.2"/>\n  </joint>'
)


def test_a_lidar_on_a_mast_of_fixed_links_is_placed_through_the_whole_chain(tmp_path):
    from sim.backend import PyBulletBackend
    from tests.test_sim_backend import scenario

    mast = _edited(tmp_path, "mast", (LIDAR_JOINT, MAST))
    want = Pose2D(0.05 + 0.02 * math.cos(0.3), 0.02 * math.sin(0.3), 0.5)
    b = PyBulletBackend(scenario(), urdf=mast, starts=[Pose2D(1.0, -0.5, 0.0)])
    try:
        assert b.lidar_offset.as_tuple() == pytest.approx(want.as_tuple(), abs=1e-9)
        origin, rot = b.robots[0].lidar_frame()
    finally:
        b.close()
    assert origin[:2] == pytest.approx((1.0 + want.x, -0.5 + want.y), abs=1e-3)  # settled, tilted by a few mrad
    assert math.atan2(rot[1, 0], rot[0, 0]) == pytest.approx(want.theta, abs=2e-3)


def test_a_lidar_on_a_joint_that_can_move_is_refused(tmp_path):
    from sim.backend import PyBulletBackend
    from tests.test_sim_backend import scenario

    spinning = _edited(
        tmp_path,
        "spinning",
        ('<joint name="lidar_joint" type="fixed">', '<joint name="lidar_joint" type="continuous">'),
    )
    with pytest.raises(
        ValueError,
        match=r"expected lidar_link fixed to base_link \(fixed joints only\), but joint "
        r"'lidar_joint' between them is continuous",
    ):
        PyBulletBackend(scenario(), urdf=spinning)


def test_a_directory_given_as_the_robot_description_is_named_as_one(tmp_path):
    with pytest.raises(FileNotFoundError, match=r": a directory; expected a URDF file"):
        load_geometry(tmp_path)
