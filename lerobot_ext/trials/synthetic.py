r"""Synthetic camera frames of the banana-on-a-plate scene with known poses (for testing the features).

A frame is a table (low-saturation beige), a green elliptic plate and a curved yellow banana with a
dark stem cap at one end, under a brightness scale and a linear lighting gradient, with Gaussian
pixel noise and optionally a light-grey gripper finger over part of the plate. The truth is the
8-D feature vector of :mod:`lerobot_ext.trials.features`: the plate ellipse's centre, the centroid
of the banana's body pixels as drawn, and the two ends of its centre line (the stem's end first).

:func:`write_synthetic_dataset` writes such frames into a LeRobotDataset (one short episode per
scene), as a real recording would hold them.
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["SceneSpec", "random_scene", "render_scene", "write_synthetic_dataset"]

_TABLE = np.array([150.0, 145.0, 135.0])
_PLATE = np.array([80.0, 150.0, 95.0])
_BANANA = np.array([230.0, 200.0, 40.0])
_FINGER = np.array([200.0, 200.0, 205.0])


@dataclass
class SceneSpec:
    """One scene (pixels; ``x`` = column, ``y`` = row).

    Args:
        plate: plate centre ``(x, y)``.
        banana: centre of the banana's chord ``(x, y)`` (the midpoint of its two ends).
        banana_yaw: direction of the chord from the opposite end to the stem end (radians).
        plate_axes: the ellipse's semi-axes (the plate seen at an angle).
        plate_angle: the ellipse's rotation (radians).
        banana_length: chord length between the ends.
        banana_bend: the centre line's sagitta over its chord (0: straight); the sign picks the side.
        banana_width: the body's largest half-width.
        stem_length: the dark stem cap beyond the stem end.
        stem_rgb: the stem cap's colour (default near-black; e.g. ``(80, 55, 20)``, a brown inside the banana's
            HSV box).
        brightness: global light scale; gradient: relative light change across the image (along
            ``gradient_angle``); noise: pixel noise (std, RGB units); occlusion: cover part of the plate.
        size: image ``(height, width)``.
    """

    plate: tuple[float, float]
    banana: tuple[float, float]
    banana_yaw: float
    plate_axes: tuple[float, float] = (34.0, 26.0)
    plate_angle: float = 0.0
    banana_length: float = 64.0
    banana_bend: float = 0.18
    banana_width: float = 8.0
    stem_length: float = 7.0
    stem_rgb: tuple[float, float, float] = (22.0, 16.0, 8.0)
    brightness: float = 1.0
    gradient: float = 0.0
    gradient_angle: float = 0.0
    noise: float = 0.0
    occlusion: bool = False
    size: tuple[int, int] = (240, 320)


def random_scene(rng: np.random.Generator, size: tuple[int, int] = (240, 320), *, occlusion_prob: float = 0.25,
                 max_tries: int = 1000) -> SceneSpec:
    """A random scene: poses uniform over the image (objects inside it and apart), random yaw, bend,
    lighting, noise and (with ``occlusion_prob``) a finger over the plate.
    """
    height, width = size
    for _ in range(max_tries):
        axes = (float(rng.uniform(26, 40)), 0.0)
        axes = (axes[0], float(axes[0] * rng.uniform(0.6, 0.9)))
        plate = (float(rng.uniform(45, width - 45)), float(rng.uniform(45, height - 45)))
        banana = (float(rng.uniform(45, width - 45)), float(rng.uniform(45, height - 45)))
        if math.dist(plate, banana) > axes[0] + 50:  # apart: the banana does not lie on the plate
            break
    else:
        raise RuntimeError(f"no scene with the objects apart in {max_tries} tries: the image {size} is too small")
    return SceneSpec(plate=plate, banana=banana, banana_yaw=float(rng.uniform(-math.pi, math.pi)),
                     plate_axes=axes, plate_angle=float(rng.uniform(0, math.pi)),
                     banana_length=float(rng.uniform(52, 72)), banana_bend=float(rng.uniform(-0.25, 0.25)),
                     banana_width=float(rng.uniform(6.5, 9.5)), brightness=float(rng.uniform(0.8, 1.15)),
                     gradient=float(rng.uniform(0.0, 0.12)), gradient_angle=float(rng.uniform(-math.pi, math.pi)),
                     noise=float(rng.uniform(2.0, 6.0)), occlusion=bool(rng.random() < occlusion_prob), size=size)


def _banana_outline(spec: SceneSpec, samples: int = 64) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The body's polygon, the centre line's stem end and opposite end (image coordinates)."""
    half = spec.banana_length / 2
    t = np.linspace(-1.0, 1.0, samples)
    # centre line in the chord frame: u along the chord (opposite end -> stem end), v a parabola of sagitta bend*L
    u = half * t
    v = spec.banana_bend * spec.banana_length * (1.0 - t * t)
    du, dv = np.full_like(t, half), -2.0 * spec.banana_bend * spec.banana_length * t
    norm = np.hypot(du, dv)
    nu, nv = -dv / norm, du / norm
    w = spec.banana_width * np.sin(np.pi * (t + 1) / 2) ** 0.6  # tapers to 0 at both ends
    c, s = math.cos(spec.banana_yaw), math.sin(spec.banana_yaw)
    # the chord's midpoint sits at spec.banana
    def to_image(uu: np.ndarray, vv: np.ndarray) -> np.ndarray:
        return np.stack([spec.banana[0] + c * uu - s * vv, spec.banana[1] + s * uu + c * vv], -1)

    side_a = to_image(u + w * nu, v + w * nv)
    side_b = to_image(u - w * nu, v - w * nv)
    polygon = np.concatenate([side_a, side_b[::-1]])
    return polygon, to_image(u[-1:], v[-1:])[0], to_image(u[:1], v[:1])[0]


