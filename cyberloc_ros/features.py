"""Image pre-processing, local features (RootSIFT default, ONNX extractors) and pairwise matchers.

Keypoints are always returned in the pixel coordinates of the ORIGINAL image, whatever size
the extractor ran at. ONNX models are only loaded from files the user supplies.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

# cv2, onnxruntime and scipy are imported in the functions that use them: `cyberloc --help` imports
# this module (the commands' configuration defaults), and must not pay for them.
__all__ = [
    "PRESETS",
    "FeatureConfig",
    "FeatureError",
    "Features",
    "LocalFeatureExtractor",
    "OnnxFeatureExtractor",
    "OnnxPairMatcher",
    "PairMatches",
    "PreprocessConfig",
    "Preprocessed",
    "RootSiftExtractor",
    "make_extractor",
    "match_descriptor_groups",
    "match_descriptor_groups_guided",
    "match_descriptors",
    "preprocess",
    "resize_keep_aspect",
]


class FeatureError(ValueError):
    """Bad image or model input for feature extraction or matching (message names the input and fix)."""


@dataclass(frozen=True, kw_only=True)
class PreprocessConfig:
    """Low-light enhancement, masking and the two working sizes (local features, global descriptor)."""

    enhance: str = "auto"  # "none" | "clahe" | "gamma" | "auto" (CLAHE when the image is dark)
    dark_mean_threshold: float = 70.0  # "auto": enhance when the mean intensity is below this
    clahe_clip: float = 3.0
    clahe_tiles: int = 8
    gamma: float = 0.6
    hood_rows: int = 40  # bottom rows of 4Seasons images show the car hood: no features there
    local_max_side: int = 800  # longest side for local features (aspect kept)
    global_max_side: int = 400  # longest side for the global descriptor
    enhancer_onnx: str | None = None  # (1,1,H,W) float [0,1] -> same shape
    segmenter_onnx: str | None = None  # (1,1,H,W) float [0,1] -> (1,C,H,W) logits or (1,H,W) labels
    dynamic_classes: tuple[int, ...] = ()  # segmentation labels to mask (cars, people, ...)

    def __post_init__(self) -> None:
        if self.enhance not in ("none", "clahe", "gamma", "auto"):
            raise FeatureError(f"enhance={self.enhance!r}; expected one of none, clahe, gamma, auto")
        if self.local_max_side < 16 or self.global_max_side < 16 or self.hood_rows < 0:
            raise FeatureError(f"invalid sizes in {self}")


@dataclass(frozen=True)
class Preprocessed:
    """An enhanced image at the local-feature and global-descriptor sizes, with the feature mask."""

    local: np.ndarray  # (h, w) uint8
    local_mask: np.ndarray  # (h, w) uint8, 255 = features allowed
    local_scale: float  # local pixel = original pixel * scale
    global_image: np.ndarray
    global_scale: float


def resize_keep_aspect(image: np.ndarray, max_side: int) -> tuple[np.ndarray, float]:
    """Resize so the longest side is at most `max_side` (never upsampled); returns (image, scale)."""
    import cv2

    h, w = image.shape[:2]
    s = min(1.0, max_side / max(h, w))
    if s == 1.0:
        return image, 1.0
    out = cv2.resize(image, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    return out, s


class _OnnxModel:
    """A user-supplied ONNX model with its declared input shape checked before every run."""

    def __init__(self, path: str | Path, role: str) -> None:
        import onnxruntime as ort

        p = Path(path)
        if not p.is_file():
            raise FeatureError(f"{role} model {p} does not exist; pass the path of an ONNX file")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(str(p), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own untyped errors for bad files
            raise FeatureError(f"{role} model {p} cannot be loaded by onnxruntime: {exc}") from exc
        self.path, self.role = p, role
        self.inputs = self.session.get_inputs()
        self.output_names = [o.name for o in self.session.get_outputs()]

    def input_hw(self, index: int = 0) -> tuple[int | None, int | None]:
        """Fixed (H, W) of an NCHW input, None where the dimension is dynamic."""
        shape = self.inputs[index].shape
        if len(shape) != 4:
            raise FeatureError(f"{self.role} model {self.path}: input {self.inputs[index].name} has shape {shape}, "
                               "expected NCHW")
        return tuple(d if isinstance(d, int) else None for d in shape[2:])  # type: ignore[return-value]

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Run after checking each feed against the declared shape."""
        for inp in self.inputs:
            arr = feeds[inp.name]
            want = inp.shape
            if len(want) != arr.ndim or any(isinstance(d, int) and d != a for d, a in zip(want, arr.shape)):
                raise FeatureError(f"{self.role} model {self.path}: input {inp.name} needs shape {want}, "
                                   f"got {arr.shape}; check the model matches this pipeline's image layout")
        try:
            outs = self.session.run(self.output_names, feeds)
        except Exception as exc:  # onnxruntime's errors carry no stable type
            raise FeatureError(f"{self.role} model {self.path} failed: {exc}") from exc
        return dict(zip(self.output_names, outs))


