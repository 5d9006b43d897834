"""Point-cloud preprocessing: decoding every layout, the transform, the crop, FPS and every malformed cloud."""

from __future__ import annotations

import numpy as np
import pytest

from t3dp_core.calibration import Calibration, Workspace
from t3dp_core.calibration.defaults import twin_calibration
from t3dp_core.pointcloud import (
    CloudBuffer,
    CloudLayoutError,
    CloudPreprocessor,
    EmptyCloudError,
    FieldTypeError,
    FrameMismatchError,
    MissingFieldError,
    NoValidPointsError,
    PointField,
    PreprocessConfig,
    TooFewPointsError,
    decode_xyz,
    encode_realsense_cloud,
)
from t3dp_core.pointcloud.sampling import coverage_radius, farthest_point_indices
from t3dp_core.pointcloud.synthetic import scene_cloud

IDENTITY = (0.0, 0.0, 0.0, 1.0)


def calib(*, t=(0.0, 0.0, 0.0), q=IDENTITY, lo=(-1.0, -1.0, -1.0), hi=(1.0, 1.0, 1.0)) -> Calibration:
    return Calibration(translation=t, rotation_xyzw=q, workspace=Workspace(min=lo, max=hi))


def pre(c: Calibration, **cfg) -> CloudPreprocessor:
    cfg.setdefault("min_points", 1)
    return CloudPreprocessor(calibration=c, config=PreprocessConfig(**cfg))


def cloud_from_fields(columns: dict[str, np.ndarray], *, dtypes: dict[str, str], offsets: dict[str, int], step: int,
                      big_endian: bool = False, width=None, height=1, row_step=None, frame_id="") -> CloudBuffer:
    n = len(next(iter(columns.values())))
    width = n if width is None else width
    row_step = width * step if row_step is None else row_step
    buf = np.zeros(row_step * height, np.uint8)
    code = {"f4": 7, "f8": 8, "i4": 5}
    fields = []
    order = ">" if big_endian else "<"
    for name, col in columns.items():
        dt = np.dtype(order + dtypes[name])
        for i, v in enumerate(col):
            r, c = divmod(i, width)
            pos = r * row_step + c * step + offsets[name]
            buf[pos : pos + dt.itemsize] = np.frombuffer(np.array([v], dt).tobytes(), np.uint8)
        fields.append(PointField(name, offsets[name], code[dtypes[name]]))
    return CloudBuffer(buf.tobytes(), width, height, step, row_step, tuple(fields), big_endian, frame_id)


# ---------------------------------------------------------------- decoding


def test_realsense_layout_round_trip(rng):
    pts = rng.normal(size=(100, 3)).astype(np.float32)
    buf = encode_realsense_cloud(pts, rgb=rng.integers(0, 255, (100, 3)))
    assert buf.point_step == 20 and buf.height == 1 and [f.offset for f in buf.fields] == [0, 4, 8, 16]
    np.testing.assert_array_equal(decode_xyz(buf), pts)


def test_decode_any_offsets_float64_and_big_endian(rng):
    pts = rng.normal(size=(7, 3))
    cols = {"z": pts[:, 2], "y": pts[:, 1], "x": pts[:, 0]}
    for big in (False, True):
        buf = cloud_from_fields(cols, dtypes={"x": "f8", "y": "f8", "z": "f8"}, offsets={"z": 0, "y": 16, "x": 8}, step=32, big_endian=big)
        np.testing.assert_allclose(decode_xyz(buf), pts, rtol=1e-6)
    buf = cloud_from_fields(cols, dtypes={"x": "f4", "y": "f4", "z": "f4"}, offsets={"x": 4, "y": 8, "z": 12}, step=16, big_endian=True)
    np.testing.assert_allclose(decode_xyz(buf), pts.astype(np.float32))


