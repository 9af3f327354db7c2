"""Figures (viz.py) on small synthetic grids, and rerun recordings (record.py) read back."""

import matplotlib

matplotlib.use("Agg")  # no display in tests; set before any figure is made

import matplotlib.pyplot as plt
import numpy as np
import pytest
from rerun.chunk import RrdReader

from voxformer_edu import drawing, geometry, kitti, record, viz
from voxformer_edu.grid import VoxelGrid


CAR, ROAD, VEGETATION = 1, 9, 15


@pytest.fixture(autouse=True)
def close_figures():
    yield
    plt.close("all")


N = 32  # the small test grid is N x N x 4: 1.6 m voxels spanning the SSC volume


def small_grid():
    """A 32 x 32 x 4 grid with a few known columns."""
    g = np.zeros((N, N, 4), dtype=np.uint8)
    g[2, 5, 0] = ROAD
    g[2, 5, 2] = CAR  # highest voxel of column (2, 5)
    g[4, 1, 1] = VEGETATION
    g[4, 1, 3] = kitti.IGNORE  # ignored voxel on top of vegetation
    g[N - 1, N - 1, 0] = ROAD  # far left corner of the volume
    g[2, 6, 1] = ROAD  # behind the car, seen from the right side
    return g


# ----------------------------------------------------------------------------------------
# Pure images


def test_bev_image_pixels_are_the_highest_voxel_class():
    img = viz.bev_image(small_grid())
    assert img.shape == (N, N, 3) and img.dtype == np.uint8
    # pixel (r, c) shows column (x, y) = (X - 1 - r, Y - 1 - c)
    np.testing.assert_array_equal(img[N - 1 - 2, N - 1 - 5], kitti.CLASS_COLORS[CAR])
    np.testing.assert_array_equal(img[N - 1 - 4, N - 1 - 1], drawing.IGNORED_COLOR)
    np.testing.assert_array_equal(img[0, 0], kitti.CLASS_COLORS[ROAD])  # largest x and y: top left
    np.testing.assert_array_equal(img[N - 1, N - 1], viz.BACKGROUND_COLOR)  # empty column
    assert (np.all(img == viz.BACKGROUND_COLOR, axis=-1)).sum() == N * N - 4


def test_bev_image_hide_ignored_shows_the_voxel_below():
    img = viz.bev_image(small_grid(), hide_ignored=True)
    np.testing.assert_array_equal(img[N - 1 - 4, N - 1 - 1], kitti.CLASS_COLORS[VEGETATION])


def test_bev_image_of_bool_grid_uses_occupied_colour():
    img = viz.bev_image(small_grid() > 0, background=(0, 0, 0))
    np.testing.assert_array_equal(img[N - 1 - 2, N - 1 - 5], drawing.OCCUPIED_COLOR)
    np.testing.assert_array_equal(img[N - 1, N - 1], (0, 0, 0))


def test_side_image_shows_the_voxel_nearest_the_right_side():
    img = viz.side_image(small_grid())
    assert img.shape == (4, N, 3)
    # pixel (r, c) shows the row of voxels (x, z) = (c, Z - 1 - r); smallest y wins
    np.testing.assert_array_equal(img[4 - 1 - 1, 2], kitti.CLASS_COLORS[ROAD])  # (2, 6, 1): only voxel at x=2, z=1
    np.testing.assert_array_equal(img[4 - 1 - 2, 2], kitti.CLASS_COLORS[CAR])
    np.testing.assert_array_equal(img[4 - 1 - 1, 4], kitti.CLASS_COLORS[VEGETATION])
    np.testing.assert_array_equal(img[0, 4], drawing.IGNORED_COLOR)
    np.testing.assert_array_equal(img[0, 0], viz.BACKGROUND_COLOR)


def test_side_image_nearest_voxel_hides_the_one_behind():
    g = np.zeros((N, N, 4), dtype=np.uint8)
    g[3, 2, 0] = CAR
    g[3, 6, 0] = ROAD
    np.testing.assert_array_equal(viz.side_image(g)[3, 3], kitti.CLASS_COLORS[CAR])


