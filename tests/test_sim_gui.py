"""`--gui` for real: pybullet's window on a virtual X display (Xvfb, which `make setup` installs).

pybullet allows one GUI connection per process, so each check runs in a subprocess of its own.
"""

from __future__ import annotations

import functools
import itertools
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

from sim.backend import FOLLOW_PERIOD, FOLLOW_STEP

XVFB = shutil.which("Xvfb")
XDOTOOL = shutil.which("xdotool")
pytestmark = pytest.mark.skipif(XVFB is None, reason="Xvfb is not installed (make setup installs Debian's xvfb)")
START_TIMEOUT = 20.0  # s for Xvfb to report its display


@pytest.fixture(scope="module")
def display() -> Iterator[str]:
    """A fresh virtual display, its number chosen by Xvfb (-displayfd) so parallel runs do not collide."""
    read, write = os.pipe()
    proc = subprocess.Popen(
        [XVFB, "-displayfd", str(write), "-screen", "0", "1024x768x24", "-nolisten", "tcp", "-noreset"],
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
import json, math, time
import numpy as np
import pybullet as p
from csmc.scenario import load_scenario
from csmc.types import Pose2D, Twist2D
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
starts = [Pose2D(2.0, 1.0, 0.0), Pose2D(2.6, 1.0, 0.0), Pose2D(2.3, 1.5, 0.0)]  # a centroid well off the origin
b = PyBulletBackend(load_scenario("sparse-dense"), gui=True, starts=starts)
cid = b._cid
w, h, view, proj = p.getDebugVisualizerCamera(physicsClientId=cid)[:4]
seg = np.asarray(p.getCameraImage(w // 4, h // 4, view, proj, physicsClientId=cid)[4]).ravel()
above = p.computeViewMatrix((13.0, 0.0, 30.0), (13.0, 0.0, 0.0), (1.0, 0.0, 0.0))  # the whole map from above
fov = p.computeProjectionMatrixFOV(60.0, 1.0, 1.0, 50.0)
overview = np.asarray(p.getCameraImage(512, 512, above, fov, physicsClientId=cid)[4]).ravel()

def centroid():
    return np.mean([r.truth()[0].as_tuple()[:2] for r in b.robots], axis=0).tolist()

def camera(target=None, view=None, deadline=10.0):  # once it shows them: the window applies a change next frame
    end = time.perf_counter() + deadline
    while True:
        cam = p.getDebugVisualizerCamera(physicsClientId=cid)
        shown = (target is None or math.dist(cam[11][:2], target) < 1e-3) and (
            view is None or max(abs(a - v) for a, v in zip(cam[8:11], view)) < 1e-3)
        if shown or time.perf_counter() > end:
            return cam
        time.sleep(0.02)

start_target, start_centroid = camera()[11][:2], centroid()
p.resetDebugVisualizerCamera(3.0, 30.0, -30.0, (0.0, 0.0, 0.0), physicsClientId=cid)  # as the user's mouse would
camera(view=(30.0, -30.0, 3.0))
moved_from = centroid()
moves = []
real_reset = p.resetDebugVisualizerCamera
p.resetDebugVisualizerCamera = lambda *a, **kw: (moves.append((time.perf_counter(), b.now())), real_reset(*a, **kw))[1]
for r in b.robots:
    r.command(Twist2D(0.5, 0.0, 0.0))
drive = time.perf_counter()
for _ in range(75):
    b.step(0.02)
drive = time.perf_counter() - drive
last = camera(target=b._camera_target)
print("RESULT " + json.dumps({
    "method": p.getConnectionInfo(cid)["connectionMethod"] == p.GUI,
    "loads": loads, "rendering": rendering[0], "shadows": shadows[0], "seen": sorted({int(v) for v in seg if v >= 0}),
    "robots": [r.body for r in b.robots], "obstacles": [o.body for o in b.obstacles],
    "overview": sorted({int(v) for v in overview if v >= 0}), "moves": moves, "drive": drive, "end": b.now(),
    "moved_from": moved_from, "start_target": start_target, "start_centroid": start_centroid,
    "target": last[11][:2], "centroid": centroid(), "view": last[8:11],
}))
b.close()
"""


@functools.cache
def _window(display: str) -> dict:
    """WINDOW_CHECK's findings, run once for the tests that read them."""
    out = _run([sys.executable, "-c", WINDOW_CHECK], display, Path.cwd())
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(next(line for line in out.stdout.splitlines() if line.startswith("RESULT "))[7:])


def test_the_window_builds_with_rendering_off_then_shows_every_robot_and_obstacle(display: str) -> None:
    """The world loads with the renderer off (it built each link's visuals as it loaded: 5.9 s a robot
    under llvmpipe), rendering is on again for the run, no shadows, the window's camera sees every robot,
    and every obstacle is drawn (their collision meshes alone were invisible)."""
    result = _window(display)
    assert result["method"], "expected a p.GUI connection"
    assert len(result["loads"]) == 1 + len(result["obstacles"]) + len(result["robots"])  # plane, obstacles, robots
    assert set(result["loads"]) == {0}, "a body was built with rendering on"
    assert result["rendering"] == 1, "rendering left off: the window would stay blank"
    assert result["shadows"] == 0, "shadows on: a software renderer runs 10 robots 4x slower"
    assert set(result["robots"]) <= set(result["seen"]), f"robots {result['robots']}, seen {result['seen']}"
    assert set(result["obstacles"]) <= set(result["overview"]), "an obstacle without a visual is not drawn"


def test_the_window_follows_the_robots_and_keeps_the_users_view(display: str) -> None:
    """The camera starts on the formation's centroid and stays on it as the robots drive off, while the
    distance, yaw and pitch the user set with the mouse are kept."""
    result = _window(display)
    assert result["start_target"] == pytest.approx(result["start_centroid"], abs=0.01)  # the robots settled
    assert math.hypot(*result["start_centroid"]) > 2.0  # not pybullet's default target, the origin
    assert math.dist(result["centroid"], result["moved_from"]) > 0.5  # 1.5 s at 0.5 m/s
    # it followed, at most once per FOLLOW_PERIOD (each move can lose a frame of the user's mouse) and by
    # FOLLOW_STEP at least, so the last move is at most the travel since it, a tick's and a step behind
    assert math.dist(result["target"], result["moved_from"]) > 0.3
    moves = result["moves"]  # (wall time, run time) of each camera move
    assert 1 <= len(moves) <= result["drive"] / FOLLOW_PERIOD + 1
    assert all(b[0] - a[0] >= FOLLOW_PERIOD for a, b in itertools.pairwise(moves))
    # in run time, not wall time: a run behind the wall clock (the polls above paused it) catches up unpaced
    speed = 0.5  # m/s
    behind = speed * (result["end"] - moves[-1][1] + 0.02) + FOLLOW_STEP
    assert math.dist(result["target"], result["centroid"]) <= behind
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


TICKING = """
import sys
import sim.backend
from csmc.cli import main

step = sim.backend.PyBulletBackend.step

def ticking(self, dt):
    step(self, dt)
    if abs(self.now() - 0.5) < 1e-9:
        print("TICKING", flush=True)

sim.backend.PyBulletBackend.step = ticking
sys.exit(main(sys.argv[1:]))
"""


def _wait_for_line(stream, line: str, timeout: float) -> None:
    """Read `stream`'s pipe until `line` (pybullet prints its own lines there too), failing after `timeout` s.

    Raw reads of the descriptor: a buffered readline would take several lines from the pipe and hand back one,
    leaving the awaited line in its buffer while select() waits for more.
    """
    end, seen = time.monotonic() + timeout, b""
    fd = stream.fileno()
    while time.monotonic() < end:
        ready, _, _ = select.select([fd], [], [], max(0.0, end - time.monotonic()))
        chunk = os.read(fd, 65536) if ready else b""
        if ready and not chunk:
            break  # the process closed its output
        seen += chunk
        if line.encode() in seen.splitlines():
            return
    pytest.fail(f"no {line!r} within {timeout:g} s")


@pytest.mark.skipif(XDOTOOL is None, reason="xdotool is not installed (make setup installs Debian's xdotool)")
def test_closing_the_window_stops_the_run_as_ctrl_c_and_keeps_what_it_ran(display: str, tmp_path: Path) -> None:
    """Escape in the window, pybullet's way to close it, ends its physics server with it: the run stops, writes
    the ticks it ran (metrics.json: interrupted) and exits 130 saying why, instead of a traceback and nothing."""
    env = {**os.environ, "DISPLAY": display}
    out = tmp_path / "run"
    args = ["run", "corridor", "--gui", "--duration", "60", "--out", str(out), "--quiet"]
    run = subprocess.Popen(  # stdout unbuffered bytes, read raw by _wait_for_line
        [sys.executable, "-c", TICKING, *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0
    )
    try:
        _wait_for_line(run.stdout, "TICKING", 120.0)  # the run is under way: loading took 1.2-5.1 s here
        found = subprocess.run(
            [XDOTOOL, "search", "--name", "Bullet"], env=env, capture_output=True, text=True, timeout=60
        )
        subprocess.run([XDOTOOL, "key", "--window", found.stdout.split()[0], "Escape"], env=env, check=True)
        _, raw = run.communicate(timeout=60)
    finally:
        run.kill()
    err = raw.decode(errors="replace")
    assert run.returncode == 130, err[-2000:]
    said = re.search(r"csmc run: pybullet's window was closed at t = ([0-9.]+) s; the robots were stopped", err)
    assert said, err[-2000:]
    t = float(said[1])
    m = json.loads((out / "metrics.json").read_text())
    assert m["interrupted"] is True and m["duration"] == pytest.approx(t, abs=0.005) and 0 < t < 60
    rows = (out / "trajectory.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 * (round(t * 50) + 1)  # a header, then every whole tick's row for each robot
