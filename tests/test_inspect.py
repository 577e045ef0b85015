"""`csmc inspect-scan`: scans recorded by a run, rendered as in Fig. 2, exported as PLY."""

import numpy as np
import open3d as o3d
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from csmc.cli import main
from csmc.perception import inspect as insp
from csmc.runner import run
from csmc.scanlog import load_frames
from tests.conftest import make_scenario

WALLS = {
    "bounds": [[-2, -3], [22, 3]],
    "walls": [{"from": [-1, 0.9], "to": [21, 0.9]}, {"from": [-1, -0.9], "to": [21, -0.9]}],
}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("scanrun")
    scenario = make_scenario(map=WALLS, duration=4, start={})
    run(scenario, "kinematic", out)
    return out


def test_run_records_scans_at_the_lidar_rate(run_dir):
    frames, offset = load_frames(run_dir)
    stamps = np.array([f.stamp for f in frames])
    assert len(frames) == 40 and np.allclose(np.diff(stamps), 0.1)
    f = frames[10]
    assert len(f.scans) == 3 and all(len(s.ranges) == 360 for s in f.scans)
    assert np.isfinite(f.fused.ranges).any() and f.fused.frame == "leader"
    assert offset.as_tuple() == (0.0, 0.0, 0.0)


def _colour_pixels(png):
    """Pixels by hue: renderers tone-map, so classify by the dominant channel, not exact values."""
    img = np.asarray(o3d.io.read_image(str(png))).astype(int)[..., :3]
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return {
        "blue": int(((b > r + 50) & (b > g + 20)).sum()),
        "green": int(((g > r + 50) & (g > b + 50)).sum()),
        "red": int(((r > g + 80) & (r > b + 80)).sum()),
        "white": int(((img.min(axis=-1) > 190) & (img.max(axis=-1) - img.min(axis=-1) < 30)).sum()),
    }


@pytest.mark.parametrize("renderer", ["open3d", "matplotlib"])
def test_png_shows_each_robot_in_its_colour_and_the_fused_scan(run_dir, tmp_path, monkeypatch, renderer):
    if renderer == "open3d" and not insp.offscreen_available():
        pytest.skip("no Vulkan device for open3d's offscreen renderer on this machine")
    if renderer == "matplotlib":
        monkeypatch.setattr(insp, "offscreen_available", lambda: False)
    png = tmp_path / "scan.png"
    said = insp.inspect(run_dir, 2.0, png, None, False)
    assert renderer in said[-1] and said[0].startswith("frame t = 2.00 s")
    pixels = _colour_pixels(png)
    assert all(n > 20 for n in pixels.values()), pixels


def _lone_points() -> insp.SceneCloud:
    """Robot 3's one return at x = 1.5, y = 0.8 (ahead and to the left), a white fused point at x = -0.5, y = -1."""
    return insp.SceneCloud(
        1.0,
        0.9,
        [np.empty((0, 2)), np.empty((0, 2)), np.array([[1.5, 0.8]])],
        np.array([[-0.5, -1.0]]),
        np.full((3, 2), np.nan),
    )


def test_open3d_draws_each_point_where_the_figures_metre_axes_put_it_in_the_palettes_own_colour():
    """The render and the axes it is placed on agree: a point's pixel is its leader-frame position through view()
    (x up, y to the left), and its colour is the palette's, not Filament's tone-mapped one."""
    if not insp.offscreen_available():
        pytest.skip("no Vulkan device for open3d's offscreen renderer on this machine")
    sc = _lone_points()
    image = insp.render_open3d(sc)
    h, w = image.shape[:2]
    y_left, y_right, x_bottom, x_top = insp.view(sc, (w, h))
    red = np.round(255 * np.array(insp.ROBOT_COLOURS[2])).astype(int)
    for (x, y), colour in (((1.5, 0.8), red), ((-0.5, -1.0), np.array([255, 255, 255]))):
        rows, cols = np.nonzero((np.abs(image.astype(int) - colour) <= 2).all(axis=-1))
        assert len(rows) >= 4, colour  # a point 7 px (returns) or 3 px (fused) wide
        want = ((x_top - x) / (x_top - x_bottom) * h, (y_left - y) / (y_left - y_right) * w)
        assert abs(rows.mean() - want[0]) < 3 and abs(cols.mean() - want[1]) < 3, (rows.mean(), cols.mean(), want)