def test_occupied_voxels_centres_match_geometry():
    g = small_grid()
    centres, labels = drawing.occupied_voxels(g)
    idx = np.argwhere(g > 0)
    full = VoxelGrid(g.shape, 1.6, kitti.VOX_ORIGIN).centres()
    np.testing.assert_allclose(centres, full[idx[:, 0], idx[:, 1], idx[:, 2]], rtol=1e-6)
    np.testing.assert_array_equal(labels, g[g > 0])
    centres, labels = drawing.occupied_voxels(g, hide_ignored=True)
    assert len(centres) == 5 and kitti.IGNORE not in labels
    centres, labels = drawing.occupied_voxels(g > 0)
    assert labels is None and len(centres) == 6


@pytest.mark.parametrize("shape, size", [((256, 256, 32), 0.2), ((128, 128, 16), 0.4), ((N, N, 4), 1.6)])
def test_grid_of_an_array_shape(shape, size):
    assert drawing.grid_of(shape).voxel_size == pytest.approx(size)
    assert drawing.grid_of(shape).origin == kitti.VOX_ORIGIN


def test_grid_of_rejects_a_grid_off_the_volume():
    with pytest.raises(ValueError, match="not proportioned"):
        drawing.grid_of((256, 128, 32))


# ----------------------------------------------------------------------------------------
# Figures


