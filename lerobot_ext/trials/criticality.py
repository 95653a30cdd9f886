"""The real-robot criticality model: the ``real_robot`` preset fitted on trial features and outcomes.

Joins a features table (``crit-trials features``: one row per episode or file, the 8 features and
``found``) with a labels table (the same key column and ``outcome``: ``success``/``failure``) and
fits ``8 -> 32 -> 1`` (ReLU, dropout 0.5, 500 epochs, lr 3e-3, wd 6e-3, batch 16, patience 80; the
paper's) with :func:`torchrl_crit.core.fit.fit_criticality` (the epoch of best validation average
precision is kept). Rows whose features were not found cannot be used and are listed.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import numpy as np

from lerobot_ext.trials.features import FEATURE_NAMES
from lerobot_ext.trials.outcomes import OUTCOMES

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["fit_trial_criticality"]


def fit_trial_criticality(features: pd.DataFrame, labels: pd.DataFrame, *, key: str | None = None, seed: int = 0,
                          progress: bool = False) -> tuple[Any, dict[str, Any]]:
    """Fit the ``real_robot`` preset on the rows of ``features`` that ``labels`` labels.

    Args:
        features: a features table (its first column, or ``key``, identifies the row).
        labels: ``key`` and ``outcome`` per labelled row.
        key: the join column (default: the features table's first column, ``episode_index`` or ``file``).
        seed: seed of the split, the initialisation and the shuffling.
        progress: a tqdm bar over epochs.

    Returns:
        ``(model, metadata)``: the fitted network (eval mode) and what to save beside it (validation
        metrics, counts, the rows left out and why).

    Raises:
        ValueError: on a missing column, an unknown outcome, or a single-class label set.
    """
    import torch

    from torchrl_crit.core.criticality.presets import get_preset, make_criticality_model
    from torchrl_crit.core.fit import fit_criticality

    key = key or features.columns[0]
    for table, name, columns in ((features, "features", [key, *FEATURE_NAMES, "found"]),
                                 (labels, "labels", [key, "outcome"])):
        missing = [c for c in columns if c not in table]
        if missing:
            raise ValueError(f"the {name} table lacks the columns {missing} (it has {list(table.columns)})")
    labels = labels.reset_index(drop=True)  # rows by position (a concatenated table repeats its index)
    outcome = labels["outcome"].astype(str).str.strip().str.lower()
    bad = labels.loc[~outcome.isin(list(OUTCOMES)), key].tolist()
    if bad:
        raise ValueError(f"labels with an outcome other than {sorted(OUTCOMES)}: {key} {bad[:10]}")
    twice = labels[key].duplicated(keep=False)
    if twice.any():  # one frame, one outcome: a second label would count it twice, or as both
        failed_by_key = outcome[twice].map(OUTCOMES).groupby(labels.loc[twice, key])
        both = sorted(str(k) for k, failed in failed_by_key if failed.nunique() > 1)
        raise ValueError(f"labels that name a {key} more than once: "
                         + (f"{both[:10]} labelled both success and failure" if both
                            else f"{sorted(map(str, labels.loc[twice, key].unique()))[:10]} repeated")
                         + "; keep one row per frame")
    joined = features.merge(labels.assign(failed=outcome.map(OUTCOMES))[[key, "failed"]], on=key, how="inner")
    unusable = joined.loc[~joined["found"].astype(bool), key].tolist()
    joined = joined[joined["found"].astype(bool)]
    y = joined["failed"].to_numpy(bool)
    if len(joined) < 4 or y.all() or not y.any():
        raise ValueError(f"{len(joined)} usable labelled rows with {int(y.sum())} failures: the fit needs both "
                         "outcomes among rows whose features were found")
    torch.manual_seed(seed)
    config = dataclasses.replace(get_preset("real_robot").fit, seed=seed, progress=progress)  # the preset stays as is
    model = make_criticality_model("real_robot")
    result = fit_criticality(model, torch.as_tensor(joined[list(FEATURE_NAMES)].to_numpy(np.float32)),
                             torch.as_tensor(y, dtype=torch.float32), config=config)
    model.eval()
    metadata = {"preset": "real_robot", "features": list(FEATURE_NAMES), "rows": int(len(joined)),
                "failures": int(y.sum()), "best_epoch": int(result.best_epoch),
                "val_metrics": {k: float(v) for k, v in result.val_metrics.items()},
                "left_out_not_found": [str(k) for k in unusable], "seed": seed}
    return model, metadata
