"""`--gui` for real: pybullet's window on a virtual X display (Xvfb, which `make setup` installs).

pybullet allows one GUI connection per process, so each check runs in a subprocess of its own.
"""

from __future__ import annotations

import functools
import json
import math
import os
import re
import select
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from sim.backend import FOLLOW_STEP

XVFB = shutil.which("Xvfb")
XDOTOOL = shutil.which("xdotool")
pytestmark = pytest.mark.skipif(XVFB is None, reason="Xvfb is not installed (make setup installs Debian's xvfb)")
START_TIMEOUT = 20.0  # s for Xvfb to report its display


@pytest.fixture(scope="module")
def display() -> Iterator[str]:
    """A fresh virtual display, its number chosen by Xvfb (-displayfd) so parallel runs do not collide."""
    read, write = os.pipe()
    proc = subprocess.Popen(
        [XVFB, "-displayfd", str(write), "-screen", "0", "1024x768x24", "-nolisten", "tcp"],
        pass_fds=(write,),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    os.close(write)
    try:
        ready, _, _ = select.select([read], [], [], START_TIMEOUT)
        number = os.read(read, 64).decode().strip() if ready else ""
        if not number:
            pytest.fail(f"Xvfb reported no display within {START_TIMEOUT:g} s")
        yield f":{number}"
    finally:
        os.close(read)
        proc.terminate()
        proc.wait(timeout=10)


def _run(args: list[str], display: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "DISPLAY": display}
    return subprocess.run(args, env=env, cwd=cwd, capture_output=True, text=True, timeout=300)


WINDOW_CHECK = """
import json, time
import numpy as np
import pybullet as p
from csmc.scenario import load_scenario
from csmc.types import Twist2D
from sim.backend import PyBulletBackend

rendering = [1]
shadows = [1]
loads = []  # rendering's state at each body pybullet builds
real_configure, real_urdf, real_body = p.configureDebugVisualizer, p.loadURDF, p.createMultiBody

def configure(flag, enable, **kw):
    if flag == p.COV_ENABLE_RENDERING:
        rendering[0] = enable
    if flag == p.COV_ENABLE_SHADOWS:
        shadows[0] = enable
    return real_configure(flag, enable, **kw)

def loader(real):
    def load(*a, **kw):
        loads.append(rendering[0])
        return real(*a, **kw)
    return load

p.configureDebugVisualizer, p.loadURDF, p.createMultiBody = configure, loader(real_urdf), loader(real_body)
b = PyBulletBackend(load_scenario("sparse-dense"), gui=True)
cid = b._cid
w, h, view, proj = p.getDebugVisualizerCamera(physicsClientId=cid)[:4]
seg = np.asarray(p.getCameraImage(w // 4, h // 4, view, proj, physicsClientId=cid)[4]).ravel()
above = p.computeViewMatrix((13.0, 0.0, 30.0), (13.0, 0.0, 0.0), (1.0, 0.0, 0.0))  # the whole map from above
fov = p.computeProjectionMatrixFOV(60.0, 1.0, 1.0, 50.0)
overview = np.asarray(p.getCameraImage(512, 512, above, fov, physicsClientId=cid)[4]).ravel()

def centroid():
    return np.mean([r.truth()[0].as_tuple()[:2] for r in b.robots], axis=0).tolist()

start_target, start_centroid = p.getDebugVisualizerCamera(physicsClientId=cid)[11][:2], centroid()
for _ in range(25):
    b.step(0.02)
paced, sim = time.perf_counter() - b._wall, b.now()  # the wall time since t = 0 for 0.5 s of run
p.resetDebugVisualizerCamera(3.0, 30.0, -30.0, (0.0, 0.0, 0.0), physicsClientId=cid)  # as the user's mouse would
time.sleep(0.5)  # the window's thread applies a camera reset at its next frame
moved_from = centroid()
for r in b.robots:
    r.command(Twist2D(0.5, 0.0, 0.0))
for _ in range(25):
    b.step(0.02)
time.sleep(0.5)
camera = p.getDebugVisualizerCamera(physicsClientId=cid)
print("RESULT " + json.dumps({
    "method": p.getConnectionInfo(cid)["connectionMethod"] == p.GUI,
    "loads": loads, "rendering": rendering[0], "shadows": shadows[0], "seen": sorted({int(v) for v in seg if v >= 0}),
    "robots": [r.body for r in b.robots], "obstacles": [o.body for o in b.obstacles],
    "overview": sorted({int(v) for v in overview if v >= 0}), "paced": paced, "sim": sim,
    "moved_from": moved_from, "start_target": start_target, "start_centroid": start_centroid, "target": camera[11][:2],
    "centroid": centroid(), "view": camera[8:11],
}))
b.close()
"""


@functools.cache
def _window(display: str) -> dict:
    """WINDOW_CHECK's findings, run once for the tests that read them."""
    out = _run([sys.executable, "-c", WINDOW_CHECK], display, Path.cwd())
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(next(line for line in out.stdout.splitlines() if line.startswith("RESULT "))[7:])


def test_the_window_builds_with_rendering_off_then_shows_every_robot_paced_to_real_time(display: str) -> None:
    """The world loads with the renderer off (it built each link's visuals as it loaded: 5.9 s a robot
    under llvmpipe), rendering is on again for the run, the window's camera sees every robot, every
    obstacle is drawn (their collision meshes alone were invisible), and the run keeps to the wall clock."""
    result = _window(display)
    assert result["method"], "expected a p.GUI connection"
    assert len(result["loads"]) == 1 + len(result["obstacles"]) + len(result["robots"])  # plane, obstacles, robots
    assert set(result["loads"]) == {0}, "a body was built with rendering on"
    assert result["rendering"] == 1, "rendering left off: the window would stay blank"
    assert result["shadows"] == 0, "shadows on: a software renderer runs 10 robots 4x slower"
    assert set(result["robots"]) <= set(result["seen"]), f"robots {result['robots']}, seen {result['seen']}"
    assert set(result["obstacles"]) <= set(result["overview"]), "an obstacle without a visual is not drawn"
    assert result["paced"] >= result["sim"] - 1e-3 and result["sim"] == pytest.approx(0.5, abs=1e-9)


def test_the_window_follows_the_robots_and_keeps_the_users_view(display: str) -> None:
    """The camera starts on the formation's centroid and stays on it as the robots drive off, while the
    distance, yaw and pitch the user set with the mouse are kept."""
    result = _window(display)
    assert result["start_target"] == pytest.approx(result["start_centroid"], abs=0.01)  # the robots settled
    assert math.dist(result["centroid"], result["moved_from"]) > 0.15  # 0.5 s at 0.5 m/s
    # followed from the poses read at the start of each tick, once moved FOLLOW_STEP: a tick (1 cm) and that behind
    assert math.dist(result["target"], result["centroid"]) <= FOLLOW_STEP + 0.5 * 0.02 + 1e-4
    assert result["view"] == pytest.approx([30.0, -30.0, 3.0], abs=1e-4)


def test_a_gui_run_writes_what_the_same_headless_run_writes(display: str, tmp_path: Path) -> None:
    """The window changes the pace, not the physics: the same seed gives the same trajectory, bit for bit."""
    csmc = [sys.executable, "-m", "csmc.cli", "run", "open-field", "--duration", "2", "--quiet"]
    gui = _run([*csmc, "--gui", "--out", str(tmp_path / "gui")], display, tmp_path)
    headless = _run([*csmc, "--out", str(tmp_path / "headless")], display, tmp_path)
    assert gui.returncode == 0 and headless.returncode == 0, gui.stderr[-2000:] + headless.stderr[-2000:]
    a, b = (tmp_path / d / "trajectory.csv" for d in ("gui", "headless"))
    assert a.read_bytes() == b.read_bytes()
    ma, mb = (json.loads((tmp_path / d / "metrics.json").read_text()) for d in ("gui", "headless"))
    assert ma == mb and ma["collisions"] == 0


@pytest.mark.skipif(XDOTOOL is None, reason="xdotool is not installed (make setup installs Debian's xdotool)")
def test_closing_the_window_stops_the_run_as_ctrl_c_and_keeps_what_it_ran(display: str, tmp_path: Path) -> None:
    """Escape in the window, pybullet's way to close it, ends its physics server with it: the run stops, writes
    the ticks it ran (metrics.json: interrupted) and exits 130 saying why, instead of a traceback and nothing."""
    env = {**os.environ, "DISPLAY": display}
    out = tmp_path / "run"
    args = [sys.executable, "-m", "csmc.cli", "run", "corridor", "--gui", "--duration", "60", "--out", str(out)]
    run = subprocess.Popen([*args, "--quiet"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        found = subprocess.run(
            [XDOTOOL, "search", "--sync", "--name", "Bullet"], env=env, capture_output=True, text=True, timeout=60
        )
        time.sleep(6.0)  # the world loads (about 1 s here) and the run gets under way
        subprocess.run([XDOTOOL, "key", "--window", found.stdout.split()[0], "Escape"], env=env, check=True)
        _, err = run.communicate(timeout=60)
    finally:
        run.kill()
    assert run.returncode == 130, err[-2000:]
    said = re.search(r"csmc run: pybullet's window was closed at t = ([0-9.]+) s; the robots were stopped", err)
    assert said, err[-2000:]
    t = float(said[1])
    m = json.loads((out / "metrics.json").read_text())
    assert m["interrupted"] is True and m["duration"] == pytest.approx(t, abs=0.005) and 0 < t < 60
    rows = (out / "trajectory.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 * (round(t * 50) + 1)  # a header, then every whole tick's row for each robot