def _as_mono8(image: np.ndarray, what: str = "image") -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 3:
        import cv2

        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.ndim != 2 or img.dtype != np.uint8 or img.size == 0:
        raise FeatureError(f"{what}: {img.shape=} {img.dtype=} but expected a non-empty (H, W) uint8 image")
    return img


def preprocess(image: np.ndarray, config: PreprocessConfig, *,
               enhancer: _OnnxModel | None = None, segmenter: _OnnxModel | None = None) -> Preprocessed:
    """Enhance (if dark or asked), mask the hood (and dynamic objects), resize for both uses."""
    import cv2

    img = _as_mono8(image)
    mode = config.enhance
    if mode == "auto":
        mode = "clahe" if float(img.mean()) < config.dark_mean_threshold else "none"
    if enhancer is not None:
        x = img.astype(np.float32)[None, None] / 255.0
        out = next(iter(enhancer.run({enhancer.inputs[0].name: x}).values()))
        img = np.clip(np.asarray(out).reshape(img.shape) * 255.0, 0, 255).astype(np.uint8)
    elif mode == "clahe":
        clahe = cv2.createCLAHE(clipLimit=config.clahe_clip, tileGridSize=(config.clahe_tiles, config.clahe_tiles))
        img = clahe.apply(img)
    elif mode == "gamma":
        lut = (255.0 * (np.arange(256) / 255.0) ** config.gamma).astype(np.uint8)
        img = cv2.LUT(img, lut)
    mask = np.full(img.shape, 255, np.uint8)
    if config.hood_rows:
        mask[-config.hood_rows:] = 0
    if segmenter is not None and config.dynamic_classes:
        x = img.astype(np.float32)[None, None] / 255.0
        out = np.asarray(next(iter(segmenter.run({segmenter.inputs[0].name: x}).values())))
        labels = out.argmax(axis=1)[0] if out.ndim == 4 else out.reshape(out.shape[-2:])
        if labels.shape != img.shape:
            labels = cv2.resize(labels.astype(np.int32), img.shape[::-1], interpolation=cv2.INTER_NEAREST)
        mask[np.isin(labels, config.dynamic_classes)] = 0
    local, s_local = resize_keep_aspect(img, config.local_max_side)
    local_mask = mask if s_local == 1.0 else cv2.resize(mask, local.shape[::-1], interpolation=cv2.INTER_NEAREST)
    glob, s_glob = resize_keep_aspect(img, config.global_max_side)
    return Preprocessed(local=local, local_mask=local_mask, local_scale=s_local, global_image=glob,
                        global_scale=s_glob)


@dataclass(frozen=True)
class Features:
    """Keypoints (N, 2) in original-image pixels, descriptors (N, D) float32, scores (N,)."""

    keypoints: np.ndarray
    descriptors: np.ndarray
    scores: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.keypoints)
        if self.keypoints.shape != (n, 2) or len(self.descriptors) != n or self.scores.shape != (n,):
            raise FeatureError(f"inconsistent features: {self.keypoints.shape=} {self.descriptors.shape=} "
                               f"{self.scores.shape=}")

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])


class LocalFeatureExtractor(Protocol):
    """Anything that turns a pre-processed image into Features (in original-image pixels)."""

    name: str

    def extract(self, pre: Preprocessed) -> Features:
        """Detect and describe keypoints."""
        ...


