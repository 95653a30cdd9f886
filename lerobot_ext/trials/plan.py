r"""A criticality-guided trial plan for a real robot: which scene configurations to test, and their weights.

The natural distribution ``P`` is uniform over ``K`` candidate configurations (10,000 in the paper)
drawn from the workspace the user describes: plate position, banana position and banana yaw, either
in image coordinates or in table coordinates with a homography (4 point pairs, table -> image).
Each candidate maps to the 8-D features of :mod:`lerobot_ext.trials.features` (the banana's ends
are its centre +- half its length along the yaw, stem end first), is scored by the criticality
model ``C``, and ``n`` trials are drawn from the epsilon-mixture

.. math:: q_i = (1 - \epsilon)\, C_i / \textstyle\sum_j C_j + \epsilon / K

(``epsilon = 0.1``, :func:`torchrl_crit.core.proposal.mixture_proposal`) **with replacement**: the
trials are then i.i.d. draws from ``q`` and ``w_i = P_i / q_i = 1 / (K q_i)`` makes
``mean(w 1_f)`` exactly unbiased for ``mu = E_P[1_f]``. Without replacement the draws would be
dependent and ``P / q`` no longer the right weight (it would need each candidate's inclusion
probability); a configuration drawn twice is tested twice.

Writes ``plan.csv`` (trial id, configuration, features, ``C``, ``q``, ``w``), ``plan.json`` (the
settings, the candidates' hash and the plan's own hash, so that an edited plan is caught),
``candidates.npz`` (every candidate's ``C`` and ``q``, for the calibrated interval) and a
printable sheet (one small picture per trial: where the plate and the banana go).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lerobot_ext.trials.features import FEATURE_NAMES
from torchrl_crit.core.io import atomic_path, atomic_write_json, atomic_write_text

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["CONFIG_NAMES", "TrialPlan", "Workspace", "configuration_features", "draw_plan", "load_plan",
           "sample_candidates", "write_plan", "write_plan_sheet"]

#: A scene configuration: plate centre, banana centre, banana yaw (stem direction, radians).
CONFIG_NAMES = ("plate_x", "plate_y", "banana_x", "banana_y", "banana_yaw")


@dataclass
class Workspace:
    """Where the operator may place the objects (uniform over these ranges).

    Args:
        plate_x, plate_y, banana_x, banana_y: ``(low, high)`` ranges, in image pixels, or in table
            units when ``homography`` is given.
        banana_yaw: ``(low, high)`` in radians (direction from the other end to the stem), in the
            same frame as the positions.
        banana_length: the banana's length between its ends, in the positions' units.
        min_separation: plate and banana centres at least this far apart (the banana not on the plate).
        homography: 4 point pairs ``[[table_x, table_y, image_x, image_y], ...]``: positions are
            table coordinates and map to the image through the homography these pairs define.
    """

    plate_x: tuple[float, float]
    plate_y: tuple[float, float]
    banana_x: tuple[float, float]
    banana_y: tuple[float, float]
    banana_yaw: tuple[float, float] = (-math.pi, math.pi)
    banana_length: float = 60.0
    min_separation: float = 0.0
    homography: list[list[float]] | None = None
    _matrix: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("plate_x", "plate_y", "banana_x", "banana_y", "banana_yaw"):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != 2 or not value[0] <= value[1] or not all(map(math.isfinite, value)):
                raise ValueError(f"Workspace.{name} must be a finite (low, high) with low <= high, got {value}")
            setattr(self, name, value)
        if not self.banana_length > 0 or self.min_separation < 0:
            raise ValueError("banana_length must be > 0 and min_separation >= 0")
        if self.homography is not None:
            import cv2

            pairs = np.asarray(self.homography, dtype=np.float64)
            if pairs.shape != (4, 4):
                raise ValueError("homography must be 4 point pairs [[table_x, table_y, image_x, image_y], ...], "
                                 f"got shape {pairs.shape}")
            matrix = cv2.getPerspectiveTransform(pairs[:, :2].astype(np.float32), pairs[:, 2:].astype(np.float32))
            if not np.isfinite(matrix).all() or abs(np.linalg.det(matrix)) < 1e-12:
                raise ValueError("the homography's 4 point pairs are degenerate (3 of them on a line?)")
            self._matrix = matrix

    def to_image(self, xy: np.ndarray) -> np.ndarray:
        """``[..., 2]`` positions in the workspace's frame -> image pixels (identity without a homography)."""
        xy = np.asarray(xy, dtype=np.float64)
        if self._matrix is None:
            return xy
        import cv2

        return cv2.perspectiveTransform(xy.reshape(-1, 1, 2), self._matrix).reshape(xy.shape)

    def settings(self) -> dict[str, Any]:
        """The fields as plain JSON values."""
        return {k: v for k, v in asdict(self).items() if not k.startswith("_")}