def test_decode_organised_cloud_with_row_padding(rng):
    pts = rng.normal(size=(6, 3)).astype(np.float32)
    buf = cloud_from_fields({"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}, dtypes=dict.fromkeys("xyz", "f4"),
                            offsets={"x": 0, "y": 4, "z": 8}, step=16, width=3, height=2, row_step=3 * 16 + 8)
    np.testing.assert_array_equal(decode_xyz(buf), pts)


@pytest.mark.parametrize(
    "make, error, words",
    [
        (lambda b: CloudBuffer(b"", 0, 1, 20, 0, b.fields), EmptyCloudError, "empty"),
        (lambda b: CloudBuffer(b.data, b.width, 1, 20, b.row_step, b.fields[1:]), MissingFieldError, "no x field"),
        (lambda b: CloudBuffer(b.data, b.width, 1, 20, b.row_step, (PointField("x", 0, 5),) + b.fields[1:]), FieldTypeError, "datatype 5"),
        (lambda b: CloudBuffer(b.data, b.width, 1, 20, b.row_step, (PointField("x", 0, 7, 2),) + b.fields[1:]), FieldTypeError, "count 2"),
        (lambda b: CloudBuffer(b.data[:-1], b.width, 1, 20, b.row_step, b.fields), CloudLayoutError, "need"),
        (lambda b: CloudBuffer(b.data, b.width, 1, 8, 8 * b.width, b.fields), CloudLayoutError, "does not fit in point_step 8"),
        (lambda b: CloudBuffer(b.data, b.width, 1, 0, b.row_step, b.fields), CloudLayoutError, "point_step must be positive"),
        (lambda b: CloudBuffer(b.data, b.width, 1, 20, 10, b.fields), CloudLayoutError, "row_step"),
    ],
)
def test_malformed_clouds_raise_specific_errors(make, error, words):
    good = encode_realsense_cloud(np.ones((10, 3), np.float32))
    with pytest.raises(error, match=words):
        pre(calib())(make(good))


def test_all_nan_and_zero_depth_clouds():
    nan = encode_realsense_cloud(np.full((50, 3), np.nan, np.float32))
    with pytest.raises(NoValidPointsError, match="NaN"):
        pre(calib())(nan)
    zero = encode_realsense_cloud(np.zeros((50, 3), np.float32))  # realsense "no depth": origin, z = 0
    with pytest.raises(NoValidPointsError):
        pre(calib())(zero)


def test_frame_mismatch_is_refused():
    buf = encode_realsense_cloud(np.ones((10, 3), np.float32) * 0.5, frame_id="camera_color_optical_frame")
    with pytest.raises(FrameMismatchError, match="camera_color_optical_frame"):
        pre(calib())(buf)


# ---------------------------------------------------------------- transform and crop


def test_transform_matches_hand_computed_points():
    # 90 deg about z, then translate: camera (1, 0, 0.5) -> base (0.2 + 0, 0.1 + 1, 0.3 + 0.5).
    s = np.sqrt(0.5)
    c = calib(t=(0.2, 0.1, 0.3), q=(0.0, 0.0, s, s), lo=(-5, -5, -5), hi=(5, 5, 5))
    cam = np.array([[1.0, 0.0, 0.5], [0.0, 2.0, 1.0], [-1.0, -1.0, 2.0]], np.float32)
    expected = np.array([[0.2, 1.1, 0.8], [-1.8, 0.1, 1.3], [1.2, -0.9, 2.3]])
    np.testing.assert_allclose(pre(c).crop_camera_points(cam), expected, atol=1e-6)


def test_crop_keeps_boundary_and_drops_outside():
    c = calib(lo=(0.0, -0.1, 0.1), hi=(0.5, 0.1, 0.4))
    eps = 1e-4
    inside = [[0.0, -0.1, 0.1], [0.5, 0.1, 0.4], [0.25, 0.0, 0.25]]
    outside = [[-eps, 0, 0.2], [0.5 + eps, 0, 0.2], [0.2, -0.1 - eps, 0.2], [0.2, 0.1 + eps, 0.2], [0.2, 0, 0.1 - eps], [0.2, 0, 0.4 + eps],
               [np.nan, 0, 0.2], [np.inf, 0, 0.2], [0.2, 0, np.inf]]
    got = pre(c).crop_camera_points(np.array(inside + outside, np.float32))
    np.testing.assert_allclose(np.sort(got, axis=0), np.sort(np.array(inside, np.float32), axis=0))


def test_zero_depth_points_are_dropped_even_inside_the_box():
    c = calib(lo=(-0.5, -0.5, -0.5), hi=(0.5, 0.5, 0.5))  # the camera origin is inside this box
    cam = np.array([[0.0, 0.0, 0.0], [0.1, 0.1, 0.0], [0.1, 0.1, 0.2]], np.float32)
    np.testing.assert_allclose(pre(c).crop_camera_points(cam), [[0.1, 0.1, 0.2]], atol=1e-7)


# ---------------------------------------------------------------- subsampling


def test_output_is_exactly_512_points_in_the_workspace_and_deterministic():
    c = twin_calibration()
    p = CloudPreprocessor(calibration=c)
    cloud = scene_cloud(c)
    a, b, other = p(cloud, seed=3), p(cloud, seed=3), p(cloud, seed=4)
    assert a.points.shape == (512, 3) and a.points.dtype == np.float32 and not a.padded
    assert c.workspace.contains(a.points).all()
    assert len(np.unique(a.points, axis=0)) == 512
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.array_equal(a.points, other.points)
    assert a.num_input == 640 * 480


def test_fps_coverage_is_close_to_exact_fps_and_far_better_than_random(rng):
    # Points on a few surfaces, like a cropped scene.
    pts = np.concatenate([rng.uniform([0.1, -0.2, 0.01], [0.4, 0.2, 0.012], (20000, 3)),
                          rng.uniform([0.28, 0.06, 0.01], [0.32, 0.1, 0.09], (4000, 3))]).astype(np.float32)
    c = calib(lo=(0.0, -0.3, 0.0), hi=(0.5, 0.3, 0.2))
    ours = pre(c)(encode_realsense_cloud(pts), seed=0).points
    exact = pts[farthest_point_indices(pts.astype(np.float64), 512, start=0, backend="numpy")]
    r_ours, r_exact = coverage_radius(ours, pts), coverage_radius(exact, pts)
    r_random = coverage_radius(pts[rng.choice(len(pts), 512, replace=False)], pts)
    voxel_diag = 0.004 * np.sqrt(3)
    # Exact FPS is a 2-approximation of the optimal covering radius; the voxel pre-filter may add its diagonal.
    assert r_ours <= r_exact + voxel_diag
    assert r_ours < 0.7 * r_random


def test_compiled_fps_matches_reference_fps(rng):
    pts = rng.uniform(size=(3000, 3)).astype(np.float32)
    fast = farthest_point_indices(pts, 64, start=5)
    ref = farthest_point_indices(pts.astype(np.float64), 64, start=5, backend="numpy")
    assert len(set(fast.tolist())) == 64
    np.testing.assert_array_equal(fast, farthest_point_indices(pts, 64, start=5))  # deterministic per start
    # QuickFPS (bucketed) is not bit-identical to the O(N k) loop, but covers as well within a few percent.
    assert coverage_radius(pts[fast], pts) <= coverage_radius(pts[ref], pts) * 1.1


def test_fewer_than_512_points_are_repeat_padded_and_flagged(rng):
    pts = rng.uniform(0.1, 0.2, size=(100, 3)).astype(np.float32)
    out = pre(calib(), min_points=10)(encode_realsense_cloud(pts), seed=0)
    assert out.points.shape == (512, 3) and out.padded and out.num_valid == 100 and out.num_cropped == 100
    uniq = np.unique(out.points, axis=0)
    assert len(uniq) == 100  # every cropped point appears, nothing invented
    np.testing.assert_allclose(np.sort(uniq, axis=0), np.sort(pts, axis=0))


def test_too_few_points_in_the_workspace_is_an_error(rng):
    pts = rng.uniform(0.1, 0.2, size=(30, 3)).astype(np.float32)
    far = rng.uniform(5, 6, size=(300, 3)).astype(np.float32)
    with pytest.raises(TooFewPointsError, match="30 of 330 valid points"):
        pre(calib(), min_points=64)(encode_realsense_cloud(np.concatenate([pts, far])))


def test_config_validation():
    with pytest.raises(ValueError, match="min_points"):
        PreprocessConfig(min_points=1000)
    with pytest.raises(ValueError, match="fps_backend"):
        PreprocessConfig(fps_backend="magic")