def test_the_figure_names_the_run_and_draws_the_scenarios_footprint(tmp_path):
    """Title: the run's name, time and scale; legend: every robot's colour, the fused cloud, the leader; the
    robots' circles at the scenario's footprint radius, read from the scenario.json beside the scans."""
    scenario = make_scenario(map=WALLS, duration=1, start={}, name="narrow", robot={"footprint_radius": 0.2})
    run(scenario, "kinematic", tmp_path)
    sc = insp.scene(tmp_path / "scans.npz")
    assert (sc.name, sc.footprint) == ("narrow", 0.2)
    fig = insp.figure(sc)
    try:
        ax = fig.axes[0]
        assert ax.get_title().startswith(f"narrow: t = {sc.stamp:.2f} s, scale s = {sc.scale:.3f}")
        assert "leader frame" in ax.get_xlabel() and "leader frame" in ax.get_ylabel()
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert labels == ["robot 1", "robot 2", "robot 3", "fused", "leader"]
        radii = sorted(round(c.get_radius(), 6) for c in ax.patches)
        assert radii == [0.08, 0.2, 0.2, 0.2]
        assert (*ax.get_xlim(), *ax.get_ylim()) == pytest.approx(insp.view(sc))
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)


def test_ply_holds_the_fused_cloud_in_the_leader_frame(run_dir, tmp_path):
    ply = tmp_path / "fused.ply"
    insp.inspect(run_dir, 2.0, None, ply, False)
    pts = np.asarray(o3d.io.read_point_cloud(str(ply)).points)
    frames, _ = load_frames(run_dir)
    frame = insp.pick_frame(frames, 2.0)
    np.testing.assert_allclose(pts[:, :2], frame.cloud, atol=1e-6)
    lateral = np.abs(pts[:, 1])
    assert np.all(np.abs(lateral - 0.85) < 0.05)  # both walls' faces, 0.85 m either side of the leader


def test_a_frame_with_no_fused_points_is_written_as_an_empty_ply_open3d_reads(tmp_path):
    out = tmp_path / "open"
    far = {"bounds": [[-2, -30], [22, 30]], "walls": [{"from": [-1, 25], "to": [21, 25]}]}  # beyond the 8 m range
    run(make_scenario(map=far, duration=1, start={}), "kinematic", out)
    ply = tmp_path / "empty.ply"
    said = insp.inspect(out, None, None, ply, False)
    assert "0 fused points" in said[0] and "0 points: nothing but the robots within range" in said[1]
    cloud = o3d.io.read_point_cloud(str(ply))
    assert len(cloud.points) == 0 and ply.read_text().startswith("ply\n")


def test_the_scans_file_itself_is_taken_as_its_run_directory(run_dir, tmp_path, capsys):
    by_dir, by_file = tmp_path / "d.ply", tmp_path / "f.ply"
    assert main(["inspect-scan", str(run_dir), "--ply", str(by_dir)]) == 0
    assert main(["inspect-scan", str(run_dir / "scans.npz"), "--ply", str(by_file)]) == 0
    assert by_file.read_bytes() == by_dir.read_bytes()


