r"""Scene features of the real-robot task (banana on a plate) from the first RGB frame of an episode.

The criticality model of the real-robot domain (``../shared/docs/METHOD.md``, real robot) reads an
8-D vector in image coordinates (pixels; ``x`` = column, ``y`` = row):

.. math:: f = [p_x, p_y, b_x, b_y, s_x, s_y, o_x, o_y]

the plate's centre ``p``, the banana's centroid ``b``, its stem end ``s`` and its other end ``o``.
Each object is segmented in HSV (OpenCV's ranges: H in [0, 179], S and V in [0, 255]) with the
paper's thresholds, plate H[43, 88] S[28, 185] V[35, 205] and banana H[8, 38] S[65, 255] V[45, 255],
and its largest connected component is kept. The plate's centre is the centre of the ellipse fitted
to the convex hull of its outline (``cv2.fitEllipse``: a notch that the gripper cuts into the rim is
bridged, and moves the centre less than it moves the pixel centroid). The banana's ends are the extremes of its pixels along their first principal axis
(PCA): the mean of the pixels within ``end_depth_px`` of each extreme projection. The stem is the
darker end, dark *relative to the banana* so that it holds under any light: the patch of pixels with
``V <= stem_value_ratio * median(V of the banana)`` on the banana or within ``stem_search_px`` of it
(a brown stem inside the banana's HSV box included) decides which end, by the distance of its centroid
to each.

An object that is not found is an error of that frame (:class:`FrameFeatures` ``error``; the
features are NaN), never a zero.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from torchrl_crit.core.io import atomic_path

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["FEATURE_NAMES", "FeatureConfig", "FrameFeatures", "HSVRange", "dataset_first_frames", "extract_features",
           "features_table", "folder_frames", "write_overlay"]

#: The 8 features, in order (image pixels; x = column, y = row).
FEATURE_NAMES = ("plate_x", "plate_y", "banana_x", "banana_y", "stem_x", "stem_y", "opposite_x", "opposite_y")


@dataclass(frozen=True)
class HSVRange:
    """An inclusive HSV box in OpenCV's ranges (H in [0, 179], S and V in [0, 255])."""

    low: tuple[int, int, int]
    high: tuple[int, int, int]

    def __post_init__(self) -> None:
        limits = (179, 255, 255)
        for name, value in (("low", self.low), ("high", self.high)):
            if len(value) != 3 or any(not 0 <= v <= m for v, m in zip(value, limits, strict=True)):
                raise ValueError(f"HSVRange.{name}={value} must be 3 values within H [0, 179], S and V [0, 255]")
        if any(lo > hi for lo, hi in zip(self.low, self.high, strict=True)):
            raise ValueError(f"HSVRange low {self.low} must not exceed high {self.high} in any channel")

    def mask(self, hsv: np.ndarray) -> np.ndarray:
        """``uint8`` mask (255 inside) of an ``[H, W, 3]`` HSV image."""
        import cv2

        return cv2.inRange(hsv, np.array(self.low, np.uint8), np.array(self.high, np.uint8))


@dataclass
class FeatureConfig:
    """Segmentation settings (defaults: the paper's thresholds).

    Args:
        plate, banana: HSV boxes of the two objects.
        stem_value_ratio: pixels on or near the banana at most this share of the banana's median brightness
            (V) form the stem's dark patch (relative: the same under 0.5x-1.5x light).
        stem_search_px: how far around the banana mask the dark patch is looked for.
        min_area_px: smallest component that counts as found.
        end_depth_px: a banana end is the mean of its pixels within this depth of the extreme projection.
    """

    plate: HSVRange = field(default_factory=lambda: HSVRange((43, 28, 35), (88, 185, 205)))
    banana: HSVRange = field(default_factory=lambda: HSVRange((8, 65, 45), (38, 255, 255)))
    stem_value_ratio: float = 0.5
    stem_search_px: int = 8
    min_area_px: int = 40
    end_depth_px: float = 2.0

    def __post_init__(self) -> None:
        for name in ("plate", "banana"):
            value = getattr(self, name)
            if isinstance(value, dict):  # from a config file
                value = HSVRange(tuple(value["low"]), tuple(value["high"]))
                setattr(self, name, value)
            if not isinstance(value, HSVRange):
                raise TypeError(f"FeatureConfig.{name} must be an HSVRange or {{'low': [h, s, v], 'high': [...]}}")
        if not 0.0 < self.stem_value_ratio < 1.0:
            raise ValueError(f"stem_value_ratio must lie in (0, 1) (a share of the banana's median V), got "
                             f"{self.stem_value_ratio}")
        if self.stem_search_px < 1 or self.min_area_px < 1 or self.end_depth_px <= 0:
            raise ValueError("stem_search_px and min_area_px must be >= 1 and end_depth_px > 0")