def render_scene(spec: SceneSpec, rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Render ``spec``; returns the ``[H, W, 3]`` uint8 RGB frame and the true 8-D features.

    Examples:
        >>> frame, truth = render_scene(SceneSpec(plate=(60, 70), banana=(150, 90), banana_yaw=0.0))
        >>> frame.shape, frame.dtype, truth[:2].tolist()
        ((240, 320, 3), dtype('uint8'), [60.0, 70.0])
    """
    import cv2

    rng = rng if rng is not None else np.random.default_rng(0)
    height, width = spec.size
    shift = 4  # cv2's sub-pixel drawing: coordinates x 2^4
    canvas = np.tile(_TABLE, (height, width, 1))
    plate_mask = np.zeros((height, width), np.uint8)
    cv2.ellipse(plate_mask, (round(spec.plate[0] * 16), round(spec.plate[1] * 16)),
                (round(spec.plate_axes[0] * 16), round(spec.plate_axes[1] * 16)), math.degrees(spec.plate_angle),
                0, 360, 255, -1, cv2.LINE_8, shift)
    canvas[plate_mask > 0] = _PLATE
    polygon, stem_end, opposite_end = _banana_outline(spec)
    body = np.zeros((height, width), np.uint8)
    cv2.fillPoly(body, [np.round(polygon * 16).astype(np.int32)], 255, cv2.LINE_8, shift)
    # the stem cap: a short dark segment beyond the stem end, along the chord's direction
    direction = np.array([math.cos(spec.banana_yaw), math.sin(spec.banana_yaw)])
    tip = stem_end + spec.stem_length * direction
    stem = np.zeros((height, width), np.uint8)
    cv2.line(stem, tuple(np.round(stem_end * 16).astype(int)), tuple(np.round(tip * 16).astype(int)), 255,
             max(2, round(spec.banana_width * 0.45)), cv2.LINE_8, shift)
    stem &= ~body
    canvas[body > 0] = _BANANA
    canvas[stem > 0] = np.asarray(spec.stem_rgb, dtype=np.float64)
    ys, xs = np.nonzero(body)
    truth = np.array([spec.plate[0], spec.plate[1], xs.mean(), ys.mean(), *stem_end, *opposite_end])
    if spec.occlusion:  # a finger from the image's top edge over part of the plate's rim
        angle = rng.uniform(-math.pi, math.pi)
        edge = np.array(spec.plate) + 0.95 * np.array([spec.plate_axes[0] * math.cos(angle),
                                                       spec.plate_axes[1] * math.sin(angle)])
        half_width = rng.uniform(5, 9)
        x0, x1 = int(edge[0] - half_width), int(edge[0] + half_width)
        canvas[: int(min(edge[1] + rng.uniform(4, 10), height)), max(x0, 0): max(x1, 0)] = _FINGER
    # lighting: brightness times a linear gradient across the image, then pixel noise
    yy, xx = np.mgrid[0:height, 0:width]
    along = ((xx - width / 2) * math.cos(spec.gradient_angle) + (yy - height / 2) * math.sin(spec.gradient_angle))
    light = spec.brightness * (1.0 + spec.gradient * along / (max(height, width) / 2))
    canvas = canvas * light[..., None] + rng.normal(0.0, spec.noise, canvas.shape)
    return np.clip(np.rint(canvas), 0, 255).astype(np.uint8), truth


def write_synthetic_dataset(root: str | Path, scenes: list[SceneSpec], *, repo_id: str = "local/banana_synthetic",
                            image_key: str = "observation.images.front", frames_per_episode: int = 2,
                            seed: int = 0) -> tuple[Any, np.ndarray]:
    """Write one episode per scene (its frames: the rendered scene) into a new LeRobotDataset at ``root``.

    Written to ``root.tmp`` and renamed when complete. Returns the dataset and the true features
    ``[episodes, 8]``.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if root.exists():
        raise FileExistsError(f"{root} exists; remove it or choose another dataset root")
    if not scenes:
        raise ValueError("no scenes to write")
    height, width = scenes[0].size
    if any(s.size != (height, width) for s in scenes):
        raise ValueError("all scenes must have the same image size")
    tmp = root.with_name(root.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    features = {
        image_key: {"dtype": "image", "shape": (height, width, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (6,), "names": None},
        "action": {"dtype": "float32", "shape": (6,), "names": None},
    }
    dataset = LeRobotDataset.create(repo_id=repo_id, root=tmp, fps=10, use_videos=False, features=features)
    rng = np.random.default_rng(seed)
    truths = []
    for spec in scenes:
        frame, truth = render_scene(spec, rng)
        truths.append(truth)
        for _ in range(frames_per_episode):
            dataset.add_frame({image_key: frame, "observation.state": np.zeros(6, np.float32),
                               "action": np.zeros(6, np.float32), "task": "put the banana on the plate"})
        dataset.save_episode()
    dataset.finalize()
    os.replace(tmp, root)
    return LeRobotDataset(repo_id, root=root), np.stack(truths)
