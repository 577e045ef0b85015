"""`csmc inspect-scan`: a run's per-robot and fused scans in the leader frame, coloured as in Fig. 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from csmc.perception.fusion import project_scans, scan_points
from csmc.scanlog import ScanFrame, load_frames
from csmc.scenario import RobotSpec
from csmc.termination import import_held

o3d = import_held("open3d")  # its import turned a Ctrl-C into an ImportError

# Fig. 2: robot 1 blue, robot 2 green, robot 3 red; robots 4-6 orange, purple, cyan; then again from blue
ROBOT_COLOURS = (
    (0.15, 0.35, 1.0),
    (0.1, 0.85, 0.2),
    (1.0, 0.15, 0.1),
    (1.0, 0.6, 0.0),
    (0.7, 0.2, 0.9),
    (0.0, 0.8, 0.8),
)
FUSED_COLOUR = (1.0, 1.0, 1.0)
LEADER_COLOUR = (0.6, 0.6, 0.6)
BACKGROUND = (0.0, 0.0, 0.0, 1.0)
FOOTPRINT = RobotSpec.model_fields["footprint_radius"].default  # m, for a run whose scenario.json is not beside it
IMAGE_SIZE = (1280, 960)  # pixels of the PNG's plot area, open3d's render of it


def robot_colour(i: int) -> tuple[float, float, float]:
    """Robot i's colour (0-based): the render, the figure's circles and its legend all take it from here."""
    return ROBOT_COLOURS[i % len(ROBOT_COLOURS)]


@dataclass(frozen=True, eq=False)
class SceneCloud:
    """What one inspection shows, all in the leader frame: robots' returns, fused cloud, robot positions."""

    stamp: float
    scale: float
    robot_points: list[np.ndarray]
    fused_points: np.ndarray
    robots: np.ndarray
    name: str = ""
    footprint: float = FOOTPRINT

    @property
    def placed(self) -> np.ndarray:
        """Which robots have a position (n,): one whose pose was lost has no place in the picture."""
        return np.isfinite(self.robots).all(axis=1)


def pick_frame(frames: list[ScanFrame], time: float | None) -> ScanFrame:
    """The frame nearest `time`, or without one the tightest moment of the run (smallest s)."""
    if time is None:
        return min(frames, key=lambda f: f.scale)
    first, last = min(f.stamp for f in frames), max(f.stamp for f in frames)
    step = (last - first) / (len(frames) - 1) if len(frames) > 1 else 0.0  # a scan period: nearest is beside it
    if not first - step <= time <= last + step:
        raise ValueError(f"--time {time:g}: the run's scans span {first:.2f}-{last:.2f} s; expected a time within them")
    return min(frames, key=lambda f: abs(f.stamp - time))


def _run_record(run: Path) -> tuple[str, float]:
    """The run's name and footprint radius from the scenario.json beside its scans, for the picture's title and
    the robots' circles; without a readable one the directory's name and the default footprint."""
    run_dir = run if run.is_dir() else run.parent
    try:
        record = json.loads((run_dir / "scenario.json").read_text())
        return str(record["name"]), float(record["robot"]["footprint_radius"])
    except (OSError, ValueError, KeyError, TypeError):
        return run_dir.resolve().name, FOOTPRINT


def scene(run_dir: str | Path, time: float | None = None) -> SceneCloud:
    frames, offset = load_frames(run_dir)
    f = pick_frame(frames, time)
    robot_points = project_scans(f.scans, f.poses, f.leader, offset)
    c, s = np.cos(f.leader.theta), np.sin(f.leader.theta)
    rel = np.array([[p.x - f.leader.x, p.y - f.leader.y] for p in f.poses]) @ np.array([[c, -s], [s, c]])
    fused = f.cloud if len(f.cloud) else scan_points(f.fused)
    name, footprint = _run_record(Path(run_dir))
    return SceneCloud(f.stamp, f.scale, robot_points, np.asarray(fused), rel, name, footprint)


def _cloud(points: np.ndarray, colour: tuple[float, float, float], z: float = 0.0) -> o3d.geometry.PointCloud:
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.column_stack((points, np.full(len(points), z)))))
    pc.paint_uniform_color(colour)
    return pc


def _marker(xy: np.ndarray, colour: tuple[float, float, float], radius: float) -> o3d.geometry.LineSet:
    a = np.linspace(0, 2 * np.pi, 25)
    pts = np.column_stack((xy[0] + radius * np.cos(a), xy[1] + radius * np.sin(a), np.zeros_like(a)))
    lines = np.column_stack((np.arange(24), np.arange(1, 25)))
    ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(pts), o3d.utility.Vector2iVector(lines))
    ls.paint_uniform_color(colour)
    return ls