@dataclass
class FrameFeatures:
    """The features of one frame, what was found, and why not.

    Attributes:
        values: the 8 features (:data:`FEATURE_NAMES`), NaN where not found.
        plate_found, banana_found, stem_found: detection flags.
        error: empty when everything was found, else what was missing.
        masks: the plate and banana masks and the dark patch (for the overlay).
    """

    values: np.ndarray
    plate_found: bool
    banana_found: bool
    stem_found: bool
    error: str = ""
    masks: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    @property
    def found(self) -> bool:
        return self.plate_found and self.banana_found and self.stem_found

    def as_dict(self) -> dict[str, Any]:
        """A table row: the 8 features, the flags and the error."""
        row: dict[str, Any] = {name: float(v) for name, v in zip(FEATURE_NAMES, self.values, strict=True)}
        row.update(plate_found=self.plate_found, banana_found=self.banana_found, stem_found=self.stem_found,
                   found=self.found, error=self.error)
        return row


def _as_rgb_uint8(image: Any) -> np.ndarray:
    """``[H, W, 3]`` uint8 RGB from a uint8 HWC array or a float CHW/HWC array in [0, 1] (LeRobot's)."""
    array = np.asarray(image.numpy() if hasattr(image, "numpy") else image)
    if array.ndim != 3:
        raise ValueError(f"expected an RGB image [H, W, 3] or [3, H, W], got shape {array.shape}")
    if array.shape[0] == 3 and array.shape[-1] != 3:
        array = np.transpose(array, (1, 2, 0))
    if array.shape[-1] != 3:
        raise ValueError(f"expected 3 colour channels, got shape {array.shape}")
    if array.dtype != np.uint8:
        if array.max() > 1.0 + 1e-6 or array.min() < -1e-6:
            raise ValueError("a float image must hold values in [0, 1] (LeRobot's decoded frames do)")
        array = np.rint(array * 255.0).astype(np.uint8)
    return np.ascontiguousarray(array)


def _largest_component(mask: np.ndarray, min_area: int) -> np.ndarray | None:
    import cv2

    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if count <= 1:
        return None
    areas = stats[1:, cv2.CC_STAT_AREA]
    best = int(np.argmax(areas))
    if areas[best] < min_area:
        return None
    return np.where(labels == best + 1, 255, 0).astype(np.uint8)


