"""Pre-processing, RootSIFT, descriptor matching, ONNX hooks (tiny graphs and the real XFeat model)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from cyberloc_ros.features import (
    FeatureConfig,
    FeatureError,
    OnnxFeatureExtractor,
    OnnxPairMatcher,
    PreprocessConfig,
    RootSiftExtractor,
    make_extractor,
    match_descriptor_groups,
    match_descriptors,
    preprocess,
    resize_keep_aspect,
)

XFEAT = Path(__file__).resolve().parents[2].parent / "shared" / "models" / "xfeat" / "xfeat_pair_matcher.onnx"


def _texture(rng: np.random.Generator, h: int = 600, w: int = 1000) -> np.ndarray:
    img = cv2.GaussianBlur(rng.integers(0, 255, (h, w)).astype(np.uint8), (0, 0), 2)
    return cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)


def _pair(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    base = _texture(rng)
    return base[50:450, 50:850].copy(), base[60:460, 70:870].copy()  # b = a shifted by (-20, -10)


def test_resize_keeps_aspect_and_never_upsamples() -> None:
    img = np.zeros((400, 800), np.uint8)
    out, s = resize_keep_aspect(img, 400)
    assert out.shape == (200, 400) and s == 0.5
    out, s = resize_keep_aspect(img, 2000)
    assert out.shape == (400, 800) and s == 1.0


def test_dark_images_are_enhanced_and_the_hood_is_masked(rng: np.random.Generator) -> None:
    dark = (_texture(rng, 400, 800) * 0.15).astype(np.uint8)
    pre = preprocess(dark, PreprocessConfig(hood_rows=40))
    assert pre.local.std() > 2 * dark.std()
    assert (pre.local_mask[-40:] == 0).all() and (pre.local_mask[:-40] == 255).all()
    bright = _texture(rng, 400, 800)
    np.testing.assert_array_equal(preprocess(bright, PreprocessConfig()).local, bright)  # "auto" leaves it


def test_preprocess_rejects_non_mono8_input() -> None:
    with pytest.raises(FeatureError, match=r"expected a non-empty \(H, W\) uint8 image"):
        preprocess(np.zeros((400, 800), np.float32), PreprocessConfig())


def test_rootsift_keypoints_are_in_original_pixels_and_match_a_shifted_image(rng: np.random.Generator) -> None:
    a, b = _pair(rng)
    cfg = PreprocessConfig(hood_rows=0, local_max_side=400)  # extract at half size
    ex = RootSiftExtractor(max_keypoints=1500)
    fa, fb = ex.extract(preprocess(a, cfg)), ex.extract(preprocess(b, cfg))
    assert 200 < len(fa) <= 1500
    np.testing.assert_allclose(np.linalg.norm(fa.descriptors, axis=1), 1.0, atol=1e-5)  # RootSIFT is unit L2
    m = match_descriptors(fa.descriptors, fb.descriptors)
    shift = fa.keypoints[m[:, 0]] - fb.keypoints[m[:, 1]]
    good = np.linalg.norm(shift - [20, 10], axis=1) < 2.0
    assert len(m) > 100 and good.mean() > 0.9


def test_features_stay_out_of_the_mask(rng: np.random.Generator) -> None:
    img = _texture(rng, 400, 800)
    f = RootSiftExtractor().extract(preprocess(img, PreprocessConfig(hood_rows=100)))
    assert len(f) > 0 and f.keypoints[:, 1].max() < 300 + 2


def test_match_descriptors_mutual_ratio_test_on_known_pairs(rng: np.random.Generator) -> None:
    a = rng.normal(size=(50, 16)).astype(np.float32)
    perm = rng.permutation(50)
    b = a[perm] + rng.normal(scale=0.01, size=(50, 16)).astype(np.float32)
    m = match_descriptors(a, b)
    assert len(m) == 50
    np.testing.assert_array_equal(perm[m[:, 1]], m[:, 0])
    assert match_descriptors(a[:1], b).shape == (0, 2)
    with pytest.raises(FeatureError, match="descriptor sizes differ"):
        match_descriptors(a, b[:, :8])


def test_match_descriptors_equals_a_brute_force_reference(rng: np.random.Generator) -> None:
    base = rng.normal(size=(300, 32)).astype(np.float32)
    a = np.concatenate([base[:200] + rng.normal(scale=0.05, size=(200, 32)), rng.normal(size=(50, 32))])
    b = np.concatenate([base[100:] + rng.normal(scale=0.05, size=(200, 32)), rng.normal(size=(80, 32))])
    a, b = a.astype(np.float32), b.astype(np.float32)
    d = ((a[:, None, :].astype(np.float64) - b[None, :, :]) ** 2).sum(-1)
    for ratio, mutual in [(0.85, True), (0.95, False), (0.7, True)]:
        want = []
        for i in range(len(a)):
            order = np.argsort(d[i])
            j, j2 = order[0], order[1]
            if d[i, j] < ratio**2 * d[i, j2] and (not mutual or np.argmin(d[:, j]) == i):
                want.append((i, j))
        got = match_descriptors(a, b, ratio, mutual)
        assert len(want) > 50
        np.testing.assert_array_equal(got, np.array(want))


def test_grouped_matching_equals_matching_each_group_alone(rng: np.random.Generator, monkeypatch) -> None:
    import cyberloc_ros.features as features

    base = rng.normal(size=(400, 32)).astype(np.float32)
    a = (base[:250] + rng.normal(scale=0.05, size=(250, 32))).astype(np.float32)
    sizes = [120, 0, 1, 300, 77, 200]
    groups = [(base[rng.integers(0, 400, n)] + rng.normal(scale=0.05, size=(n, 32))).astype(np.float32)
              for n in sizes]
    b = np.concatenate(groups)
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    want = [np.stack([m[:, 0], m[:, 1] + offsets[g], np.full(len(m), g)], axis=1)
            for g, grp in enumerate(groups) for m in [match_descriptors(a, grp, 0.85, True)]]
    want = np.concatenate(want)
    assert len(want) > 100 and not np.any(np.isin(want[:, 2], [1, 2]))  # groups of < 2 give no matches
    # Small blocks force several products: the result must not depend on the blocking.
    for block in (1 << 24, 250 * 300):
        monkeypatch.setattr(features, "_MATCH_BLOCK", block)
        np.testing.assert_array_equal(match_descriptor_groups(a, b, offsets, 0.85, True), want)
    with pytest.raises(FeatureError, match="offsets"):
        match_descriptor_groups(a, b, offsets[:-1])


def _tiny_extractor_onnx(path: Path, h: int, w: int) -> None:
    """A 2-output ONNX graph: a fixed keypoint list and 8-D descriptors, input (1,1,h,w)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    kp = np.array([[[10.0, 20.0], [w - 10.0, h - 10.0], [w / 2, h / 2]]], np.float32)
    desc = np.eye(3, 8, dtype=np.float32)[None]
    nodes = [
        helper.make_node("ReduceMean", ["image"], ["m"], keepdims=0),
        helper.make_node("Constant", [], ["kp"], value=numpy_helper.from_array(kp)),
        helper.make_node("Constant", [], ["d0"], value=numpy_helper.from_array(desc)),
        helper.make_node("Mul", ["d0", "m"], ["desc"]),
    ]
    graph = helper.make_graph(nodes, "tiny", [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 1, h, w])],
                              [helper.make_tensor_value_info("kp", TensorProto.FLOAT, [1, 3, 2]),
                               helper.make_tensor_value_info("desc", TensorProto.FLOAT, [1, 3, 8])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))