def sample_candidates(workspace: Workspace, num: int = 10_000, *, seed: int = 0, max_rounds: int = 100) -> np.ndarray:
    """``[num, 5]`` configurations (:data:`CONFIG_NAMES`) uniform over the workspace, objects apart."""
    if num < 1:
        raise ValueError(f"num must be >= 1, got {num}")
    rng = np.random.default_rng(seed)
    ranges = [workspace.plate_x, workspace.plate_y, workspace.banana_x, workspace.banana_y, workspace.banana_yaw]
    kept: list[np.ndarray] = []
    have = 0
    for _ in range(max_rounds):
        batch = np.stack([rng.uniform(lo, hi, 2 * num) for lo, hi in ranges], 1)
        batch = batch[np.hypot(batch[:, 0] - batch[:, 2], batch[:, 1] - batch[:, 3]) >= workspace.min_separation]
        kept.append(batch)
        have += len(batch)
        if have >= num:
            return np.concatenate(kept)[:num]
    raise ValueError(f"the workspace leaves too few configurations with the objects {workspace.min_separation} apart")


def configuration_features(workspace: Workspace, configurations: np.ndarray) -> np.ndarray:
    """``[N, 8]`` features (:data:`~lerobot_ext.trials.features.FEATURE_NAMES`, image pixels) of configurations.

    The ends are the banana's centre +- half its length along the yaw (stem end first), mapped to the
    image with the positions.
    """
    configurations = np.asarray(configurations, dtype=np.float64)
    if configurations.ndim != 2 or configurations.shape[1] != len(CONFIG_NAMES):
        raise ValueError(f"configurations must be [N, {len(CONFIG_NAMES)}] ({CONFIG_NAMES}), got {configurations.shape}")
    plate, banana, yaw = configurations[:, 0:2], configurations[:, 2:4], configurations[:, 4]
    half = 0.5 * workspace.banana_length * np.stack([np.cos(yaw), np.sin(yaw)], 1)
    points = np.stack([plate, banana, banana + half, banana - half], 1)  # [N, 4, 2]
    return workspace.to_image(points).reshape(-1, 8)


@dataclass
class TrialPlan:
    """A drawn plan: the trials' rows and the settings that produced them.

    ``candidate_scores`` / ``candidate_proposal``: ``C`` and ``q`` of all ``K`` candidates the trials
    were drawn from (a guided plan; ``None`` for uniform trials), which the calibrated interval of
    :func:`~torchrl_crit.core.estimate.calibrated_gamma_midp_interval` simulates plans from.
    """

    table: pd.DataFrame
    settings: dict[str, Any]
    candidate_scores: np.ndarray | None = None
    candidate_proposal: np.ndarray | None = None

    @property
    def log_weight(self) -> np.ndarray:
        return np.log(self.table["w"].to_numpy(float))


def _score(model: Any, features: np.ndarray) -> np.ndarray:
    import torch

    from torchrl_crit.core.fit import predict_proba

    probs = predict_proba(model, torch.as_tensor(features, dtype=torch.float32)).numpy().astype(np.float64)
    return probs.reshape(len(features))  # [N] or [N, 1] -> [N]