@dataclass(frozen=True, kw_only=True)
class FeatureConfig:
    """Local feature settings (RootSIFT default, or an ONNX extractor)."""

    extractor: str = "rootsift"  # "rootsift" | "onnx"
    max_keypoints: int = 2000
    sift_contrast_threshold: float = 0.02
    onnx_path: str | None = None
    match_ratio: float = 0.85
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)


PRESETS: dict[str, FeatureConfig] = {
    "fast": FeatureConfig(max_keypoints=1000),
    "default": FeatureConfig(),
    "accurate": FeatureConfig(max_keypoints=4000),
}


class RootSiftExtractor:
    """OpenCV SIFT with the RootSIFT mapping (L1 normalise, square root), strongest N kept."""

    name = "rootsift"

    def __init__(self, max_keypoints: int = 2000, contrast_threshold: float = 0.02, upright: bool = True) -> None:
        import cv2

        self.max_keypoints = max_keypoints
        self.upright = upright
        self._sift = cv2.SIFT_create(nfeatures=max_keypoints, contrastThreshold=contrast_threshold)

    def extract(self, pre: Preprocessed) -> Features:
        """RootSIFT keypoints of `pre.local` within its mask (upright: orientation fixed to 0)."""
        import cv2

        kps = self._sift.detect(pre.local, pre.local_mask)
        if not kps:
            return _empty_features()
        kps = sorted(kps, key=lambda k: -k.response)[: self.max_keypoints]
        if self.upright:
            # Vehicle cameras barely roll: one orientation avoids duplicate, ambiguous keypoints.
            uniq = {}
            for k in kps:
                uniq.setdefault((round(k.pt[0], 2), round(k.pt[1], 2), round(k.size, 2)), k)
            kps = [cv2.KeyPoint(k.pt[0], k.pt[1], k.size, 0.0, k.response, k.octave) for k in uniq.values()]
        return self.describe(pre.local, kps, pre.local_scale)

    def describe(self, image: np.ndarray, keypoints: list, scale: float = 1.0) -> Features:
        """RootSIFT descriptors at given cv2.KeyPoints of `image` (pixels / `scale` = original pixels)."""
        kps, desc = self._sift.compute(image, keypoints)
        if desc is None or not kps:
            return _empty_features()
        pts = np.array([k.pt for k in kps], np.float32) / scale
        resp = np.array([k.response for k in kps], np.float32)
        d = desc.astype(np.float32)
        d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
        return Features(pts, np.sqrt(d), resp)


def _empty_features() -> Features:
    return Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), np.zeros(0, np.float32))


class OnnxFeatureExtractor:
    """A keypoint + descriptor ONNX model: input (1,1,H,W) float [0,1]; outputs keypoints (1,N,2) or (N,2)
    in input pixels, descriptors (1,N,D) or (N,D), optional scores (1,N) or (N,)."""

    name = "onnx"

    def __init__(self, path: str | Path, max_keypoints: int = 2000) -> None:
        self.model = _OnnxModel(path, "feature extractor")
        self.max_keypoints = max_keypoints

    def extract(self, pre: Preprocessed) -> Features:
        """Run the model at its input size (or the image's, when dynamic) and map keypoints back."""
        import cv2

        h_in, w_in = self.model.input_hw()
        img = pre.local
        h, w = img.shape
        th, tw = h_in or h, w_in or w
        resized = cv2.resize(img, (tw, th), interpolation=cv2.INTER_AREA) if (th, tw) != (h, w) else img
        outs = list(self.model.run({self.model.inputs[0].name: resized.astype(np.float32)[None, None] / 255.0})
                    .values())
        if len(outs) < 2:
            raise FeatureError(f"feature extractor model {self.model.path}: expected keypoints and descriptors "
                               f"outputs, got {len(outs)}")
        kp = np.asarray(outs[0], np.float32).reshape(-1, 2)
        desc = np.asarray(outs[1], np.float32).reshape(len(kp), -1)
        scores = (np.asarray(outs[2], np.float32).reshape(-1) if len(outs) > 2
                  else np.ones(len(kp), np.float32))
        kp = kp * np.array([w / tw, h / th], np.float32)
        xi, yi = np.clip(kp[:, 0].astype(int), 0, w - 1), np.clip(kp[:, 1].astype(int), 0, h - 1)
        keep = pre.local_mask[yi, xi] > 0
        kp, desc, scores = kp[keep], desc[keep], scores[keep]
        order = np.argsort(-scores, kind="stable")[: self.max_keypoints]
        return Features(kp[order] / pre.local_scale, desc[order], scores[order])