def test_onnx_extractor_hook_maps_keypoints_back_to_original_pixels(tmp_path: Path, rng: np.random.Generator) -> None:
    pytest.importorskip("onnx")
    path = tmp_path / "tiny.onnx"
    _tiny_extractor_onnx(path, 200, 400)  # the model runs at half the 800x400 image size
    ex = make_extractor(FeatureConfig(extractor="onnx", onnx_path=str(path)))
    assert isinstance(ex, OnnxFeatureExtractor)
    f = ex.extract(preprocess(_texture(rng, 400, 800), PreprocessConfig(hood_rows=0)))
    np.testing.assert_allclose(f.keypoints[0], [20.0, 40.0])
    assert f.descriptors.shape == (3, 8)


def test_onnx_model_with_the_wrong_input_shape_is_refused_clearly(tmp_path: Path) -> None:
    pytest.importorskip("onnx")
    path = tmp_path / "tiny.onnx"
    _tiny_extractor_onnx(path, 200, 400)
    ex = OnnxFeatureExtractor(path)
    with pytest.raises(FeatureError, match=r"input image needs shape \[1, 1, 200, 400\], got \(1, 3, 200, 400\)"):
        ex.model.run({"image": np.zeros((1, 3, 200, 400), np.float32)})
    with pytest.raises(FeatureError, match="inputs .* expected image0 and image1"):
        OnnxPairMatcher(path)
    with pytest.raises(FeatureError, match="does not exist"):
        OnnxFeatureExtractor(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(FeatureError, match="cannot be loaded"):
        OnnxFeatureExtractor(tmp_path / "junk.onnx")


@pytest.mark.skipif(not XFEAT.is_file(), reason="shared XFeat model not present")
def test_real_xfeat_model_runs_through_the_pairwise_matcher_hook(rng: np.random.Generator) -> None:
    a, b = _pair(rng)
    res = OnnxPairMatcher(XFEAT).match(a, b)
    assert len(res) > 200
    good = np.linalg.norm((res.uv_a - res.uv_b) - [20, 10], axis=1) < 2.0
    assert good.mean() > 0.8
    assert res.uv_a[:, 0].max() < 800 and res.uv_a[:, 1].max() < 400