@pytest.mark.parametrize("shape", [(256, 256, 32), (128, 128, 16)])
def test_bev_axes_in_metres(shape):
    g = np.zeros(shape, dtype=np.uint8)
    g[0, shape[1] // 2, 0] = CAR  # just ahead of the ego car, just left of its axis
    ax = viz.bev(g)
    assert ax.get_xlim() == pytest.approx((25.6, -25.6))  # y left points left
    assert ax.get_ylim() == pytest.approx((0.0, 51.2))  # x forward points up
    shown = ax.images[0].get_array()
    assert shown.shape == (shape[0], shape[1], 3)
    np.testing.assert_array_equal(shown[-1, shape[1] // 2 - 1], kitti.CLASS_COLORS[CAR])  # bottom middle


def test_side_view_axes_in_metres():
    ax = viz.side_view(small_grid())
    assert ax.get_xlim() == pytest.approx((0.0, 51.2))
    assert ax.get_ylim() == pytest.approx((-2.0, 4.4))


def test_show_image_and_depth():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    ax = viz.show_image(image, title="cam2")
    np.testing.assert_array_equal(ax.images[0].get_array(), image)
    assert ax.get_title() == "cam2"

    depth = np.zeros((6, 8))
    depth[2, 3] = 12.5
    ax = viz.show_depth(image, depth, max_depth=50)
    overlay = ax.images[1].get_array()
    assert overlay.mask.sum() == 6 * 8 - 1 and overlay[2, 3] == 12.5  # depth 0 is transparent
    assert ax.images[1].get_clim() == (0.0, 50)
    colorbar_axes = [a for a in ax.figure.axes if a is not ax]
    assert len(colorbar_axes) == 1 and colorbar_axes[0].get_ylabel() == "depth (m)"


def test_voxels_3d_caps_the_count_deterministically():
    g = np.zeros((8, 8, 1), dtype=np.uint8)
    g[:, :, 0] = ROAD  # 64 voxels of 6.4 m
    ax = viz.voxels_3d(g, max_voxels=10)
    xs, ys, zs = ax.collections[0]._offsets3d
    assert len(xs) == 10
    centres, _ = drawing.occupied_voxels(g)
    np.testing.assert_allclose([xs[0], ys[0], zs[0]], centres[0])  # the first and last are kept
    np.testing.assert_allclose([xs[-1], ys[-1], zs[-1]], centres[-1])
    again = viz.voxels_3d(g, max_voxels=10).collections[0]._offsets3d
    np.testing.assert_array_equal(np.asarray(again[0]), np.asarray(xs))
    assert len(viz.voxels_3d(g).collections[0]._offsets3d[0]) == 64


def test_voxels_3d_needs_a_3d_axes():
    _, ax = plt.subplots()
    with pytest.raises(ValueError, match="3D Axes"):
        viz.voxels_3d(small_grid(), ax=ax)


def test_legend_lists_class_names():
    _, ax = plt.subplots()
    viz.legend(ax, classes=[CAR, ROAD, 255])
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["car", "road", "ignored"]
    viz.legend(ax)
    assert len(ax.get_legend().get_texts()) == 19
    with pytest.raises(ValueError, match="train ids"):
        viz.legend(ax, classes=[42])


def test_class_iou_bars_heights_are_percent():
    iou = np.linspace(0.0, 0.95, 20)
    ax = viz.class_iou_bars(iou)
    heights = [p.get_height() for p in ax.patches]
    np.testing.assert_allclose(heights, iou[1:] * 100)  # entry 0 (empty) is skipped
    assert [t.get_text() for t in ax.get_xticklabels()] == list(kitti.CLASS_NAMES[1:])
    ax = viz.class_iou_bars(iou[1:], reference=np.full(19, 0.25))
    assert len(ax.patches) == 38 and ax.patches[-1].get_height() == pytest.approx(25.0)


def test_class_iou_bars_rejects_percent_and_wrong_length():
    with pytest.raises(ValueError, match="fractions"):
        viz.class_iou_bars(np.full(20, 25.0))
    with pytest.raises(ValueError, match=r"\(20,\) or \(19,\)"):
        viz.class_iou_bars(np.zeros(18))


def test_error_vs_distance_plots_the_given_points():
    centres = np.array([5.0, 15.0, 25.0])
    errors = np.array([0.3, np.nan, 2.1])
    ax = viz.error_vs_distance(centres, errors, label="SGBM")
    x, y = ax.lines[0].get_data()
    np.testing.assert_array_equal(x, centres)
    np.testing.assert_array_equal(y, errors)
    assert ax.get_legend().get_texts()[0].get_text() == "SGBM"
    with pytest.raises(ValueError, match="same length"):
        viz.error_vs_distance(centres, errors[:2])


def test_viz_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match=r"labels must be a voxel grid of shape \(X, Y, Z\)"):
        viz.bev_image(np.zeros((N, N), dtype=np.uint8))
    bad = small_grid()
    bad[0, 0, 0] = 40  # a raw id, not a train id
    with pytest.raises(ValueError, match=r"\[40\]"):
        viz.bev(bad)
    with pytest.raises(ValueError, match="dtype float"):
        viz.side_image(np.zeros((N, N, 4)))
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        viz.show_image(np.zeros((6, 8, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="depth must have the image's shape"):
        viz.show_depth(np.zeros((6, 8, 3), dtype=np.uint8), np.zeros((8, 6)))


# ----------------------------------------------------------------------------------------
# Recordings


def chunks_of(path, entity):
    return [c for c in RrdReader(path).stream() if c.entity_path == "/" + entity]


def component_values(path, entity, component):
    """Flattened values of `component` over every row logged to `entity`."""
    values = []
    for chunk in chunks_of(path, entity):
        batch = chunk.to_record_batch()
        if component in batch.schema.names:
            values.extend(batch.column(component).flatten().to_pylist())
    return values


@pytest.fixture(scope="module")
def recording(tmp_path_factory, calib):
    P2, TR = calib["P2"], calib["Tr"]
    path = tmp_path_factory.mktemp("rrd") / "scene.rrd"
    rng = np.random.default_rng(0)
    prediction = np.zeros((128, 128, 16), dtype=np.uint8)
    prediction[rng.random(prediction.shape) < 0.02] = CAR
    prediction[rng.random(prediction.shape) < 0.01] = kitti.IGNORE
    image = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    depth = np.full((6, 8), 20.0)
    with record.Recorder(path) as rec:
        rec.log_camera("world/camera", image, P2, TR, depth=depth)
        rec.log_points("world/pseudo_points", rng.normal(size=(50, 3)), class_ids=np.full(50, ROAD))
        rec.log_voxels("world/prediction", prediction)
        rec.set_frame(1)
        rec.log_voxels("world/m_in", prediction > 0, voxels=VoxelGrid(prediction.shape, 0.4, kitti.VOX_ORIGIN))
        rec.log_voxels("world/ground_truth", prediction, show_ignored=True)
        rec.log_voxels("world/errors", prediction, color=(230, 30, 30))
        rec.log_image_points("world/camera/image/attention", [[1.0, 2.0], [3.5, 4.0]], colors=np.array([9, 8, 7], np.uint8),
                             radii=np.array([0.5, 1.5]))
    return path, prediction


def test_recording_holds_the_expected_entities(calib, recording):
    path, _ = recording
    entities = record.read_entities(path)
    assert {"ViewCoordinates:xyz", "AnnotationContext:context"} <= entities["world"]
    assert {"Transform3D:translation", "Transform3D:mat3x3", "Pinhole:image_from_camera",
            "Pinhole:resolution"} <= entities["world/camera"]
    assert "Image:buffer" in entities["world/camera/image"]
    assert {"DepthImage:buffer", "DepthImage:meter"} <= entities["world/camera/depth"]
    assert {"Points3D:positions", "Points3D:class_ids"} <= entities["world/pseudo_points"]
    for name in ("prediction", "m_in", "ground_truth"):
        assert {"Boxes3D:centers", "Boxes3D:half_sizes"} <= entities[f"world/{name}"]
    assert "Boxes3D:class_ids" not in entities["world/m_in"]  # a bool grid has no classes
    assert not any(e.startswith("__") for e in entities)


def test_recording_boxes_match_the_grid(recording):
    path, prediction = recording
    n_car = int((prediction == CAR).sum())
    n_all = int((prediction > 0).sum())
    assert component_values(path, "world/prediction", "Boxes3D:class_ids") == [CAR] * n_car  # 255 not drawn
    centres = np.array(component_values(path, "world/prediction", "Boxes3D:centers"))
    expected, _ = drawing.occupied_voxels(prediction, hide_ignored=True)
    np.testing.assert_allclose(centres, expected, rtol=1e-6)
    np.testing.assert_allclose(component_values(path, "world/prediction", "Boxes3D:half_sizes"), [[0.2] * 3])
    assert len(component_values(path, "world/m_in", "Boxes3D:centers")) == n_all
    assert component_values(path, "world/m_in", "Boxes3D:colors") == [0x5A5A5AFF]  # OCCUPIED_COLOR as RGBA
    assert component_values(path, "world/errors", "Boxes3D:colors") == [0xE61E1EFF]
    assert len(component_values(path, "world/errors", "Boxes3D:class_ids")) == n_car
    ids = component_values(path, "world/ground_truth", "Boxes3D:class_ids")
    assert len(ids) == n_all and ids.count(kitti.IGNORE) == n_all - n_car
    # image points: P2's pixel centres (i) become rerun's (i + 0.5)
    np.testing.assert_allclose(component_values(path, "world/camera/image/attention", "Points2D:positions"),
                               [[1.5, 2.5], [4.0, 4.5]])
    assert component_values(path, "world/camera/image/attention", "Points2D:radii") == [0.5, 1.5]


def test_recording_frame_timeline(recording):
    path, _ = recording
    frames = {}
    for entity in ("world/camera", "world/camera/image", "world/m_in"):
        chunks = chunks_of(path, entity)
        assert chunks and all(c.timeline_names == ["frame"] for c in chunks)  # log_time is switched off
        frames[entity] = {f for c in chunks for f in c.to_record_batch().column("frame").to_pylist()}
    assert frames == {"world/camera": {0}, "world/camera/image": {0}, "world/m_in": {1}}
    assert all(c.is_static for c in chunks_of(path, "world"))


def test_recorded_camera_pose_reprojects_like_geometry(calib, recording):
    P2, TR = calib["P2"], calib["Tr"]
    path, _ = recording
    translation = np.array(component_values(path, "world/camera", "Transform3D:translation")[0])
    R = np.array(component_values(path, "world/camera", "Transform3D:mat3x3")[0]).reshape(3, 3, order="F")
    K = np.array(component_values(path, "world/camera", "Pinhole:image_from_camera")[0]).reshape(3, 3, order="F")
    assert component_values(path, "world/camera", "Pinhole:resolution") == [[8.0, 6.0]]  # (W, H)
    # A LiDAR point seen through the logged camera-2 pose and K lands where P2 @ Tr puts it.
    points = np.array([[10.0, 2.0, 0.5], [30.0, -5.0, 1.0], [6.0, 0.0, -1.0]])
    cam = (points - translation) @ R  # world -> camera 2: R^T (p - position)
    uv = cam[:, :2] @ K[:2, :2].T / cam[:, 2:] + K[:2, 2]
    uv_ref, depth_ref = geometry.project_to_image(points, P2, TR)
    np.testing.assert_allclose(uv, uv_ref, atol=1e-3)
    np.testing.assert_allclose(cam[:, 2], depth_ref, atol=1e-5)
    # camera 2 sits about 6 cm left (+y in the LiDAR frame) of camera 0
    cam0_position = np.linalg.inv(TR)[:3, 3]
    assert 0.05 < (translation - cam0_position)[1] < 0.07


def test_recorder_rejects_bad_input(calib, tmp_path):
    P2, TR = calib["P2"], calib["Tr"]
    image = np.zeros((6, 8, 3), dtype=np.uint8)
    with record.Recorder(tmp_path / "bad.rrd") as rec:
        with pytest.raises(ValueError, match=r"shape \(X, Y, Z\)"):
            rec.log_voxels("world/prediction", np.zeros((128, 128), dtype=np.uint8))
        with pytest.raises(ValueError, match=r"image must be a uint8 RGB array of shape \(H, W, 3\)"):
            rec.log_camera("world/camera", np.zeros((6, 8)), P2, TR)
        with pytest.raises(ValueError, match="uint8 RGB"):
            rec.log_camera("world/camera", image.astype(np.float32), P2, TR)
        with pytest.raises(ValueError, match="P2 must be a"):
            rec.log_camera("world/camera", image, P2[:, :3], TR)
        with pytest.raises(ValueError, match="depth must have the image's shape"):
            rec.log_camera("world/camera", image, P2, TR, depth=np.zeros((8, 6)))
        with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
            rec.log_points("world/points", np.zeros((5, 2)))
        with pytest.raises(ValueError, match="colors must be uint8"):
            rec.log_points("world/points", np.zeros((5, 3)), colors=np.zeros((5, 3)))
        with pytest.raises(ValueError, match="color must be one RGB triple"):
            rec.log_voxels("world/prediction", np.ones((128, 128, 16), dtype=bool), color=(1, 2))
        with pytest.raises(ValueError, match="class_ids must have shape"):
            rec.log_points("world/points", np.zeros((5, 3)), class_ids=np.zeros(4))
        with pytest.raises(ValueError, match=r"uv must have shape \(N, 2\)"):
            rec.log_image_points("world/camera/image/a", np.zeros((5, 3)))
    with pytest.raises(RuntimeError, match="closed"):
        rec.log_points("world/points", np.zeros((5, 3)))
    assert "world/prediction" not in record.read_entities(tmp_path / "bad.rrd")


def test_occupancy_by_truth():
    occupied = np.array([True, True, True, False]).reshape(1, 1, 4)
    target = np.array([9, 0, 255, 13], dtype=np.uint8).reshape(1, 1, 4)
    assert viz.occupancy_by_truth(occupied, target).reshape(-1).tolist() == [9, 255, 255, 0]
    with pytest.raises(ValueError, match="shape"):
        viz.occupancy_by_truth(occupied, target[..., :3])


# ----------------------------------------------------------------------------------------
# What the benchmark scores, legends, column shares, the blueprint


def test_bev_image_observed_draws_unscored_columns_hatched_or_off():
    g = small_grid()
    observed = np.ones(g.shape, dtype=bool)
    observed[2, 5, 2] = False  # the car on top of column (2, 5) is not scored: the road below shows
    observed[N - 1, N - 1, :] = False  # the far-left road column is not scored at all
    img = viz.bev_image(g, observed=observed)
    np.testing.assert_array_equal(img[N - 1 - 2, N - 1 - 5], kitti.CLASS_COLORS[ROAD])
    np.testing.assert_array_equal(img[0, 0], viz.UNSCORED_COLOR)  # pixel (0, 0) lies on a stripe
    off = viz.bev_image(g, observed=observed, unobserved="off")
    np.testing.assert_array_equal(off[0, 0], viz.BACKGROUND_COLOR)
    np.testing.assert_array_equal(off[N - 1 - 2, N - 1 - 5], kitti.CLASS_COLORS[ROAD])
    np.testing.assert_array_equal(viz.bev_image(g, observed=np.ones(g.shape, bool)), viz.bev_image(g))


def test_unscored_columns_are_grey_stripes_whatever_their_class():
    g = np.zeros((N, N, 4), np.uint8)
    g[:, : N // 2, 0] = ROAD
    g[:, N // 2:, 0] = CAR
    img = viz.bev_image(g, observed=np.zeros(g.shape, bool))  # nothing scored
    stripes = (np.add.outer(np.arange(N), np.arange(N)) % viz.UNSCORED_STRIPES) == 0
    np.testing.assert_array_equal(img[stripes], np.broadcast_to(viz.UNSCORED_COLOR, (stripes.sum(), 3)))
    np.testing.assert_array_equal(img[~stripes], np.broadcast_to(viz.BACKGROUND_COLOR, ((~stripes).sum(), 3)))
    img = viz.side_image(g, observed=np.zeros(g.shape, bool))
    assert set(map(tuple, img.reshape(-1, 3))) == {viz.UNSCORED_COLOR, viz.BACKGROUND_COLOR}


def test_side_image_observed_off_skips_unscored_voxels():
    g = small_grid()
    observed = g != CAR  # the car (x=2, y=5, z=2) unscored: the side view shows nothing there
    img = viz.side_image(g, observed=observed, unobserved="off")
    np.testing.assert_array_equal(img[4 - 1 - 2, 2], viz.BACKGROUND_COLOR)
    np.testing.assert_array_equal(viz.side_image(g)[4 - 1 - 2, 2], kitti.CLASS_COLORS[CAR])


def test_observed_must_match_the_grid():
    with pytest.raises(ValueError, match="observed"):
        viz.bev_image(small_grid(), observed=np.ones((N, N, 3), bool))
    with pytest.raises(ValueError, match="unobserved"):
        viz.bev_image(small_grid(), observed=np.ones((N, N, 4), bool), unobserved="grey")


def test_observed_only_empties_the_unscored_voxels():
    g = small_grid()
    target = np.zeros_like(g)
    target[2, 5, 2] = kitti.IGNORE
    scored = drawing.observed_only(g, target)
    assert scored[2, 5, 2] == 0 and scored[2, 5, 0] == ROAD and scored.dtype == g.dtype
    assert not drawing.observed_only(g > 0, target)[2, 5, 2]


def test_bev_share_image_is_the_column_share():
    mask = np.zeros((N, N, 4), dtype=bool)
    mask[3, 7, :3] = True
    share = viz.bev_share_image(mask)
    assert share.shape == (N, N) and share[N - 1 - 3, N - 1 - 7] == 0.75 and share.sum() == 0.75
    ax = viz.bev_share(mask, title="t")
    assert ax.get_images()[0].get_clim() == (0.0, 1.0)
    with pytest.raises(ValueError, match="bool"):
        viz.bev_share_image(mask.astype(np.uint8))


def _legend_labels(ax):
    legend = ax.get_legend()
    return [] if legend is None else [t.get_text() for t in legend.get_texts()]


def test_class_views_carry_a_legend_of_the_classes_drawn():
    g = small_grid()
    assert _legend_labels(viz.bev(g)) == ["car", "road", "vegetation", "ignored"]
    assert _legend_labels(viz.bev(g, hide_ignored=True)) == ["car", "road", "vegetation"]
    assert _legend_labels(viz.side_view(g, legend={255: "empty in the truth"}))[-1] == "empty in the truth"
    assert _legend_labels(viz.bev(g, legend=False)) == []
    assert _legend_labels(viz.bev(g > 0)) == []  # a bool grid has no classes
    observed = g != CAR  # the car is drawn as not scored, so it is no class of the legend
    assert _legend_labels(viz.bev(g, observed=observed, unobserved="off")) == ["road", "vegetation", "ignored"]
    assert _legend_labels(viz.bev(g, observed=observed)) == ["road", "vegetation", "ignored", viz.UNOBSERVED_LABEL]
    fig = plt.figure()
    ax = viz.voxels_3d(g, ax=fig.add_subplot(projection="3d"), hide_ignored=True, observed=observed)
    assert _legend_labels(ax) == ["road", "vegetation", viz.UNOBSERVED_LABEL_3D]
    assert _legend_labels(viz.bev(g, observed=observed, legend={-1: "stripes: not hit"}))[-1] == "stripes: not hit"


def test_voxels_3d_observed_off_leaves_unscored_voxels_out():
    g = small_grid()
    fig = plt.figure()
    ax = viz.voxels_3d(g, ax=fig.add_subplot(projection="3d"), hide_ignored=True, observed=g != CAR, unobserved="off")
    assert sum(len(c.get_offsets()) for c in ax.collections) == 4  # 5 drawn voxels less the car


def test_class_iou_bars_legend_swatch_is_not_a_class_colour():
    ax = viz.class_iou_bars(np.full(20, 0.5), reference=np.full(19, 0.4))
    swatch = ax.get_legend().legend_handles[0].get_facecolor()
    assert tuple(np.round(np.array(swatch[:3]) * 255)) == (255, 255, 255)


def test_class_iou_bars_mark_absent_classes_and_give_both_means():
    iou = np.linspace(0.05, 0.95, 20)
    present = np.ones(20, bool)
    present[[2, 4, 5]] = False  # bicycle, truck, other-vehicle
    iou[[2, 4, 5]] = 0.0
    ax = viz.class_iou_bars(iou, reference=np.full(19, 0.25), present=present)
    ours = [p for p in ax.patches if p.get_hatch() is None]
    assert len(ours) == 16 and len(ax.patches) == 16 + 19  # no bar for an absent class
    assert [t.get_text() for t in ax.texts] == ["–"] * 3
    greyed = [t.get_text() for t in ax.get_xticklabels() if t.get_color() == "0.55"]
    assert greyed == ["bicycle", "truck", "other-vehicle"]
    labels = " ".join(_legend_labels(ax))
    assert f"{100 * iou[1:].mean():.2f} % over the 19 classes" in labels
    assert f"{100 * iou[1:][present[1:]].mean():.2f} % over the 16 classes present" in labels
    assert "–" not in " ".join(_legend_labels(viz.class_iou_bars(iou, present=np.ones(20, bool))))  # none absent
    with pytest.raises(ValueError, match="present"):
        viz.class_iou_bars(iou, present=np.ones(3, bool))


def test_class_iou_bars_legend_is_beside_the_bars_not_over_them():
    fig, ax = plt.subplots(figsize=(11, 4), layout="constrained")
    viz.class_iou_bars(np.full(20, 0.9), ax=ax, reference=np.full(19, 0.9), present=np.arange(20) != 3)
    fig.canvas.draw()
    assert ax.get_legend().get_window_extent().x0 >= ax.get_window_extent().x1


def test_blueprint_is_stored_in_the_recording(tmp_path, calib):
    path = tmp_path / "bp.rrd"
    layout = record.blueprint({"prediction": ["world/prediction", "world/errors"], "ground truth": ["world/ground_truth"]},
                              camera="world/camera", hidden=["world/errors", "world/camera/image/attention"])
    image = np.zeros((kitti.IMAGE_CROP[0], kitti.IMAGE_CROP[1], 3), np.uint8)
    with record.Recorder(path, blueprint=layout) as rec:
        rec.log_camera("world/camera", image, calib["P2"], calib["Tr"])
        rec.log_image_points("world/camera/image/attention", np.array([[10.0, 20.0]]))
        rec.log_voxels("world/prediction", small_grid())
        rec.log_voxels("world/ground_truth", small_grid())
    views = {v["name"]: v for v in record.read_blueprint(path)}
    assert set(views) == {"prediction", "ground truth", "camera image"}
    assert views["prediction"]["kind"] == "3D" and views["camera image"]["kind"] == "2D"
    assert "+ world/prediction/**" in views["prediction"]["contents"]
    assert "+ world/ground_truth/**" not in views["prediction"]["contents"]
    assert "+ world/camera/image/**" in views["ground truth"]["contents"]
    assert views["prediction"]["hidden"] == ["world/errors"] and views["ground truth"]["hidden"] == []
    assert views["camera image"]["origin"] == "world/camera"
    assert views["camera image"]["hidden"] == ["world/camera/image/attention"]
    assert "world/prediction" in record.read_entities(path)  # the blueprint is not among the entities


def test_blueprint_eyes_frame_what_a_view_is_about(tmp_path):
    path = tmp_path / "eyes.rrd"
    query = np.array([40.6, 6.6, -1.4])
    layout = record.blueprint({"samples": ["world/samples"], "grid": ["world/grid"], "plain": ["world/grid"]},
                              eyes={"samples": record.look_at(query, query + [-9.0, -5.0, 3.5]),
                                    "grid": record.TOP_VIEW})
    with record.Recorder(path, blueprint=layout) as rec:
        rec.log_voxels("world/grid", small_grid())
    views = {v["name"]: v for v in record.read_blueprint(path)}
    np.testing.assert_allclose(views["samples"]["eye"]["look_target"], query)
    np.testing.assert_allclose(views["samples"]["eye"]["position"], query + [-9.0, -5.0, 3.5])
    np.testing.assert_allclose(views["grid"]["eye"]["position"], [25.6, 0.0, 62.0])  # above the middle of the grid
    assert views["plain"]["eye"] is None  # the viewer frames everything
    with pytest.raises(ValueError, match="not in views"):
        record.blueprint({"a": ["world/a"]}, eyes={"b": record.CHASE_VIEW})


def test_class_grids_carry_no_text_per_voxel(tmp_path):
    """Thousands of class names as labels hide the voxels: the annotation context names a selected box."""
    path = tmp_path / "labels.rrd"
    with record.Recorder(path) as rec:
        rec.log_voxels("world/ground_truth", small_grid())
        rec.log_points("world/lidar", np.zeros((3, 3)), class_ids=np.array([1, 9, 9]))
    assert component_values(path, "world/ground_truth", "Boxes3D:show_labels") == [False]
    assert component_values(path, "world/lidar", "Points3D:show_labels") == [False]
    assert "Boxes3D:labels" not in record.read_entities(path)["world/ground_truth"]


def test_recording_without_a_blueprint_gets_the_default_one(tmp_path):
    path = tmp_path / "plain.rrd"
    with record.Recorder(path) as rec:
        rec.log_voxels("world/prediction", small_grid())
    assert [(v["name"], v["kind"]) for v in record.read_blueprint(path)] == [("scene", "3D")]
    with pytest.raises(ValueError, match="at least one"):
        record.blueprint({})


def test_show_builds_an_offline_viewer_widget(tmp_path, monkeypatch):
    pytest.importorskip("rerun_notebook")
    path = tmp_path / "v.rrd"
    with record.Recorder(path) as rec:
        rec.log_voxels("world/prediction", small_grid())
    widget = rec.show(height=300)
    assert "app.rerun.io" not in str(widget._esm)  # the viewer comes from the package, not the internet
    assert widget._height == 300
    with pytest.raises(FileNotFoundError):
        record.show(tmp_path / "missing.rrd")


def test_attention_samples_name_each_query_and_keep_samples_off_the_image():
    image = np.zeros((40, 120, 3), np.uint8)
    pixels = np.array([[[10.0, 10.0], [20.0, 12.0]], [[100.0, 30.0], [135.0, 55.0]]])  # (n, P, 2): one sample off-image
    references = np.array([[15.0, 11.0], [110.0, 35.0]])
    ax = viz.attention_samples(image, pixels, references, ["near", "far"], np.array([[255, 0, 0], [0, 0, 255]], np.uint8))
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    assert texts == ["near", "far", "reference point P(p, t)"]
    assert ax.get_xlim()[1] >= 135 + 10 and ax.get_ylim()[0] >= 55 + 10  # the off-image sample is in view (v down)
    plt.close("all")


def test_depth_colour_bar_is_as_tall_as_the_image():
    image = np.zeros((37, 122, 3), np.uint8)
    ax = viz.show_depth(image, np.full((37, 122), 5.0))
    ax.figure.canvas.draw()
    bar = [a for a in ax.figure.axes if a is not ax][0]
    assert bar.get_position().height == pytest.approx(ax.get_position().height, rel=1e-3)
    plt.close("all")
