"""Affine patch alignment on synthetic textures with a known sub-pixel warp."""
from __future__ import annotations

import numpy as np
import pytest

from cyberloc_ros.patch_alignment import (
    AlignmentConfig,
    WorkerPool,
    align_patches,
    align_patches_many,
    refine_track_observations,
)


class _Texture:
    """A band-limited random texture (a sum of sinusoids, 5-30 px wavelengths) sampled exactly anywhere."""

    def __init__(self, rng: np.random.Generator, waves: int = 40) -> None:
        self.k = rng.uniform(2 * np.pi / 30, 2 * np.pi / 5, waves)
        self.theta = rng.uniform(0, 2 * np.pi, waves)
        self.phase = rng.uniform(0, 2 * np.pi, waves)
        self.amp = rng.uniform(0.5, 1.0, waves) / np.sqrt(waves)

    def render(self, to_texture: np.ndarray, offset: np.ndarray, shape: tuple[int, int] = (240, 320),
               gain: float = 1.0, bias: float = 0.0) -> np.ndarray:
        """uint8 image whose pixel x shows the texture at to_texture @ x + offset, times gain plus bias."""
        yy, xx = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float64)
        tx = to_texture[0, 0] * xx + to_texture[0, 1] * yy + offset[0]
        ty = to_texture[1, 0] * xx + to_texture[1, 1] * yy + offset[1]
        v = sum(a * np.sin(k * (np.cos(t) * tx + np.sin(t) * ty) + p)
                for a, k, t, p in zip(self.amp, self.k, self.theta, self.phase))
        return np.clip(np.rint(gain * (128.0 + 90.0 * v) + bias), 0, 255).astype(np.uint8)