def extract_features(image: Any, config: FeatureConfig | None = None) -> FrameFeatures:
    """The 8-D scene features of one RGB frame (see the module docstring for the method).

    Args:
        image: ``[H, W, 3]`` uint8 RGB, or a float image in ``[0, 1]`` (``[3, H, W]`` as LeRobot decodes it).
        config: segmentation settings.

    Returns:
        :class:`FrameFeatures`; ``error`` names what was not found (its features are NaN).

    Examples:
        >>> from lerobot_ext.trials.synthetic import SceneSpec, render_scene
        >>> frame, truth = render_scene(SceneSpec(plate=(60, 70), banana=(150, 90), banana_yaw=0.3))
        >>> found = extract_features(frame)
        >>> found.found, bool(np.abs(found.values - truth).max() < 3.0)
        (True, True)
    """
    import cv2

    config = config or FeatureConfig()
    rgb = _as_rgb_uint8(image)
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    values = np.full(8, np.nan)
    errors = []
    masks: dict[str, np.ndarray] = {}

    plate = _largest_component(config.plate.mask(hsv), config.min_area_px)
    plate_found = plate is not None
    if plate_found:
        masks["plate"] = plate
        contours, _ = cv2.findContours(plate, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        hull = cv2.convexHull(max(contours, key=len))  # bridges a notch that an occluder cuts into the rim
        if len(hull) >= 5:
            (cx, cy), _, _ = cv2.fitEllipse(hull)
        else:  # too small for an ellipse: the pixel centroid
            ys, xs = np.nonzero(plate)
            cx, cy = xs.mean(), ys.mean()
        values[0:2] = cx, cy
    else:
        errors.append(f"no plate (no component of >= {config.min_area_px} px in {config.plate})")

    banana = _largest_component(config.banana.mask(hsv), config.min_area_px)
    banana_found = banana is not None
    stem_found = False
    if banana_found:
        masks["banana"] = banana
        ys, xs = np.nonzero(banana)
        points = np.stack([xs, ys], 1).astype(np.float64)
        centroid = points.mean(0)
        values[2:4] = centroid
        # first principal axis of the banana's pixels; its ends: the pixels within end_depth_px of each extreme
        _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
        projection = (points - centroid) @ vt[0]
        ends = [points[projection <= projection.min() + config.end_depth_px].mean(0),
                points[projection >= projection.max() - config.end_depth_px].mean(0)]
        # the stem's dark patch: pixels on the banana or next to it, dark relative to the banana's median V
        near = cv2.dilate(banana, np.ones((2 * config.stem_search_px + 1,) * 2, np.uint8))
        threshold = config.stem_value_ratio * float(np.median(hsv[..., 2][banana > 0]))
        dark = np.where((hsv[..., 2] <= threshold) & (near > 0), 255, 0).astype(np.uint8)
        patch = _largest_component(dark, 3)
        if patch is not None:
            masks["stem"] = patch
            py, px = np.nonzero(patch)
            patch_centre = np.array([px.mean(), py.mean()])
            distances = [float(np.hypot(*(end - patch_centre))) for end in ends]
            stem = int(np.argmin(distances))
            if math.isclose(distances[0], distances[1], rel_tol=0.05):
                errors.append("the stem's dark patch is as far from both banana ends: the stem end is ambiguous")
            else:
                stem_found = True
                values[4:6] = ends[stem]
                values[6:8] = ends[1 - stem]
        else:
            errors.append(f"no dark stem patch (V <= {config.stem_value_ratio:g} x the banana's median, "
                          f"{threshold:.0f}) on the banana or within {config.stem_search_px} px of it")
    else:
        errors.append(f"no banana (no component of >= {config.min_area_px} px in {config.banana})")
    return FrameFeatures(values=values, plate_found=plate_found, banana_found=banana_found, stem_found=stem_found,
                         error="; ".join(errors), masks=masks)


def write_overlay(path: str | Path, image: Any, features: FrameFeatures) -> None:
    """A PNG of ``image`` with the masks' outlines and the features drawn on it (written atomically).

    Plate outline and centre in green, banana outline and centroid in yellow, the stem end in red and
    the other end in blue; the error (if any) printed at the top.
    """
    import cv2

    bgr = cv2.cvtColor(_as_rgb_uint8(image), cv2.COLOR_RGB2BGR)
    for name, colour in (("plate", (0, 200, 0)), ("banana", (0, 220, 255)), ("stem", (40, 40, 200))):
        if name in features.masks:
            contours, _ = cv2.findContours(features.masks[name], cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(bgr, contours, -1, colour, 1)
    for (i, colour) in ((0, (0, 200, 0)), (2, (0, 220, 255)), (4, (0, 0, 255)), (6, (255, 0, 0))):
        x, y = features.values[i:i + 2]
        if np.isfinite(x) and np.isfinite(y):
            cv2.circle(bgr, (round(float(x)), round(float(y))), 3, colour, -1)
    if features.error:
        cv2.putText(bgr, features.error[:80], (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (0, 0, 255), 1)
    ok, png = cv2.imencode(".png", bgr)
    if not ok:
        raise OSError(f"could not encode the overlay of {path} as PNG")
    with atomic_path(path) as tmp:
        tmp.write_bytes(png.tobytes())


def features_table(frames: Iterable[tuple[dict[str, Any], Any]], config: FeatureConfig | None = None, *,
                   overlay_dir: str | Path | None = None, progress: bool = True) -> pd.DataFrame:
    """Features of many frames: one row per ``(identity, image)`` pair (the identity's columns first).

    A frame whose image cannot be read or whose objects are not found is a row with NaN features,
    ``found`` False and the reason in ``error``. ``overlay_dir``: one overlay PNG per frame, named
    after the identity's values.
    """
    import pandas as pd
    from tqdm.auto import tqdm

    config = config or FeatureConfig()
    rows = []
    for identity, image in tqdm(frames, desc="scene features", disable=not progress):
        if isinstance(image, Exception):  # the frame could not be read
            row = {**identity, **FrameFeatures(np.full(8, np.nan), False, False, False,
                                               error=f"unreadable frame: {image}").as_dict()}
        else:
            features = extract_features(image, config)
            row = {**identity, **features.as_dict()}
            if overlay_dir is not None:
                name = "_".join(str(v) for v in identity.values()).replace("/", "_").replace(".", "_")
                write_overlay(Path(overlay_dir) / f"{name}.png", image, features)
        rows.append(row)
    return pd.DataFrame(rows)


def dataset_first_frames(dataset: Any, image_key: str) -> Iterator[tuple[dict[str, Any], Any]]:
    """``({"episode_index": i}, first RGB frame)`` of every episode of a LeRobotDataset."""
    if image_key not in dataset.meta.features:
        images = [k for k, v in dataset.meta.features.items() if v.get("dtype") in ("image", "video")]
        raise KeyError(f"the dataset has no image key {image_key!r}; its image keys: {images}")
    episodes = dataset.meta.episodes
    mapping = getattr(dataset, "absolute_to_relative_idx", None)
    for episode, first in zip(episodes["episode_index"], episodes["dataset_from_index"], strict=True):
        row = int(mapping[int(first)]) if mapping is not None else int(first)
        yield {"episode_index": int(episode)}, dataset[row][image_key]


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def folder_frames(folder: str | Path) -> Iterator[tuple[dict[str, Any], Any]]:
    """``({"file": name}, RGB image)`` of every PNG/JPEG file in ``folder`` (sorted by name); an unreadable
    file yields its error in place of the image.
    """
    import cv2

    folder = Path(folder)
    if not folder.is_dir():
        raise NotADirectoryError(f"{folder} is not a folder of images")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise FileNotFoundError(f"{folder} holds no {'/'.join(IMAGE_SUFFIXES)} files")
    for path in files:
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            yield {"file": path.name}, OSError(f"{path.name} is not a readable image")
        else:
            yield {"file": path.name}, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
