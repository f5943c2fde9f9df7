"""The built-in track: generated here, shaped like an F1Tenth track."""

from __future__ import annotations

import numpy as np
from scipy.spatial.distance import cdist

from kernels import KernelParams, MapInfo, build_kernel, load_kernel, save_kernel
from shared.builtin_track import WIDTH, builtin_track, export_builtin
from shared.track import load_track


def _curvature(points: np.ndarray) -> np.ndarray:
    d = np.gradient(points, axis=0)
    dd = np.gradient(d, axis=0)
    return (d[:, 0] * dd[:, 1] - d[:, 1] * dd[:, 0]) / np.hypot(d[:, 0], d[:, 1]) ** 3


def test_size_width_and_corners():
    track = builtin_track()
    assert 60 <= track.length <= 120
    # wall to wall across the centerline, measured on the grid
    width = 2 * track.free_distance_at(track.centerline)
    assert np.median(width) == np.float32(width.max()) or abs(np.median(width) - WIDTH) < 0.15
    k = _curvature(track.centerline)
    assert 1 / np.abs(k).max() < 2.0, "needs at least one tight corner"
    # a chicane: curvature changes sign twice within a short stretch (< 12 m)
    sign = np.sign(k[np.abs(k) > 0.3])
    assert np.count_nonzero(np.diff(sign)) >= 4


def test_sections_are_separated_by_walls():
    track = builtin_track()
    c = track.centerline
    n = len(c)
    idx = np.arange(n)
    gap = np.minimum(np.abs(idx[:, None] - idx[None, :]), n - np.abs(idx[:, None] - idx[None, :]))
    far_apart_on_track = gap * 0.2 > 5.0
    assert cdist(c, c)[far_apart_on_track].min() > WIDTH + 0.3


def test_generation_is_deterministic_and_exports(tmp_path):
    a, b = builtin_track(), builtin_track()
    assert np.array_equal(a.free, b.free) and a.files.image_sha256 == b.files.image_sha256
    loaded = load_track(export_builtin(tmp_path))
    assert np.array_equal(loaded.free, a.free)
    assert np.array_equal(loaded.centerline, a.centerline) and np.array_equal(loaded.widths, a.widths)
    assert loaded.origin == a.origin and loaded.resolution == a.resolution


def test_the_exported_track_is_the_same_map_for_a_kernel(tmp_path):
    """A kernel built for the built-in track is accepted for `viable track export`'s copy
    of it, and one built for the copy for the built-in track."""
    params = KernelParams.paper(cells_per_m=10, headings=16, modes=5)
    exported = load_track(export_builtin(tmp_path))
    for built_for, used_on in ((builtin_track(), exported), (exported, builtin_track())):
        path = tmp_path / "k.kernel"
        save_kernel(build_kernel(built_for, params), path)
        assert load_kernel(path, track=used_on).map.same_map(MapInfo.of(used_on))