def draw_plan(model: Any, workspace: Workspace, *, num_trials: int = 100, num_candidates: int = 10_000,
              epsilon: float = 0.1, seed: int = 0, candidate_seed: int | None = None,
              fit_failures: int | None = None) -> TrialPlan:
    """Score ``num_candidates`` configurations with ``model`` and draw ``num_trials`` from ``q`` (with replacement).

    Args:
        model: the criticality network (8 features -> failure logit; :func:`torchrl_crit.core.fit.predict_proba`),
            or ``None`` for uniform trials (``q = P``, every ``w = 1``: the Monte Carlo control).
        workspace: where the objects may go.
        num_trials: trials to draw (the paper: 100).
        num_candidates: candidates ``K`` (the paper: 10,000).
        epsilon: mixture weight of ``P`` (the paper: 0.1).
        seed: seed of the draw.
        candidate_seed: seed of the candidates (default ``seed``).
        fit_failures: the failures ``model`` was fitted on, where known (recorded in the settings: the
            estimate calibrates its CI under ``C`` only where ``C`` saw enough of them).

    Returns:
        :class:`TrialPlan` with columns ``trial_id``, :data:`CONFIG_NAMES`, the features, ``C``, ``q``, ``w``.
    """
    import pandas as pd
    import torch

    from torchrl_crit.core.proposal import mixture_proposal

    if num_trials < 1:
        raise ValueError(f"num_trials must be >= 1, got {num_trials}")
    candidate_seed = seed if candidate_seed is None else candidate_seed
    candidates = sample_candidates(workspace, num_candidates, seed=candidate_seed)
    features = configuration_features(workspace, candidates)
    if model is None:
        scores = np.full(num_candidates, np.nan)
        q = np.full(num_candidates, 1.0 / num_candidates)
    else:
        scores = _score(model, features)
        q = mixture_proposal(torch.as_tensor(scores), epsilon=epsilon).double().numpy()
    rng = np.random.default_rng(seed + 1_000_003)
    picked = rng.choice(num_candidates, size=num_trials, replace=True, p=q / q.sum())
    weight = 1.0 / (num_candidates * q[picked])  # w = P / q with P = 1 / K
    table = pd.DataFrame({"trial_id": np.arange(1, num_trials + 1), "candidate": picked})
    for j, name in enumerate(CONFIG_NAMES):
        table[name] = candidates[picked, j]
    for j, name in enumerate(FEATURE_NAMES):
        table[f"f_{name}"] = features[picked, j]
    table["C"], table["q"], table["w"] = scores[picked], q[picked], weight
    settings = {"num_trials": num_trials, "num_candidates": num_candidates,
                "epsilon": epsilon if model is not None else 1.0, "seed": seed, "candidate_seed": candidate_seed,
                "guided": model is not None, "replacement": True, "workspace": workspace.settings(),
                "fit_failures": None if fit_failures is None else int(fit_failures),
                "candidates_sha256": hashlib.sha256(np.ascontiguousarray(candidates).tobytes()).hexdigest()}
    if model is None:
        return TrialPlan(table=table, settings=settings)
    return TrialPlan(table=table, settings=settings, candidate_scores=scores, candidate_proposal=q / q.sum())


def _candidates_sha256(scores: np.ndarray, proposal: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(np.stack([scores, proposal]), dtype=np.float64).tobytes()).hexdigest()


def write_plan(plan: TrialPlan, folder: str | Path, *, force: bool = False) -> Path:
    """``plan.csv``, ``plan.json`` (settings + the table's hash) and, for a guided plan, ``candidates.npz``
    (every candidate's ``C`` and ``q``) in ``folder``, each written atomically.
    """
    folder = Path(folder)
    csv, meta, pool = folder / "plan.csv", folder / "plan.json", folder / "candidates.npz"
    if (csv.exists() or meta.exists()) and not force:
        raise FileExistsError(f"{folder} already holds a plan; choose another folder or pass force=True")
    text = plan.table.to_csv(index=False, float_format="%.17g")
    extra = {}
    if plan.candidate_scores is not None:
        with atomic_path(pool) as tmp, open(tmp, "wb") as handle:
            np.savez(handle, C=plan.candidate_scores, q=plan.candidate_proposal)
        extra["candidates_npz_sha256"] = _candidates_sha256(plan.candidate_scores, plan.candidate_proposal)
    elif pool.exists():
        pool.unlink()  # a uniform plan replacing a guided one (force): no stale candidates beside it
    atomic_write_text(csv, text)
    atomic_write_json(meta, {**plan.settings, **extra, "table_sha256": hashlib.sha256(text.encode()).hexdigest()})
    return csv