def geometries(sc: SceneCloud) -> list[tuple[str, o3d.geometry.Geometry]]:
    """Robots' returns below the fused cloud: drawn larger, their colours ring the white fused points."""
    out: list[tuple[str, o3d.geometry.Geometry]] = []
    for i, pts in enumerate(sc.robot_points):
        colour = robot_colour(i)
        out.append((f"robot{i + 1}", _cloud(pts, colour, -0.01)))
        if sc.placed[i]:
            out.append((f"robot{i + 1}_body", _marker(sc.robots[i], colour, sc.footprint)))
    out.append(("fused", _cloud(sc.fused_points, FUSED_COLOUR, 0.01)))
    out.append(("leader", _marker(np.zeros(2), LEADER_COLOUR, 0.08)))
    return out


def offscreen_available() -> bool:
    """Probe open3d's offscreen renderer in a child process: without a Vulkan device it may abort."""
    probe = "from open3d.visualization import rendering; rendering.OffscreenRenderer(8, 8).render_to_image()"
    try:
        return subprocess.run([sys.executable, "-c", probe], capture_output=True, timeout=60).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def _extent(sc: SceneCloud) -> tuple[np.ndarray, float]:
    pts = np.vstack([*sc.robot_points, sc.fused_points, sc.robots[sc.placed], np.zeros((1, 2))])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return (lo + hi) / 2, float(max(hi - lo) / 2 + 0.5)


def _frame(sc: SceneCloud, size: tuple[int, int]) -> tuple[float, float, float, float]:
    """Centre (x, y) and half extents (along y, along x) of the box around everything drawn, at `size`'s aspect."""
    (cx, cy), half = _extent(sc)
    return cx, cy, half * size[0] / size[1], half


def view(sc: SceneCloud, size: tuple[int, int] = IMAGE_SIZE) -> tuple[float, float, float, float]:
    """The leader-frame box the picture shows, as matplotlib's extent (y left, y right, x bottom, x top): x up
    and y to the left, as the leader sees it."""
    cx, cy, wide, half = _frame(sc, size)
    return cy + wide, cy - wide, cx - half, cx + half


def render_open3d(sc: SceneCloud, size: tuple[int, int] = IMAGE_SIZE) -> np.ndarray:
    """The scene drawn by open3d's offscreen renderer, looking down on the leader frame over `view`: an RGB
    array whose colours are the palette's own (Filament's post-processing would tone-map them)."""
    from open3d.visualization import rendering

    r = rendering.OffscreenRenderer(*size)
    r.scene.set_background(BACKGROUND)
    r.scene.view.set_post_processing(False)
    points = rendering.MaterialRecord()
    points.shader, points.point_size = "defaultUnlit", 7.0
    fused = rendering.MaterialRecord()
    fused.shader, fused.point_size = "defaultUnlit", 3.0
    for name, g in geometries(sc):
        if not isinstance(g, o3d.geometry.LineSet):  # the circles: Filament draws lines 1 px wide, figure() draws them
            r.scene.add_geometry(name, g, fused if name == "fused" else points)
    cx, cy, wide, half = _frame(sc, size)
    r.scene.camera.set_projection(rendering.Camera.Projection.Ortho, -wide, wide, -half, half, 0.1, 100.0)
    # from above (+z) with +x up, the camera's right is -y: +y on the left, as view() says
    r.scene.camera.look_at([cx, cy, 0.0], [cx, cy, 20.0], [1.0, 0.0, 0.0])
    return np.asarray(r.render_to_image())[..., :3]


