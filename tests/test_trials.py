"""Real-robot trials: scene features from synthetic frames with known poses, LeRobot datasets and folders."""

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from lerobot_ext.trials.cli import main as crit_trials  # noqa: E402
from lerobot_ext.trials.features import (  # noqa: E402
    FEATURE_NAMES,
    FeatureConfig,
    HSVRange,
    extract_features,
)
from lerobot_ext.trials.synthetic import (  # noqa: E402
    SceneSpec,
    random_scene,
    render_scene,
    write_synthetic_dataset,
)


def point_errors(values, truth):
    """Pixel distance of each of the 4 points (plate, banana, stem end, other end) to the truth."""
    diff = (np.asarray(values) - np.asarray(truth)).reshape(4, 2)
    return np.hypot(diff[:, 0], diff[:, 1])


def without_plate(frame):
    """The frame with every plate-coloured pixel painted as the table."""
    hsv = cv2.cvtColor(frame, cv2.COLOR_RGB2HSV)
    out = frame.copy()
    out[FeatureConfig().plate.mask(hsv) > 0] = (150, 145, 135)
    return out


def test_features_recover_known_poses_within_3_px_on_95_percent_of_frames():
    # 200 scenes: random poses, yaw, bend, lighting (0.8-1.15 x, gradient <= 12%), noise 2-6, a finger over
    # the plate in ~25%; found + all 4 points within 3 px on >= 95% of frames, the rest reported
    rng = np.random.default_rng(0)
    within, not_found, occluded = 0, [], 0
    for _ in range(200):
        spec = random_scene(rng)
        occluded += spec.occlusion
        frame, truth = render_scene(spec, rng)
        found = extract_features(frame)
        if not found.found:
            assert found.error and np.isnan(found.values[4:]).all()  # a reason, never a silent zero
            not_found.append(found.error)
            continue
        within += bool(point_errors(found.values, truth).max() < 3.0)
    assert 30 <= occluded <= 70
    assert within >= 190, (within, not_found)
    assert len(not_found) <= 5, not_found


def test_stem_end_is_the_dark_end_whichever_way_the_banana_points():
    for yaw in np.linspace(-np.pi, np.pi, 12, endpoint=False):
        frame, truth = render_scene(SceneSpec(plate=(70, 70), banana=(200, 150), banana_yaw=float(yaw)))
        found = extract_features(frame)
        assert found.found, found.error
        errors = point_errors(found.values, truth)
        assert errors.max() < 3.0, (yaw, errors)
        swapped = point_errors(np.r_[found.values[:4], found.values[6:], found.values[4:6]], truth)
        assert swapped[2] > 40  # the ends are far apart: picking the wrong one would show


def test_a_frame_without_a_plate_is_an_error_of_that_frame():
    frame, truth = render_scene(SceneSpec(plate=(70, 70), banana=(200, 150), banana_yaw=0.5))
    found = extract_features(without_plate(frame))
    assert not found.plate_found and found.banana_found and found.stem_found and not found.found
    assert "no plate" in found.error
    assert np.isnan(found.values[:2]).all() and point_errors(found.values, truth)[1:].max() < 3.0
    row = found.as_dict()
    assert list(row)[:8] == list(FEATURE_NAMES) and row["found"] is False and "no plate" in row["error"]


def test_hsv_ranges_are_validated():
    with pytest.raises(ValueError, match="H \\[0, 179\\]"):
        HSVRange((0, 0, 0), (200, 255, 255))
    with pytest.raises(ValueError, match="must not exceed"):
        HSVRange((50, 0, 0), (40, 255, 255))
    config = FeatureConfig(plate={"low": [43, 28, 35], "high": [88, 185, 205]})
    assert config.plate == FeatureConfig().plate
    with pytest.raises(ValueError, match="stem_max_value"):
        FeatureConfig(stem_max_value=300)


def test_cli_features_of_a_lerobot_dataset(tmp_path):
    rng = np.random.default_rng(1)
    scenes = [random_scene(rng, occlusion_prob=0.0) for _ in range(8)]
    _, truths = write_synthetic_dataset(tmp_path / "banana", scenes, seed=1)
    out = tmp_path / "features.csv"
    assert crit_trials(["features", "--dataset", str(tmp_path / "banana"), "--out", str(out), "--no-progress"]) == 0
    import pandas as pd

    table = pd.read_csv(out)
    assert list(table.columns[:9]) == ["episode_index", *FEATURE_NAMES]
    assert table["episode_index"].tolist() == list(range(8)) and table["found"].all()
    errors = np.array([point_errors(row[list(FEATURE_NAMES)].to_numpy(float), truth).max()
                       for (_, row), truth in zip(table.iterrows(), truths, strict=True)])
    assert (errors < 3.0).sum() >= 7 and errors.max() < 5.0, errors  # as the 200-frame test: >= 95% within 3 px
    overlays = sorted((tmp_path / "features_overlays").glob("*.png"))
    assert len(overlays) == 8 and cv2.imread(str(overlays[0])).shape == (240, 320, 3)
    # nothing overwritten without --force; a wrong image key names the keys the dataset has
    before = out.read_bytes()
    with pytest.raises(SystemExit, match="exists; pass --force"):
        crit_trials(["features", "--dataset", str(tmp_path / "banana"), "--out", str(out)])
    with pytest.raises(SystemExit, match="observation.images.front"):
        crit_trials(["features", "--dataset", str(tmp_path / "banana"), "--out", str(tmp_path / "b.csv"),
                     "--image-key", "observation.images.wrist"])
    assert out.read_bytes() == before and not (tmp_path / "b.csv").exists()


def test_cli_features_of_an_image_folder_reports_each_bad_file(tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    good, truth = render_scene(SceneSpec(plate=(70, 70), banana=(200, 150), banana_yaw=2.0))
    cv2.imwrite(str(frames / "a_good.png"), cv2.cvtColor(good, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(frames / "b_no_plate.jpg"), cv2.cvtColor(without_plate(good), cv2.COLOR_RGB2BGR),
                [cv2.IMWRITE_JPEG_QUALITY, 95])
    (frames / "c_broken.png").write_bytes(b"not an image")
    (frames / "notes.txt").write_text("ignored")
    out = tmp_path / "features.csv"
    assert crit_trials(["features", "--images", str(frames), "--out", str(out), "--no-overlays",
                        "--no-progress"]) == 0
    import pandas as pd

    table = pd.read_csv(out, keep_default_na=False)
    assert table["file"].tolist() == ["a_good.png", "b_no_plate.jpg", "c_broken.png"]
    assert table["found"].tolist() == [True, False, False]
    assert point_errors(table.loc[0, list(FEATURE_NAMES)].to_numpy(float), truth).max() < 3.0
    assert "no plate" in table.loc[1, "error"] and "not a readable image" in table.loc[2, "error"]
    assert table.loc[2, "plate_x"] == "" or np.isnan(float(table.loc[2, "plate_x"]))  # NaN, never 0