def load_plan(folder: str | Path) -> TrialPlan:
    """Read a plan back and check it: the table's hash, its columns, ids 1..n, ``w = 1 / (K q)``.

    Raises:
        ValueError: naming what is inconsistent (e.g. a plan edited by hand).
    """
    import pandas as pd

    folder = Path(folder)
    csv, meta = folder / "plan.csv", folder / "plan.json"
    if not csv.exists() or not meta.exists():
        raise FileNotFoundError(f"{folder} holds no plan (plan.csv and plan.json); run crit-trials plan first")
    try:
        settings = json.loads(meta.read_text())
        if not isinstance(settings, dict):
            raise TypeError(f"it holds a {type(settings).__name__}, not the plan's settings")
    except (ValueError, TypeError) as err:
        raise ValueError(f"{meta} is not a plan's settings ({type(err).__name__}: {err}): "
                         "draw a new plan with crit-trials plan") from None
    text = csv.read_text()
    if hashlib.sha256(text.encode()).hexdigest() != settings.get("table_sha256"):
        raise ValueError(f"{csv} does not match the plan it was written with (edited by hand?): "
                         "draw a new plan instead of editing one")
    table = pd.read_csv(csv)
    needed = ["trial_id", *CONFIG_NAMES, *(f"f_{n}" for n in FEATURE_NAMES), "C", "q", "w"]
    missing = [c for c in needed if c not in table]
    if missing:
        raise ValueError(f"{csv} lacks the columns {missing}")
    if table["trial_id"].tolist() != list(range(1, len(table) + 1)) or len(table) != settings["num_trials"]:
        raise ValueError(f"{csv}: trial ids must be 1..{settings['num_trials']} in order")
    expected = 1.0 / (settings["num_candidates"] * table["q"].to_numpy(float))
    bad = np.flatnonzero(~np.isclose(table["w"].to_numpy(float), expected, rtol=1e-9))
    if len(bad):
        raise ValueError(f"{csv}: w != 1 / (K q) for trial(s) {table['trial_id'].iloc[bad].tolist()}")
    settings.pop("table_sha256")
    scores = proposal = None
    digest = settings.pop("candidates_npz_sha256", None)
    if digest is not None:  # a guided plan written with its candidates (older plans have none)
        pool = folder / "candidates.npz"
        if not pool.exists():
            raise FileNotFoundError(f"{pool} is missing: plan.json says the plan was written with it; "
                                    "copy the whole plan folder")
        with np.load(pool) as arrays:
            scores, proposal = arrays["C"].astype(np.float64), arrays["q"].astype(np.float64)
        if _candidates_sha256(scores, proposal) != digest:
            raise ValueError(f"{pool} does not match the plan it was written with: draw a new plan instead of editing one")
        if len(scores) != settings["num_candidates"]:
            raise ValueError(f"{pool} holds {len(scores)} candidates, the plan {settings['num_candidates']}")
    return TrialPlan(table=table, settings=settings, candidate_scores=scores, candidate_proposal=proposal)


def write_plan_sheet(plan: TrialPlan, path: str | Path, *, image_size: tuple[int, int] | None = None,
                     columns: int = 10) -> Path:
    """A printable sheet (PNG or PDF by ``path``'s suffix): one small picture per trial, the plate as a
    circle and the banana as an arrow toward its stem, in image coordinates, numbered by trial id.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    table = plan.table
    feats = table[[f"f_{n}" for n in FEATURE_NAMES]].to_numpy(float)
    if image_size is None:
        image_size = (float(np.ceil(feats[:, 1::2].max() * 1.1)), float(np.ceil(feats[:, 0::2].max() * 1.1)))
    height, width = image_size
    rows = int(math.ceil(len(table) / columns))
    fig, axes = plt.subplots(rows, columns, figsize=(1.6 * columns, 1.3 * rows), squeeze=False)
    for ax in axes.flat:
        ax.set_axis_off()
    for ax, (_, row), f in zip(axes.flat, table.iterrows(), feats, strict=False):
        ax.set_axis_on()
        ax.set_xlim(0, width)
        ax.set_ylim(height, 0)  # image rows grow downwards
        ax.set_xticks([])
        ax.set_yticks([])
        ax.add_patch(plt.Circle((f[0], f[1]), 0.08 * min(width, height), color="tab:green", alpha=0.6))
        ax.annotate("", xy=(f[4], f[5]), xytext=(f[6], f[7]),
                    arrowprops=dict(arrowstyle="->", color="goldenrod", lw=2))
        ax.set_title(f"#{int(row['trial_id'])}", fontsize=7, pad=2)
    fig.suptitle("trial plan: plate (green), banana from its tip to the stem (arrow); image coordinates", fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format=Path(path).suffix.lstrip(".") or "png")
    plt.close(fig)
    return Path(path)