def figure(sc: SceneCloud, image: np.ndarray | None = None):
    """The labelled picture: open3d's render placed on metre axes, or (without one) the same scene drawn by
    matplotlib; a title with the run, time and scale, a legend of the robots' colours, axes in the leader frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    dpi = 160
    fig, ax = plt.subplots(figsize=(IMAGE_SIZE[0] / dpi * 1.15, IMAGE_SIZE[1] / dpi * 1.15), dpi=dpi)
    fig.patch.set_facecolor("black")
    ax.set_facecolor("black")
    extent = view(sc)
    colours = [robot_colour(i) for i in range(len(sc.robot_points))]
    if image is not None:
        ax.imshow(image, extent=extent, interpolation="nearest")
    else:
        for colour, pts in zip(colours, sc.robot_points, strict=True):
            ax.scatter(pts[:, 1], pts[:, 0], s=14, color=colour, linewidths=0)
        ax.scatter(sc.fused_points[:, 1], sc.fused_points[:, 0], s=2, color=FUSED_COLOUR, linewidths=0)
    for colour, xy, placed in zip(colours, sc.robots, sc.placed, strict=True):
        if placed:
            ax.add_patch(plt.Circle((xy[1], xy[0]), sc.footprint, fill=False, color=colour, lw=1.5))
    ax.add_patch(plt.Circle((0.0, 0.0), 0.08, fill=False, color=LEADER_COLOUR, lw=1.5))
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    title = f"{sc.name}: " if sc.name else ""
    ax.set_title(f"{title}t = {sc.stamp:.2f} s, scale s = {sc.scale:.3f}", color="white")
    ax.set_xlabel("y (m), leader frame, left positive", color="white")
    ax.set_ylabel("x (m), leader frame, ahead", color="white")
    ax.tick_params(colors="white")
    for spine in ax.spines.values():
        spine.set_color("white")
    handles = [Line2D([], [], ls="", marker="o", color=c, label=f"robot {i + 1}") for i, c in enumerate(colours)]
    handles += [
        Line2D([], [], ls="", marker="o", markersize=3, color=FUSED_COLOUR, label="fused"),
        Line2D([], [], ls="", marker="o", fillstyle="none", color=LEADER_COLOUR, label="leader"),
    ]
    ax.legend(
        handles=handles,
        facecolor="black",
        edgecolor="white",
        labelcolor="white",
        fontsize=8,
        loc="upper left",
        bbox_to_anchor=(1.01, 1.0),
        borderaxespad=0.0,
    )
    fig.tight_layout()
    return fig


def write_png(sc: SceneCloud, png: Path, image: np.ndarray | None = None) -> None:
    import matplotlib.pyplot as plt

    fig = figure(sc, image)
    try:
        fig.savefig(png, facecolor="black")
    finally:
        plt.close(fig)


EMPTY_PLY = (
    "ply\nformat ascii 1.0\nelement vertex 0\nproperty double x\nproperty double y\nproperty double z\nend_header\n"
)


def write_ply(sc: SceneCloud, ply: Path) -> None:
    """The fused cloud as PLY; an empty one (nothing but the robots in range) too, which open3d refuses to write."""
    if not len(sc.fused_points):
        ply.write_text(EMPTY_PLY)
    elif not o3d.io.write_point_cloud(str(ply), _cloud(sc.fused_points, FUSED_COLOUR)):
        raise OSError(f"{ply}: open3d could not write the point cloud")


def show(sc: SceneCloud) -> None:
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        raise RuntimeError("--show needs a display (DISPLAY or WAYLAND_DISPLAY); use --png for a headless image")
    o3d.visualization.draw_geometries([g for _, g in geometries(sc)], window_name=f"fused scan, t = {sc.stamp:.2f} s")


def _check_output(path: Path, suffix: str) -> None:
    """Refuse, before any rendering, a path the file cannot go to (open3d picks the format by the suffix)."""
    if path.suffix.lower() != suffix:
        raise ValueError(f"{path}: expected a file name ending in {suffix}")
    if path.is_dir():
        raise ValueError(f"{path}: is a directory; expected a {suffix} file name")
    if not path.parent.is_dir():
        raise ValueError(f"{path}: no directory {path.parent}; expected a {suffix} file in an existing directory")


def inspect(run_dir: Path, time: float | None, png: Path | None, ply: Path | None, show_window: bool) -> list[str]:
    """Do what was asked; return the lines to print."""
    for path, suffix in ((png, ".png"), (ply, ".ply")):
        if path is not None:
            _check_output(path, suffix)
    sc = scene(run_dir, time)
    said = [f"frame t = {sc.stamp:.2f} s, scale s = {sc.scale:.3f}, {len(sc.fused_points)} fused points"]
    if png is not None:
        if offscreen_available():
            write_png(sc, png, render_open3d(sc))
            said.append(f"wrote {png} (open3d offscreen renderer)")
        else:
            write_png(sc, png)
            said.append(f"wrote {png} with matplotlib: no Vulkan device for open3d's offscreen renderer here")
    if ply is not None:
        write_ply(sc, ply)
        empty = "" if len(sc.fused_points) else ": nothing but the robots within range"
        said.append(f"wrote {ply} ({len(sc.fused_points)} points{empty}, leader frame, z = 0)")
    if show_window:
        show(sc)
    return said