def make_extractor(config: FeatureConfig) -> LocalFeatureExtractor:
    """The extractor a config names."""
    if config.extractor == "rootsift":
        return RootSiftExtractor(config.max_keypoints, config.sift_contrast_threshold)
    if config.extractor == "onnx":
        if not config.onnx_path:
            raise FeatureError("extractor='onnx' needs onnx_path: the path of your keypoint/descriptor model")
        return OnnxFeatureExtractor(config.onnx_path, config.max_keypoints)
    raise FeatureError(f"unknown extractor {config.extractor!r}; expected 'rootsift' or 'onnx'")


def match_descriptors(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = 0.85,
                      mutual: bool = True) -> np.ndarray:
    """Nearest-neighbour matches (M, 2) of row indices a -> b with Lowe's ratio test and mutual check."""
    m = match_descriptor_groups(desc_a, desc_b, np.array([0, len(desc_b)]), ratio, mutual)
    return np.ascontiguousarray(m[:, :2])


# Largest (rows x padded columns) similarity block computed at once (float32: 64 MB).
_MATCH_BLOCK = 1 << 24
_PAD = np.float32(-1e30)


def match_descriptor_groups(desc_a: np.ndarray, desc_b: np.ndarray, offsets: np.ndarray, ratio: float = 0.85,
                            mutual: bool = True) -> np.ndarray:
    """:func:`match_descriptors` of `desc_a` with each group ``desc_b[offsets[g]:offsets[g + 1]]`` separately,
    in a few large matrix products: (M, 3) rows (index into a, index into b, group), by group then a's index.

    Each group is matched as if alone (nearest and second-nearest neighbour and the mutual check
    within the group); groups of fewer than two descriptors give no matches.
    """
    off = np.asarray(offsets, np.int64).reshape(-1)
    if off.ndim != 1 or len(off) < 1 or off[0] != 0 or off[-1] != len(desc_b) or np.any(np.diff(off) < 0):
        raise FeatureError(f"offsets {off[:5]}... must rise from 0 to len(desc_b)={len(desc_b)}")
    empty = np.zeros((0, 3), np.int64)
    if len(desc_a) < 2 or len(desc_b) < 2:
        return empty
    if desc_a.shape[1] != desc_b.shape[1]:
        raise FeatureError(f"descriptor sizes differ: {desc_a.shape=} {desc_b.shape=}")
    a = np.asarray(desc_a, np.float32)
    b = np.asarray(desc_b, np.float32)
    n_a, dim = a.shape
    # -0.5 * squared L2 distance as ONE product: [a, -|a|^2/2, 1] . [b, 1, -|b|^2/2]; padding columns
    # (groups are padded to a common length) get -1e30 and are never a nearest neighbour.
    qa = np.empty((n_a, dim + 2), np.float32)
    qa[:, :dim] = a
    qa[:, dim] = -0.5 * np.einsum("ij,ij->i", a, a)
    qa[:, dim + 1] = 1.0
    sizes = np.diff(off)
    groups = np.flatnonzero(sizes >= 2)
    out = []
    r2 = np.float32(ratio) ** 2
    i = 0
    while i < len(groups):
        # As many groups as fit in one block (at least one).
        j = i + 1
        while j < len(groups) and n_a * (j + 1 - i) * int(sizes[groups[i:j + 1]].max()) <= _MATCH_BLOCK:
            j += 1
        chunk = groups[i:j]
        width = int(sizes[chunk].max())
        db = np.zeros((len(chunk), width, dim + 2), np.float32)
        db[:, :, dim + 1] = _PAD
        for k, g in enumerate(chunk):
            bg = b[off[g]:off[g + 1]]
            db[k, :len(bg), :dim] = bg
            db[k, :len(bg), dim] = 1.0
            db[k, :len(bg), dim + 1] = -0.5 * np.einsum("ij,ij->i", bg, bg)
        sim = qa @ db.reshape(-1, dim + 2).T  # (n_a, chunk * width) = -d^2 / 2
        col_best = sim.max(axis=0) if mutual else None
        sim3 = sim.reshape(n_a, len(chunk), width)
        best = sim3.argmax(axis=2)  # (n_a, chunk)
        v1 = np.take_along_axis(sim3, best[:, :, None], axis=2)[:, :, 0]
        np.put_along_axis(sim3, best[:, :, None], -np.inf, axis=2)
        v2 = sim3.max(axis=2)
        d1 = np.maximum(-2.0 * v1, 0.0)
        d2 = np.maximum(-2.0 * v2, 0.0)
        ok = d1 < r2 * d2
        if col_best is not None:
            ok &= v1 >= col_best[np.arange(len(chunk))[None, :] * width + best]
        ki, qi = np.nonzero(ok.T)
        out.append(np.stack([qi, off[chunk[ki]] + best[qi, ki], chunk[ki]], axis=1))
        i = j
    return np.concatenate(out).astype(np.int64) if out else empty