def test_a_torn_or_foreign_scans_file_is_a_clear_error(run_dir, tmp_path, capsys):
    good = (run_dir / "scans.npz").read_bytes()
    (tmp_path / "scans.npz").write_bytes(good[: len(good) // 2])  # a run killed while saving, before the rename
    assert main(["inspect-scan", str(tmp_path), "--ply", str(tmp_path / "x.ply")]) == 2
    assert f"{tmp_path / 'scans.npz'}: not a scans.npz archive written by `csmc run`" in capsys.readouterr().err
    (tmp_path / "scans.npz").write_text("t,robot\n0,0\n")  # a text file under the name
    assert main(["inspect-scan", str(tmp_path / "scans.npz"), "--ply", str(tmp_path / "x.ply")]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'scans.npz'}: not a scans.npz archive written by `csmc run`" in err and "pickle" not in err
    with np.load(run_dir / "scans.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    np.savez(tmp_path / "scans.npz", **{k: v for k, v in arrays.items() if k != "scan_meta"})
    assert main(["inspect-scan", str(tmp_path), "--ply", str(tmp_path / "x.ply")]) == 2
    assert "missing scan_meta; expected the arrays" in capsys.readouterr().err
    np.savez(tmp_path / "scans.npz", **{**arrays, "poses": arrays["poses"][:, :1]})
    assert main(["inspect-scan", str(tmp_path), "--ply", str(tmp_path / "x.ply")]) == 2
    assert "ranges has shape" in capsys.readouterr().err
    np.savez(tmp_path / "scans.npz", **{**arrays, "cloud_index": arrays["cloud_index"].astype(float)})
    assert main(["inspect-scan", str(tmp_path), "--ply", str(tmp_path / "x.ply")]) == 2
    assert "cloud_index holds float64; expected whole-number offsets" in capsys.readouterr().err
    none = {
        k: v[:0]
        for k, v in arrays.items()
        if k in ("stamp", "scale", "leader", "poses", "ranges", "scan_meta", "fused")
    }
    np.savez(
        tmp_path / "scans.npz", **{**arrays, **none, "cloud_index": np.zeros(1, int), "cloud": arrays["cloud"][:0]}
    )
    assert main(["inspect-scan", str(tmp_path), "--ply", str(tmp_path / "x.ply")]) == 2
    assert "no frames; expected at least one" in capsys.readouterr().err
    assert not list(run_dir.glob("*.part")), "save() leaves no partial file behind"


@pytest.mark.parametrize(
    ("flag", "name", "expect"),
    [
        ("--png", "nodir/f.png", "no directory"),
        ("--png", "f", "expected a file name ending in .png"),
        ("--ply", "f.png", "expected a file name ending in .ply"),
        ("--png", "d.png", "is a directory"),
    ],
)
def test_an_output_path_the_file_cannot_go_to_is_refused_before_rendering(
    run_dir, tmp_path, capsys, flag, name, expect
):
    (tmp_path / "d.png").mkdir()
    assert main(["inspect-scan", str(run_dir), flag, str(tmp_path / name)]) == 2
    assert expect in capsys.readouterr().err
    assert not (tmp_path / "nodir").exists() and not (tmp_path / "f").exists()


def test_a_time_that_is_not_a_number_is_refused(run_dir, capsys):
    with pytest.raises(SystemExit):
        main(["inspect-scan", str(run_dir), "--ply", "x.ply", "--time", "nan"])
    assert "expected a time >= 0 in s, got 'nan'" in capsys.readouterr().err


def test_default_frame_is_the_tightest_and_errors_are_clear(run_dir, tmp_path, capsys):
    frames, _ = load_frames(run_dir)
    assert insp.pick_frame(frames, None).scale == min(f.scale for f in frames)
    assert main(["inspect-scan", str(tmp_path)]) == 2
    assert "expected at least one of --png" in capsys.readouterr().err
    assert main(["inspect-scan", str(tmp_path), "--png", str(tmp_path / "x.png")]) == 2
    assert "no recorded scans" in capsys.readouterr().err
    assert main(["inspect-scan", str(tmp_path / "nodir"), "--png", str(tmp_path / "x.png")]) == 2
    assert "nodir: no such run directory or file; expected a directory written by `csmc run`, or the scans.npz in" in (
        capsys.readouterr().err
    )
    last = max(f.stamp for f in frames)
    assert main(["inspect-scan", str(run_dir), "--ply", str(tmp_path / "x.ply"), "--time", "1000"]) == 2
    assert f"--time 1000: the run's scans span 0.00-{last:.2f} s" in capsys.readouterr().err
    assert insp.pick_frame(frames, last + 0.05).stamp == last, "beside the last scan is the last scan"
    monkeypatch_env = {"DISPLAY": "", "WAYLAND_DISPLAY": ""}
    import os

    old = {k: os.environ.pop(k, None) for k in monkeypatch_env}
    try:
        assert main(["inspect-scan", str(run_dir), "--show"]) == 2
        assert "needs a display" in capsys.readouterr().err
    finally:
        os.environ.update({k: v for k, v in old.items() if v is not None})


def test_a_frame_with_a_robot_whose_pose_was_lost_still_renders_the_others(tmp_path):
    """A run goes on when one robot's pose turns NaN (docs/perception.md); its frames show the rest."""
    sc = insp.SceneCloud(
        1.0,
        0.8,
        [np.array([[1.0, 0.85], [1.2, -0.85]]), np.empty((0, 2))],
        np.array([[1.1, 0.85]]),
        np.array([[0.5, 0.0], [np.nan, np.nan]]),
    )
    centre, half = insp._extent(sc)
    assert np.isfinite(centre).all() and np.isfinite(half) and half < 2.0
    names = [n for n, _ in insp.geometries(sc)]
    assert "robot1_body" in names and "robot2_body" not in names and "robot2" in names
    png = tmp_path / "lost.png"
    insp.write_png(sc, png)
    pixels = _colour_pixels(png)
    assert pixels["blue"] > 20 and pixels["white"] > 20, pixels


def test_a_run_without_scans_into_a_used_directory_leaves_no_earlier_scans_behind(run_dir, tmp_path):
    import shutil

    out = tmp_path / "reused"
    shutil.copytree(run_dir, out)
    run(make_scenario(duration=0.2), "kinematic", out)  # open ground: no LiDAR, no scans
    assert not (out / "scans.npz").exists()
    with pytest.raises(FileNotFoundError, match="scans"):
        load_frames(out)


def test_saved_frames_load_back_as_they_were_recorded(tmp_path):
    """Every field of every frame round-trips: range limits in order, each frame's scale, leader and cloud, and a
    robot that had no scan that tick stays without one."""
    from csmc.scanlog import ScanFrame, ScanRecorder
    from csmc.types import LaserScan, Pose2D

    def scan(k, i):
        return LaserScan(0.1 * k, f"robot{i}", -3.0, 0.5, 0.12 + i, 8.0 - k, np.arange(4.0) + k + i)

    recorder = ScanRecorder(Pose2D(0.1, 0.0, 0.2))
    for k in range(3):
        recorder.add(
            ScanFrame(
                0.1 * k,
                1.0 - 0.1 * k,
                Pose2D(k, -k, 0.3 * k),
                [Pose2D(k, i, 0.0) for i in range(2)],
                [scan(k, 0), None if k == 1 else scan(k, 1)],
                LaserScan(0.1 * k, "leader", -3.1, 0.25, 0.05, 6.0, np.full(8, 2.0 + k)),
                np.full((k + 1, 2), float(k)),
            )
        )
    recorder.save(tmp_path)
    frames, offset = load_frames(tmp_path)
    assert offset == Pose2D(0.1, 0.0, 0.2) and len(frames) == 3
    for got, want in zip(frames, recorder.frames, strict=True):
        assert (got.stamp, got.scale, got.leader, got.poses) == (want.stamp, want.scale, want.leader, want.poses)
        np.testing.assert_array_equal(got.cloud, want.cloud)
        assert (got.fused.angle_min, got.fused.angle_increment, got.fused.range_min, got.fused.range_max) == (
            -3.1,
            0.25,
            0.05,
            6.0,
        )
        np.testing.assert_array_equal(got.fused.ranges, want.fused.ranges)
        for g, w in zip(got.scans, want.scans, strict=True):
            if w is None:
                assert g is None
                continue
            assert (g.angle_min, g.angle_increment, g.range_min, g.range_max) == (
                w.angle_min,
                w.angle_increment,
                w.range_min,
                w.range_max,
            )
            np.testing.assert_array_equal(g.ranges, w.ranges)


def _rank_added(a):
    """poses with a trailing axis: (T, n, 3, 1), which unpacking by row would misread."""
    return {"poses": a["poses"][..., None]}


def _index_from_one(a):
    """cloud_index starting at 1: the first frame's cloud would lose its first point."""
    index = a["cloud_index"].copy()
    index[0] = 1
    return {"cloud_index": index}


def _index_falling(a):
    """cloud_index at the cloud's end after one frame, then falling: the next frames' slices would run backwards."""
    index = a["cloud_index"].copy()
    index[1] = index[-1]
    return {"cloud_index": index}


@pytest.mark.parametrize(
    ("edit", "expect"),
    [
        (_rank_added, r"poses has shape \(40, 3, 3, 1\); expected \(T, n, 3\)"),
        (_index_from_one, r"cloud_index: expected offsets rising from 0 to"),
        (_index_falling, r"cloud_index: expected offsets rising from 0 to"),
    ],
)
def test_a_scans_file_whose_arrays_do_not_fit_together_is_refused_naming_the_array(run_dir, tmp_path, edit, expect):
    """load_frames slices the cloud by cloud_index and unpacks poses by row: either out of shape would misread."""
    with np.load(run_dir / "scans.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    assert arrays["cloud_index"][1] > 0 and arrays["cloud_index"][2] < arrays["cloud_index"][-1]
    np.savez(tmp_path / "scans.npz", **{**arrays, **edit(arrays)})
    with pytest.raises(ValueError, match=expect):
        load_frames(tmp_path)


@settings(max_examples=200, deadline=None)
@given(
    st.integers(1, 6),
    st.floats(0.0, 10.0),
    st.floats(0.05, 1.0),
    st.floats(-2.0, 2.0),
)
def test_time_picks_the_nearest_scan_within_a_scan_period_of_the_recording(n, first, period, where):
    """--time T takes the scan nearest T, before or after it, and refuses a T more than a scan period outside the
    recorded span (docs/perception.md)."""
    from types import SimpleNamespace

    frames = [SimpleNamespace(stamp=first + k * period, scale=1.0) for k in range(n)]
    last = frames[-1].stamp
    t = first + where * (last - first + period)
    step = period if n > 1 else 0.0
    assume(abs(t - (last + step)) > 1e-9 and abs(t - (first - step)) > 1e-9)
    if first - step <= t <= last + step:
        got = insp.pick_frame(frames, t)
        assert abs(got.stamp - t) == pytest.approx(min(abs(f.stamp - t) for f in frames))
    else:
        with pytest.raises(ValueError, match=r"the run's scans span"):
            insp.pick_frame(frames, t)


def test_the_robots_are_placed_in_the_leader_frame_of_a_turned_leader(tmp_path):
    """x ahead of the leader and y to its left: with the leader facing +y, a robot at +y is ahead, one at -x left."""
    from csmc.scanlog import ScanFrame, ScanRecorder
    from csmc.types import LaserScan, Pose2D

    ranges = np.full(4, 2.0)
    recorder = ScanRecorder(Pose2D(0.0, 0.0, 0.0))
    recorder.add(
        ScanFrame(
            0.0,
            1.0,
            Pose2D(1.0, 2.0, np.pi / 2),
            [Pose2D(1.0, 3.0, 0.0), Pose2D(0.0, 2.0, 0.0)],
            [LaserScan(0.0, f"robot{i}", -3.0, 1.5, 0.12, 8.0, ranges) for i in range(2)],
            LaserScan(0.0, "leader", -3.0, 1.5, 0.12, 8.0, ranges),
            np.zeros((1, 2)),
        )
    )
    recorder.save(tmp_path)
    np.testing.assert_allclose(insp.scene(tmp_path).robots, [[1.0, 0.0], [0.0, 1.0]], atol=1e-12)


def test_a_frame_whose_filter_kept_no_point_shows_the_fused_scans_returns(tmp_path):
    """open3d's outlier removal drops every point of a perfectly regular cloud: the picture then shows the fused
    scan's returns unfiltered (docs/perception.md), not an empty frame; each is its range along its beam."""
    from csmc.scanlog import ScanFrame, ScanRecorder
    from csmc.types import LaserScan, Pose2D

    ranges = np.array([2.0, 1.0, 3.0, np.inf])
    scan = LaserScan(0.0, "leader", -3.0, 1.5, 0.12, 8.0, ranges)
    recorder = ScanRecorder(Pose2D(0.0, 0.0, 0.0))
    recorder.add(ScanFrame(0.0, 1.0, Pose2D(0.5, -1.0, 0.7), [Pose2D(0.0, 0.0, 0.0)], [scan], scan, np.zeros((0, 2))))
    recorder.save(tmp_path)
    a = np.array([-3.0, -1.5, 0.0])
    returns = ranges[:3, None] * np.column_stack((np.cos(a), np.sin(a)))  # the fused scan is in the leader frame
    np.testing.assert_allclose(insp.scene(tmp_path).fused_points, returns)


def test_an_unreadable_scenario_json_falls_back_to_the_directory_name_and_default_footprint(tmp_path):
    """The record only names the picture and sizes the circles: a broken one must not stop the inspection."""
    for text in ("{", '{"name": "x", "robot": {"footprint_radius": "wide"}}'):
        (tmp_path / "scenario.json").write_text(text)
        assert insp._run_record(tmp_path) == (tmp_path.name, insp.FOOTPRINT)


def test_show_opens_its_window_on_a_wayland_display_alone(monkeypatch):
    """A display is DISPLAY or WAYLAND_DISPLAY, as the refusal without one says."""
    opened = []
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.setenv("WAYLAND_DISPLAY", "wayland-0")
    monkeypatch.setattr(o3d.visualization, "draw_geometries", lambda g, **kw: opened.append(len(g)))
    insp.show(_two_robot_scene())
    assert opened and opened[0] > 0


def test_the_view_has_the_images_aspect_and_holds_everything_drawn():
    """open3d's render is placed on the view with equal metre axes: another aspect would stretch its pixels."""
    sc = _two_robot_scene()
    for size in (insp.IMAGE_SIZE, (400, 100)):  # landscape, as every picture drawn is
        left, right, bottom, top = insp.view(sc, size)
        assert (left - right) / (top - bottom) == pytest.approx(size[0] / size[1])
        pts = np.vstack([*sc.robot_points, sc.fused_points, sc.robots])
        assert (pts[:, 1] <= left).all() and (pts[:, 1] >= right).all()
        assert (pts[:, 0] >= bottom).all() and (pts[:, 0] <= top).all()


def test_an_output_name_with_an_upper_case_suffix_is_taken(tmp_path):
    """OUT.PNG and OUT.PLY are PNG and PLY names to matplotlib and open3d alike."""
    sc = _two_robot_scene()
    png, ply = tmp_path / "OUT.PNG", tmp_path / "OUT.PLY"
    insp._check_output(png, ".png")
    insp._check_output(ply, ".ply")
    insp.write_png(sc, png)
    insp.write_ply(sc, ply)
    assert png.read_bytes()[:4] == b"\x89PNG" and len(o3d.io.read_point_cloud(str(ply)).points) == 1


def _two_robot_scene():
    return insp.SceneCloud(
        1.0,
        0.8,
        [np.array([[1.0, 0.85], [1.2, -0.85]]), np.array([[-0.5, 2.0]])],
        np.array([[1.1, 0.85]]),
        np.array([[0.5, 0.3], [-0.4, -0.6]]),
    )


def test_robots_past_the_sixth_start_the_palette_again_alike_in_render_circles_and_legend():
    """Eight robots: robot 7 is robot 1's blue and robot 8 robot 2's green (docs/perception.md), and each robot's
    colour is the same in open3d's clouds and markers, the figure's circles and its legend."""
    n = 8
    sc = insp.SceneCloud(
        1.0,
        1.0,
        [np.array([[2.0, 0.1 * i]]) for i in range(n)],
        np.empty((0, 2)),
        np.column_stack((np.zeros(n), np.linspace(-1.4, 1.4, n))),
    )
    palette = [tuple(c) for c in insp.ROBOT_COLOURS]
    assert len(set(palette)) == 6 and palette[0][2] == 1.0 > palette[0][0]  # six colours, robot 1 blue
    want = [*palette, palette[0], palette[1]]
    drawn = dict(insp.geometries(sc))
    for i in range(n):
        cloud = np.asarray(drawn[f"robot{i + 1}"].colors)
        ring = np.asarray(drawn[f"robot{i + 1}_body"].colors)
        np.testing.assert_allclose(cloud, np.tile(want[i], (len(cloud), 1)))
        np.testing.assert_allclose(ring, np.tile(want[i], (len(ring), 1)))
    fig = insp.figure(sc)
    try:
        ax = fig.axes[0]
        circles = sorted((p for p in ax.patches if p.get_radius() == sc.footprint), key=lambda p: p.center[0])
        np.testing.assert_allclose([c.get_edgecolor()[:3] for c in circles], want)  # y ascending: robot order
        box = ax.get_legend()
        legend = {t.get_text(): h for t, h in zip(box.get_texts(), box.legend_handles, strict=True)}
        assert [tuple(legend[f"robot {i + 1}"].get_color()) for i in range(n)] == want
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)