def _warped_pair(rng: np.random.Generator, a: np.ndarray, t: np.ndarray, gain: float = 1.0, bias: float = 0.0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(img, img2) with img2(a @ x + t) = gain * img(x) + bias, exactly (before 8-bit rounding)."""
    tex = _Texture(rng)
    inv = np.linalg.inv(a)
    return tex.render(np.eye(2), np.zeros(2)), tex.render(inv, -inv @ t, gain=gain, bias=bias)


def _interior_points(rng: np.random.Generator, n: int, shape: tuple[int, int], margin: int = 30) -> np.ndarray:
    return np.c_[rng.uniform(margin, shape[1] - margin, n), rng.uniform(margin, shape[0] - margin, n)]


def test_a_known_subpixel_shift_is_recovered_from_a_one_pixel_error(rng: np.random.Generator) -> None:
    shift = np.array([0.37, -0.62])
    img, img2 = _warped_pair(rng, np.eye(2), shift)
    uv = _interior_points(rng, 200, img.shape)
    truth = uv + shift
    init = truth + rng.uniform(-1.0, 1.0, uv.shape)
    out, ok = align_patches(img, img2, uv, init)
    assert ok.all()
    # 8-bit rounding and bilinear sampling leave a few hundredths of a pixel, without bias.
    err = out - truth
    assert np.abs(err).max() < 0.06
    assert np.abs(np.median(err, axis=0)).max() < 0.01
    assert np.median(np.linalg.norm(err, axis=1)) < 0.03


def test_a_scale_change_with_gain_and_bias_is_recovered_from_the_initial_scale(rng: np.random.Generator) -> None:
    a = np.array([[1.25, 0.03], [-0.02, 1.22]])  # closer view: the surface looks ~25 % larger, slightly sheared
    t = np.array([-40.3, -25.8])
    img, img2 = _warped_pair(rng, a, t, gain=0.8, bias=20.0)
    uv = _interior_points(rng, 150, img.shape, margin=60)
    truth = uv @ a.T + t
    inside = np.all((truth > 20) & (truth < np.array(img.shape[::-1]) - 20), axis=1)
    uv, truth = uv[inside], truth[inside]
    init = truth + rng.uniform(-0.8, 0.8, uv.shape)
    out, ok = align_patches(img, img2, uv, init, scale_init=np.full(len(uv), 1.25))
    assert ok.mean() > 0.95
    np.testing.assert_allclose(out[ok], truth[ok], atol=0.06)


def test_alignment_on_unrelated_texture_is_rejected(rng: np.random.Generator) -> None:
    img = _Texture(rng).render(np.eye(2), np.zeros(2))
    other = _Texture(np.random.default_rng(999)).render(np.eye(2), np.zeros(2))
    uv = _interior_points(rng, 100, img.shape)
    out, ok = align_patches(img, other, uv, uv)
    assert ok.mean() < 0.1
    # A rejected alignment leaves the initial position untouched.
    np.testing.assert_array_equal(out[~ok], uv[~ok])


def test_align_patches_says_which_shapes_it_expected() -> None:
    img = np.zeros((50, 50), np.uint8)
    with pytest.raises(ValueError, match=r"expected two \(N, 2\) arrays"):
        align_patches(img, img, np.zeros((3, 2)), np.zeros((4, 2)))


def test_track_observations_move_to_their_reference_view_and_references_stay(rng: np.random.Generator) -> None:
    tex = _Texture(rng)
    shifts = [np.zeros(2), np.array([3.3, 1.45]), np.array([-2.2, 0.8])]
    frames = [tex.render(np.eye(2), -s) for s in shifts]
    n = 80
    uv_ref = _interior_points(rng, n, frames[0].shape)
    obs_point = np.repeat(np.arange(n), 3)
    obs_frame = np.tile(np.arange(3), n)
    truth = uv_ref[obs_point] + np.stack(shifts)[obs_frame]
    noisy = truth + np.where(obs_frame[:, None] == 0, 0.0, rng.uniform(-0.7, 0.7, truth.shape))
    depth = np.full(len(obs_point), 10.0)
    uv, keep = refine_track_observations(frames.__getitem__, obs_point, obs_frame, noisy, depth,
                                         AlignmentConfig(half_size_px=7))
    assert keep.all()
    np.testing.assert_array_equal(uv[obs_frame == 0], noisy[obs_frame == 0])
    np.testing.assert_allclose(uv[obs_frame > 0], truth[obs_frame > 0], atol=0.06)


def test_keypoint_disparities_are_refined_to_a_fraction_of_a_pixel(rng: np.random.Generator) -> None:
    from cyberloc_ros.mapping import MappingConfig, _refine_disparity

    tex = _Texture(rng)
    disparity = 7.3  # a fronto-parallel wall: the right image shows the left pixel x at x - 7.3
    left = tex.render(np.eye(2), np.zeros(2))
    right = tex.render(np.eye(2), np.array([disparity, 0.0]))
    uv = _interior_points(rng, 120, left.shape)
    coarse = disparity + rng.uniform(-0.6, 0.6, len(uv))  # a stereo matcher's integer-ish estimate
    coarse[:5] = np.nan  # no stereo match there
    refined = _refine_disparity(left, right, uv, coarse, MappingConfig())
    assert np.isnan(refined[:5]).all()
    assert np.isfinite(refined[5:]).all()
    np.testing.assert_allclose(refined[5:], disparity, atol=0.06)


def _shifted_frames(rng: np.random.Generator, shifts: list[np.ndarray]) -> list[np.ndarray]:
    tex = _Texture(rng)
    return [tex.render(np.eye(2), -s) for s in shifts]


def test_many_frame_pairs_at_once_match_one_pair_at_a_time(rng: np.random.Generator) -> None:
    shifts = [np.zeros(2), np.array([2.3, -1.1]), np.array([-1.7, 0.6]), np.array([0.4, 2.2])]
    frames = _shifted_frames(rng, shifts)
    n = 300
    ref_frame = rng.integers(0, 4, n)
    frame = (ref_frame + rng.integers(1, 4, n)) % 4
    uv_ref = _interior_points(rng, n, frames[0].shape)
    truth = uv_ref - np.stack(shifts)[ref_frame] + np.stack(shifts)[frame]
    init = truth + rng.uniform(-0.8, 0.8, truth.shape)
    # Small batches over few atlas frames: observations of one pair end up in several batches.
    cfg = AlignmentConfig(chunk=64, atlas_frames=2)
    uv, ok = align_patches_many(frames.__getitem__, ref_frame, frame, uv_ref, init, config=cfg)
    assert ok.all()
    np.testing.assert_allclose(uv, truth, atol=0.06)
    for a in range(4):
        for b in range(4):
            sel = (ref_frame == a) & (frame == b)
            if sel.any():
                uv_pair, ok_pair = align_patches(frames[a], frames[b], uv_ref[sel], init[sel])
                np.testing.assert_array_equal(ok_pair, ok[sel])
                # The atlas row offset changes float32 rounding of the sample positions, nothing more.
                np.testing.assert_allclose(uv_pair, uv[sel], atol=1e-3)


def test_worker_processes_give_the_in_process_result(rng: np.random.Generator,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    import cyberloc_ros.patch_alignment as pa

    monkeypatch.setattr(pa, "_PARALLEL_MIN_OBS", 100)
    monkeypatch.setattr(pa, "_TASK_OBS", 150)  # several tasks, more than the workers hold in flight
    shifts = [np.zeros(2), np.array([1.3, 0.4]), np.array([-0.9, 1.8])]
    frames = _shifted_frames(rng, shifts)
    n = 900
    ref_frame = np.zeros(n, np.int64)
    frame = rng.integers(1, 3, n)
    uv_ref = _interior_points(rng, n, frames[0].shape)
    init = uv_ref + np.stack(shifts)[frame] + rng.uniform(-0.7, 0.7, uv_ref.shape)
    cfg = AlignmentConfig(chunk=100)
    alone = align_patches_many(frames.__getitem__, ref_frame, frame, uv_ref, init, config=cfg)
    with WorkerPool(2) as pool:
        pooled = align_patches_many(frames.__getitem__, ref_frame, frame, uv_ref, init, config=cfg, pool=pool)
    np.testing.assert_array_equal(pooled[0], alone[0])
    np.testing.assert_array_equal(pooled[1], alone[1])
    assert alone[1].mean() > 0.95