def match_descriptor_groups_guided(desc_a: np.ndarray, uv_a: np.ndarray, desc_b: np.ndarray, uv_b: np.ndarray,
                                   offsets: np.ndarray, radius_px: float, ratio: float = 0.85,
                                   mutual: bool = True) -> np.ndarray:
    """:func:`match_descriptor_groups` restricted to pairs whose pixels are within `radius_px`: `uv_b` are
    b's predicted pixels in a's image (e.g. map points projected from a prior pose; NaN = not visible).

    Nearest and second-nearest neighbour, ratio test and mutual check are taken among the pairs
    within the radius only (a single candidate passes the ratio test): the prior does the
    disambiguation the full ratio test would. Cost grows with the pairs, not with len(a) x len(b).
    """
    from scipy.spatial import cKDTree

    off = np.asarray(offsets, np.int64).reshape(-1)
    if off.ndim != 1 or len(off) < 1 or off[0] != 0 or off[-1] != len(desc_b) or np.any(np.diff(off) < 0):
        raise FeatureError(f"offsets {off[:5]}... must rise from 0 to len(desc_b)={len(desc_b)}")
    ua = np.asarray(uv_a, np.float64).reshape(-1, 2)
    ub = np.asarray(uv_b, np.float64).reshape(-1, 2)
    if len(ua) != len(desc_a) or len(ub) != len(desc_b):
        raise FeatureError(f"{ua.shape=} {ub.shape=} but expected one pixel per descriptor "
                           f"({len(desc_a)}, {len(desc_b)})")
    empty = np.zeros((0, 3), np.int64)
    if not len(ua) or not len(ub) or radius_px <= 0:
        return empty
    if desc_a.shape[1] != desc_b.shape[1]:
        raise FeatureError(f"descriptor sizes differ: {desc_a.shape=} {desc_b.shape=}")
    vis = np.flatnonzero(np.all(np.isfinite(ub), axis=1))
    if not len(vis):
        return empty
    pairs = cKDTree(ua).sparse_distance_matrix(cKDTree(ub[vis]), float(radius_px), output_type="ndarray")
    if not len(pairs):
        return empty
    ai = np.asarray(pairs["i"], np.int64)
    bi = vis[np.asarray(pairs["j"], np.int64)]
    a = np.asarray(desc_a, np.float32)
    b = np.asarray(desc_b, np.float32)
    # Squared norms once per descriptor, one gathered dot product per pair.
    na = np.einsum("ij,ij->i", a, a)
    nb = np.einsum("ij,ij->i", b, b)
    d2 = np.maximum(na[ai] + nb[bi] - 2.0 * np.einsum("ij,ij->i", a[ai], b[bi]), 0.0)
    group = np.searchsorted(off, bi, side="right") - 1
    # Per (a, group): nearest and second-nearest b among the pairs, by one stable sort of an int64 key (as
    # np.lexsort, 3x faster): d2 >= 0, so its float bits (sign cleared for -0.0) sort as it does.
    d2_bits = d2.view(np.int32).astype(np.int64) & 0x7FFFFFFF
    order = np.argsort(((ai * len(off) + group) << 32) | d2_bits, kind="stable")
    ai, bi, group, d2, d2_bits = ai[order], bi[order], group[order], d2[order], d2_bits[order]
    first = np.ones(len(ai), bool)
    first[1:] = (ai[1:] != ai[:-1]) | (group[1:] != group[:-1])
    idx = np.flatnonzero(first)
    has_second = np.zeros(len(idx), bool)
    nxt = idx + 1
    inside = nxt < len(ai)
    has_second[inside] = ~first[nxt[inside]]
    second = np.full(len(idx), np.inf, np.float32)
    second[has_second] = d2[nxt[has_second]]
    ok = d2[idx] < np.float32(ratio) ** 2 * second
    if mutual:
        # b's nearest a (within its group by construction: b belongs to one group).
        ob = np.argsort((bi << 32) | d2_bits, kind="stable")
        fb = np.ones(len(ob), bool)
        fb[1:] = bi[ob][1:] != bi[ob][:-1]
        best_a = np.full(len(b), -1, np.int64)
        best_a[bi[ob][fb]] = ai[ob][fb]
        ok &= best_a[bi[idx]] == ai[idx]
    sel = idx[ok]
    out = np.stack([ai[sel], bi[sel], group[sel]], axis=1)
    return out[np.lexsort((out[:, 0], out[:, 2]))].astype(np.int64)


@dataclass(frozen=True)
class PairMatches:
    """Correspondences between two images: (M, 2) pixels in each original image, and scores (M,)."""

    uv_a: np.ndarray
    uv_b: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return int(self.uv_a.shape[0])


class OnnxPairMatcher:
    """A pairwise ONNX matcher with the XFeat-style interface: inputs image0/image1 (1,3,H,W) RGB in [0,1];
    outputs kpts0/kpts1 (1,N,2) input pixels, matches (1,N) index into kpts1 or -1, mscores0 (1,N)."""

    name = "onnx_pair"

    def __init__(self, path: str | Path, min_score: float = 0.0) -> None:
        self.model = _OnnxModel(path, "pairwise matcher")
        names = {i.name for i in self.model.inputs}
        if names != {"image0", "image1"}:
            raise FeatureError(f"pairwise matcher model {self.model.path}: inputs {sorted(names)}, "
                               "expected image0 and image1")
        need = {"kpts0", "kpts1", "matches"}
        if not need <= set(self.model.output_names):
            raise FeatureError(f"pairwise matcher model {self.model.path}: outputs {self.model.output_names}, "
                               f"expected {sorted(need)} (+ mscores0)")
        self.min_score = min_score

    def _fit(self, image: np.ndarray, hw: tuple[int, int]) -> tuple[np.ndarray, float]:
        """Letterbox a mono8 image into (H, W): scale to fit, pad bottom/right with zeros."""
        import cv2

        th, tw = hw
        h, w = image.shape
        s = min(th / h, tw / w)
        resized = cv2.resize(image, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
        canvas = np.zeros((th, tw), np.float32)
        canvas[: resized.shape[0], : resized.shape[1]] = resized / 255.0
        return np.repeat(canvas[None, None], 3, axis=1), s

    def match(self, image_a: np.ndarray, image_b: np.ndarray) -> PairMatches:
        """Match two mono8 images with the model; coordinates mapped back to each original image."""
        a, b = _as_mono8(image_a, "image_a"), _as_mono8(image_b, "image_b")
        h_in, w_in = self.model.input_hw(0)
        hw = (h_in or a.shape[0], w_in or a.shape[1])
        xa, sa = self._fit(a, hw)
        xb, sb = self._fit(b, hw)
        out = self.model.run({"image0": xa, "image1": xb})
        k0 = np.asarray(out["kpts0"], np.float32).reshape(-1, 2)
        k1 = np.asarray(out["kpts1"], np.float32).reshape(-1, 2)
        m = np.asarray(out["matches"]).reshape(-1)
        sc = np.asarray(out.get("mscores0", np.ones(len(m))), np.float32).reshape(-1)
        ok = (m >= 0) & (m < len(k1)) & (sc >= self.min_score)
        uv_a = k0[ok] / sa
        uv_b = k1[m[ok]] / sb
        inside = ((uv_a[:, 0] < a.shape[1]) & (uv_a[:, 1] < a.shape[0]) & (uv_b[:, 0] < b.shape[1])
                  & (uv_b[:, 1] < b.shape[0]))
        return PairMatches(uv_a[inside], uv_b[inside], sc[ok][inside])
