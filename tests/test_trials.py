"""Real-robot trials: scene features from synthetic frames with known poses, LeRobot datasets and folders."""

import dataclasses

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")
torch = pytest.importorskip("torch")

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


@pytest.mark.slow
def test_features_recover_known_poses_within_3_px_on_95_percent_of_frames(tmp_path):
    # 200 scenes written into a LeRobotDataset (one episode each): random poses, yaw, bend, lighting (0.8-1.15 x,
    # gradient <= 12%), noise 2-6, a finger over the plate in ~25%; read back through the dataset path of
    # crit-trials features: all 4 points within 3 px on >= 95% of frames, the rest reported
    from lerobot_ext.trials.features import dataset_first_frames, features_table

    rng = np.random.default_rng(0)
    scenes = [random_scene(rng) for _ in range(200)]
    dataset, truths = write_synthetic_dataset(tmp_path / "synthetic", scenes, frames_per_episode=1, seed=0)
    table = features_table(dataset_first_frames(dataset, "observation.images.front"), progress=False)
    assert table["episode_index"].tolist() == list(range(200))
    within, not_found = 0, []
    for (_, row), truth in zip(table.iterrows(), truths, strict=True):
        values = row[list(FEATURE_NAMES)].to_numpy(float)
        if not row["found"]:
            assert row["error"] and np.isnan(values[4:]).all()  # a reason, never a silent zero
            not_found.append(row["error"])
            continue
        within += bool(point_errors(values, truth).max() < 3.0)
    assert 30 <= sum(s.occlusion for s in scenes) <= 70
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
    with pytest.raises(ValueError, match="stem_value_ratio"):
        FeatureConfig(stem_value_ratio=1.5)


def test_cli_features_of_a_lerobot_dataset(tmp_path, capsys):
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
    assert crit_trials(["features", "--dataset", str(tmp_path / "banana"), "--out", str(out)]) == 2
    assert "exists; pass --force" in capsys.readouterr().err
    assert crit_trials(["features", "--dataset", str(tmp_path / "banana"), "--out", str(tmp_path / "b.csv"),
                     "--image-key", "observation.images.wrist"]) == 2
    assert "observation.images.front" in capsys.readouterr().err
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


# -- plan, outcomes, estimate ------------------------------------------------------------------
from lerobot_ext.trials.outcomes import (  # noqa: E402
    estimate_trials,
    outcomes_from_flags,
    read_outcomes,
    record_interactive,
)
from lerobot_ext.trials.plan import (  # noqa: E402
    Workspace,
    configuration_features,
    draw_plan,
    load_plan,
    sample_candidates,
    write_plan,
    write_plan_sheet,
)

WORKSPACE = Workspace(plate_x=(40, 280), plate_y=(40, 200), banana_x=(40, 280), banana_y=(40, 200),
                      banana_length=60, min_separation=70)


def operator_failure_probability(features):
    """The simulated operator's known failure probability: the banana far from the plate fails."""
    distance = np.hypot(features[:, 2] - features[:, 0], features[:, 3] - features[:, 1])
    return 1.0 / (1.0 + np.exp(-(distance - 230.0) / 12.0))


class DistanceModel(torch.nn.Module):
    """A fixed criticality model (logit of a shifted distance rule), as a fitted one would roughly be."""

    def forward(self, x):
        distance = torch.hypot(x[..., 2] - x[..., 0], x[..., 3] - x[..., 1])
        return ((distance - 200.0) / 15.0).unsqueeze(-1)



def test_configuration_features_through_a_homography():
    # table metres -> image pixels: x 100 px/m from 20 px, y 100 px/m from 30 px (an affine homography)
    pairs = [[0, 0, 20, 30], [1, 0, 120, 30], [0, 1, 20, 130], [1, 1, 120, 130]]
    workspace = Workspace(plate_x=(0, 1), plate_y=(0, 1), banana_x=(0, 1), banana_y=(0, 1), banana_length=0.4,
                          homography=pairs)
    config = np.array([[0.2, 0.3, 0.7, 0.5, 0.0]])  # stem toward +x
    assert configuration_features(workspace, config)[0] == pytest.approx([40, 60, 90, 80, 110, 80, 70, 80])
    with pytest.raises(ValueError, match="degenerate"):
        Workspace(plate_x=(0, 1), plate_y=(0, 1), banana_x=(0, 1), banana_y=(0, 1),
                  homography=[[0, 0, 0, 0], [1, 1, 1, 1], [2, 2, 2, 2], [3, 3, 3, 3]])
    with pytest.raises(ValueError, match="plate_x"):
        Workspace(plate_x=(5, 1), plate_y=(0, 1), banana_x=(0, 1), banana_y=(0, 1))


def test_plan_weights_are_p_over_q_and_the_estimate_is_unbiased():
    # 400 plans of 100 guided trials with the simulated operator: the mean IS estimate matches the truth
    # (a z-test on the replications), weights are exactly 1 / (K q)
    truth = operator_failure_probability(configuration_features(WORKSPACE, sample_candidates(WORKSPACE, 200_000,
                                                                                             seed=99))).mean()
    model = DistanceModel()
    rates = []
    for rep in range(400):
        plan = draw_plan(model, WORKSPACE, num_trials=100, num_candidates=10_000, seed=rep)
        table = plan.table
        assert np.allclose(table["w"], 1.0 / (10_000 * table["q"])) and (table["q"] >= 0.1 / 10_000 - 1e-15).all()
        features = table[[c for c in table if c.startswith("f_")]].to_numpy()
        failed = np.random.default_rng(rep).random(100) < operator_failure_probability(features)
        rates.append(float(np.mean(table["w"] * failed)))
    rates = np.array(rates)
    z = (rates.mean() - truth) / (rates.std(ddof=1) / np.sqrt(len(rates)))
    assert abs(z) < 3.0, (rates.mean(), truth, z)
    assert 0.015 < truth < 0.035  # rare: ~2.4% of configurations fail


def test_the_cycle_covers_the_truth_at_its_nominal_level_and_beats_uniform_trials():
    # 200 plans of 100 guided trials -> the simulated operator's outcomes -> estimate_trials (the default,
    # calibrated CI): coverage of the truth within 93-97% up to the binomial noise of 200 plans, and the CI
    # narrower than uniform trials' Clopper-Pearson. C (DistanceModel) is off in level and edge from the
    # operator, as a fitted one is.
    truth = operator_failure_probability(configuration_features(WORKSPACE, sample_candidates(WORKSPACE, 200_000,
                                                                                             seed=99))).mean()
    model, covered, width, used, uniform_width = DistanceModel(), [], [], [], []
    for rep in range(200):
        for guided in (True, False):
            plan = draw_plan(model if guided else None, WORKSPACE, num_trials=100, num_candidates=10_000,
                             seed=10_000 + rep, fit_failures=54)
            features = plan.table[[c for c in plan.table if c.startswith("f_")]].to_numpy()
            failed = np.random.default_rng([rep, guided]).random(100) < operator_failure_probability(features)
            est = estimate_trials(plan, outcomes_from_flags(plan, failed), simulations=500, seed=rep)["policies"]["policy"]
            if guided:
                covered.append(est["low"] <= truth <= est["high"])
                width.append(est["high"] - est["low"])
                used.append(est["interval_used"])
            else:
                uniform_width.append(est["high"] - est["low"])
    # measured: coverage 0.975 (the uncalibrated interval on the same plans 0.99), width 0.029 (uniform
    # 0.070), calibrated on 0.975 of the plans
    assert 0.91 <= np.mean(covered) <= 0.985, np.mean(covered)
    assert np.mean(width) < 0.6 * np.mean(uniform_width), (np.mean(width), np.mean(uniform_width))
    assert np.mean([u == "calibrated" for u in used]) > 0.9


def test_plan_files_round_trip_and_an_edited_plan_is_refused(tmp_path):
    plan = draw_plan(DistanceModel(), WORKSPACE, num_trials=20, num_candidates=2_000, seed=3)
    write_plan(plan, tmp_path / "plan")
    loaded = load_plan(tmp_path / "plan")
    assert loaded.settings["replacement"] is True and loaded.table["trial_id"].tolist() == list(range(1, 21))
    assert np.allclose(loaded.table["w"], plan.table["w"], rtol=1e-12)
    with pytest.raises(FileExistsError, match="already holds a plan"):
        write_plan(plan, tmp_path / "plan")
    sheet = write_plan_sheet(loaded, tmp_path / "plan" / "sheet.png")
    assert sheet.stat().st_size > 10_000
    # the candidates the calibrated interval simulates from: written beside the plan, read back, checked
    assert np.array_equal(loaded.candidate_scores, plan.candidate_scores) and loaded.candidate_scores.shape == (2_000,)
    assert np.isclose(loaded.candidate_proposal.sum(), 1.0)
    pool = tmp_path / "plan" / "candidates.npz"
    pool_bytes = pool.read_bytes()
    np.savez(pool, C=plan.candidate_scores * 0.5, q=plan.candidate_proposal)
    with pytest.raises(ValueError, match="candidates.npz does not match"):
        load_plan(tmp_path / "plan")
    pool.unlink()
    with pytest.raises(FileNotFoundError, match="candidates.npz is missing"):
        load_plan(tmp_path / "plan")
    pool.write_bytes(pool_bytes)
    csv = tmp_path / "plan" / "plan.csv"
    csv.write_text(csv.read_text().replace("\n3,", "\n4,", 1))  # a hand edit
    with pytest.raises(ValueError, match="edited by hand"):
        load_plan(tmp_path / "plan")


def test_outcomes_are_validated_row_by_row(tmp_path):
    plan = draw_plan(DistanceModel(), WORKSPACE, num_trials=5, num_candidates=1_000, seed=4)
    cases = {
        "trial_id,outcome\n1,success\n9,failure\n": "row 3: trial 9 is not in the plan",
        "trial_id,outcome\n1,success\n1,failure\n": "row 3: trial 1 of policy 'policy' is already recorded in row 2",
        "trial_id,outcome\n1,success\n2,\n": "row 3: outcome '' of trial 2 must be one of",
        "trial_id,outcome\n1,maybe\n": "row 2: outcome 'maybe'",
        "trial,outcome\n1,success\n": "no 'trial_id' column",
        "trial_id,outcome\n1.5,success\n": "row 2: trial_id 1.5 is not a whole number",  # read as 1 before #51
    }
    for text, message in cases.items():
        path = tmp_path / "outcomes.csv"
        path.write_text(text)
        with pytest.raises(ValueError, match=message.replace("(", "\\(").replace(")", "\\)")):
            read_outcomes(path, plan)
    path.write_text("trial_id,outcome\n1,success\n2,failure\n")
    with pytest.raises(ValueError, match=r"no outcome for trial\(s\) \[3, 4, 5\]"):
        estimate_trials(plan, read_outcomes(path, plan))


def test_interactive_recording_saves_every_answer_and_resumes(tmp_path):
    plan = draw_plan(DistanceModel(), WORKSPACE, num_trials=4, num_candidates=1_000, seed=5)
    path = tmp_path / "outcomes.csv"
    answers = iter(["s", "x", "f", "q"])
    said = []
    record_interactive(plan, path, ask=lambda prompt: next(answers), say=said.append)
    assert read_outcomes(path, plan)["outcome"].tolist() == ["success", "failure"]
    assert any("'x'" in line for line in said)  # a bad answer is asked again
    answers = iter(["f", "s"])
    table = record_interactive(plan, path, ask=lambda prompt: next(answers), say=said.append)
    assert table["failed"].tolist() == [False, True, True, False] and "2 of 4" in said[-1]


def test_two_policies_on_one_plan_give_paired_counts_and_a_routing_sweep():
    plan = draw_plan(DistanceModel(), WORKSPACE, num_trials=100, num_candidates=5_000, seed=6)
    features = plan.table[[c for c in plan.table if c.startswith("f_")]].to_numpy()
    rng = np.random.default_rng(0)
    p = operator_failure_probability(features)
    base = rng.random(100) < p
    finetuned = base & (rng.random(100) < 0.5)  # the finetuned policy fixes about half of the failures
    import pandas as pd

    outcomes = pd.concat([outcomes_from_flags(plan, base, policy="base"),
                          outcomes_from_flags(plan, finetuned, policy="ft")], ignore_index=True)
    report = estimate_trials(plan, outcomes)
    assert report["paired"]["fail_to_success"] == int((base & ~finetuned).sum())
    assert report["paired"]["success_to_fail"] == 0
    assert report["policies"]["ft"]["rate"] <= report["policies"]["base"]["rate"]
    assert report["routing"]["failure_rate"] <= min(report["policies"]["base"]["rate"],
                                                    report["policies"]["ft"]["rate"]) + 1e-12
    for name, est in report["policies"].items():  # the default interval: calibrated under the plan's C
        plain = estimate_trials(plan, outcomes, interval="gamma_midp")["policies"][name]
        assert est["low"] <= est["rate"] <= est["high"] and (est["low"], est["high"]) != (plain["low"], plain["high"])
        assert est["interval_used"] == "calibrated" and plain["interval_used"] == "gamma_midp"
    few = dataclasses.replace(plan, settings={**plan.settings, "fit_failures": 6})  # C fitted on 6 failures
    assert all(est["interval_used"] == "gamma_midp" and est["high"] == pytest.approx(plain["high"])
               for est, plain in zip(estimate_trials(few, outcomes)["policies"].values(),
                                     estimate_trials(plan, outcomes, interval="gamma_midp")["policies"].values(),
                                     strict=True))
    stripped = dataclasses.replace(plan, candidate_scores=None, candidate_proposal=None)  # a plan from before
    with pytest.raises(ValueError, match="has none"):
        estimate_trials(stripped, outcomes)
    assert estimate_trials(stripped, outcomes, interval="gamma_midp")["policies"]["base"]["high"] == pytest.approx(
        estimate_trials(plan, outcomes, interval="gamma_midp")["policies"]["base"]["high"])
    with pytest.raises(ValueError, match="choose one of"):
        estimate_trials(plan, outcomes, interval="wald")


@pytest.mark.slow
def test_crit_trials_cycle_features_fit_plan_record_estimate(tmp_path, monkeypatch, capsys):
    # the whole operator cycle through the CLI: a synthetic recording -> features -> labels from the simulated
    # operator -> fit -> plan -> outcomes of two policies -> estimate (report.md, report.json, routing.png)
    import pandas as pd
    import yaml

    rng = np.random.default_rng(2)
    scenes = [random_scene(rng, occlusion_prob=0.0) for _ in range(40)]
    _, truths = write_synthetic_dataset(tmp_path / "rec", scenes, seed=2)
    assert crit_trials(["features", "--dataset", str(tmp_path / "rec"), "--out", str(tmp_path / "f.csv"),
                        "--no-overlays", "--no-progress"]) == 0
    failed = operator_failure_probability(truths) > 0.5
    failed[:3] = True  # both outcomes among the labels
    pd.DataFrame({"episode_index": range(40), "outcome": np.where(failed, "failure", "success")}).to_csv(
        tmp_path / "labels.csv", index=False)
    assert crit_trials(["fit", "--features", str(tmp_path / "f.csv"), "--labels", str(tmp_path / "labels.csv"),
                        "--out", str(tmp_path / "crit.pt"), "--no-progress"]) == 0
    (tmp_path / "ws.yaml").write_text(yaml.safe_dump({"plate_x": [40, 280], "plate_y": [40, 200],
                                                      "banana_x": [40, 280], "banana_y": [40, 200],
                                                      "banana_length": 60, "min_separation": 70}))
    plan_dir = tmp_path / "plan"
    assert crit_trials(["plan", "--model", str(tmp_path / "crit.pt"), "--workspace", str(tmp_path / "ws.yaml"),
                        "--out", str(plan_dir), "--trials", "30", "--candidates", "2000",
                        "--sheet-format", "png"]) == 0
    fit_failures = int(failed.sum())  # a few: the plan warns that guided trials may do worse than uniform ones
    assert f"was fitted on {fit_failures} failures (fewer than --min-fit-failures 50)" in capsys.readouterr().err
    plan = load_plan(plan_dir)
    assert (plan_dir / "sheet.png").exists() and len(plan.table) == 30 and plan.settings["guided"]
    features = plan.table[[c for c in plan.table if c.startswith("f_")]].to_numpy()
    base = np.random.default_rng(0).random(30) < operator_failure_probability(features)
    rows = [{"trial_id": t, "policy": p, "outcome": "failure" if f else "success"}
            for p, flags in (("base", base), ("ft", base & (np.arange(30) % 2 == 0)))
            for t, f in zip(range(1, 31), flags, strict=True)]
    pd.DataFrame(rows).to_csv(tmp_path / "outcomes.csv", index=False)
    assert crit_trials(["estimate", "--plan", str(plan_dir), "--outcomes", str(tmp_path / "outcomes.csv"),
                        "--out", str(tmp_path / "report")]) == 0
    report = (tmp_path / "report" / "report.md").read_text()
    assert "| base |" in report and "| ft |" in report and "McNemar" in report
    assert (tmp_path / "report" / "routing.png").exists()
    # the base policy's successful trials (recorded as episodes 0..29 here) -> a curated dataset, failures kept out
    pd.DataFrame({"trial_id": range(1, 31), "episode_index": range(30)}).to_csv(tmp_path / "eps.csv", index=False)
    assert crit_trials(["curate", "--dataset", str(tmp_path / "rec"), "--plan", str(plan_dir), "--outcomes",
                        str(tmp_path / "outcomes.csv"), "--episodes", str(tmp_path / "eps.csv"),
                        "--out", str(tmp_path / "cur"), "--repo-id", "local/rec_crit", "--policy", "base"]) == 0
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    assert LeRobotDataset("local/rec_crit", root=tmp_path / "cur").meta.total_episodes == int((~base).sum())
    # bad input: a workspace with low > high, outcomes for an unknown trial -> clear errors, nothing written
    (tmp_path / "bad.yaml").write_text("plate_x: [280, 40]\nplate_y: [40, 200]\nbanana_x: [40, 280]\n"
                                       "banana_y: [40, 200]\n")
    assert crit_trials(["plan", "--uniform", "--workspace", str(tmp_path / "bad.yaml"), "--out", str(tmp_path / "p2")]) == 2
    assert "plate_x must be a finite" in capsys.readouterr().err
    (tmp_path / "bad.csv").write_text("trial_id,policy,outcome\n31,base,success\n")
    assert crit_trials(["estimate", "--plan", str(plan_dir), "--outcomes", str(tmp_path / "bad.csv"),
                     "--out", str(tmp_path / "r2")]) == 2
    assert "row 2: trial 31 is not in the plan" in capsys.readouterr().err
    assert not (tmp_path / "p2").exists() and not (tmp_path / "r2").exists()


@pytest.mark.slow
def test_curated_trial_episodes_hold_successes_only(tmp_path):
    # one recorded episode per trial; the curated dataset (for lerobot-crit-train) keeps the successes, with the
    # plan's weights in its manifest, and hands the failures back for the criticality refit
    import json

    import pandas as pd

    from lerobot_ext.selection import MANIFEST_NAME
    from lerobot_ext.trials.curate import curate_trial_episodes

    plan = draw_plan(DistanceModel(), WORKSPACE, num_trials=6, num_candidates=1_000, seed=8)
    rng = np.random.default_rng(3)
    dataset, _ = write_synthetic_dataset(tmp_path / "rec", [random_scene(rng) for _ in range(6)], seed=3)
    failed = np.array([False, True, False, False, True, False])
    outcomes = outcomes_from_flags(plan, failed)
    episodes = pd.DataFrame({"trial_id": range(1, 7), "episode_index": [5, 4, 3, 2, 1, 0]})
    curated, failures = curate_trial_episodes(dataset, plan, outcomes, episodes, tmp_path / "cur",
                                              repo_id="local/banana_crit")
    assert failures == [1, 4] and curated.meta.total_episodes == 4
    manifest = json.loads((tmp_path / "cur" / "meta" / MANIFEST_NAME).read_text())
    kept = sorted(e["episode_index"] for e in manifest["episodes"])
    assert kept == [0, 2, 3, 5] and not set(kept) & set(failures)
    weight = {e["episode_index"]: e["weight"] for e in manifest["episodes"]}
    assert weight[5] == pytest.approx(float(plan.table.loc[0, "w"]))
    with pytest.raises(ValueError, match="no trial of 'policy' succeeded"):
        curate_trial_episodes(dataset, plan, outcomes_from_flags(plan, np.ones(6, bool)), episodes,
                              tmp_path / "cur2", repo_id="local/banana_crit2")
    with pytest.raises(ValueError, match="more than one trial"):
        curate_trial_episodes(dataset, plan, outcomes, episodes.assign(episode_index=[0, 0, 1, 2, 3, 4]),
                              tmp_path / "cur3", repo_id="local/banana_crit3")
    assert not (tmp_path / "cur2").exists() and not (tmp_path / "cur3").exists()


@pytest.mark.parametrize("stem_rgb", [(22.0, 16.0, 8.0), (80.0, 55.0, 20.0)], ids=["black_stem", "brown_stem"])
def test_the_stem_is_found_by_relative_darkness_under_half_to_one_and_a_half_times_the_light(stem_rgb):
    """Issue #51: a brown stem (V 80) inside the banana's HSV box, on a V 230 banana, at 0.5x-1.5x brightness:
    found, at the right end, on every frame; the found/not-found contract kept (a stemless banana is not found)."""
    import cv2

    from lerobot_ext.trials.features import FeatureConfig, extract_features
    from lerobot_ext.trials.synthetic import SceneSpec, render_scene

    hsv = cv2.cvtColor(np.uint8([[stem_rgb]]), cv2.COLOR_RGB2HSV)[0, 0]
    if stem_rgb[0] == 80.0:
        assert FeatureConfig().banana.mask(hsv[None, None])[0, 0] == 255  # the brown stem is inside the banana box
    rng = np.random.default_rng(3)
    found = 0
    for brightness in (0.5, 0.75, 1.0, 1.25, 1.5):
        for _ in range(4):
            spec = SceneSpec(plate=(70.0, 80.0), banana=(210.0, 150.0), banana_yaw=float(rng.uniform(-np.pi, np.pi)),
                             brightness=brightness, noise=2.0, stem_rgb=stem_rgb)
            frame, truth = render_scene(spec, rng=rng)
            features = extract_features(frame)
            # (the plate's paper box stops at V 205: at 1.5x the plate may leave it; the stem is what is tested)
            assert features.banana_found and features.stem_found, (brightness, features.error)
            stem, opposite = features.values[4:6], features.values[6:8]
            # the stem end is the one nearer the true stem end (a stem inside the banana box lengthens that end)
            assert np.hypot(*(stem - truth[4:6])) < np.hypot(*(stem - truth[6:8])), brightness
            assert np.hypot(*(opposite - truth[6:8])) < 3.0
            found += 1
    assert found == 20
    frame, _ = render_scene(SceneSpec(plate=(70.0, 80.0), banana=(210.0, 150.0), banana_yaw=0.4,
                                      stem_rgb=(230.0, 200.0, 40.0)))  # a stem of the banana's own colour: none dark
    missing = extract_features(frame)
    assert not missing.stem_found and "no dark stem patch" in missing.error and np.isnan(missing.values[4:]).all()


def test_crit_trials_user_errors_exit_2_with_the_message_and_write_nothing(tmp_path, capsys):
    """Issue #51: an empty / missing images folder, --trials 0, --epsilon 2 / 0 / nan, a workspace of unknown
    fields: status 2, the message, no traceback, nothing written."""
    (tmp_path / "empty").mkdir()
    (tmp_path / "ws.yaml").write_text("no_such_field: 1\n")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "a.png").write_text("not an image")
    (tmp_path / "broken.yaml").write_text("plate_x: [40, 280\n")
    (tmp_path / "feat.csv").write_text("file,found\na.png,true\n")
    (tmp_path / "empty.csv").write_text("")
    (tmp_path / "binary.csv").write_bytes(bytes(range(128, 256)))
    cases = [
        (["features", "--images", str(tmp_path / "bad"), "--out", str(tmp_path / "g.csv")],
         "none of the 1 image files"),
        (["plan", "--uniform", "--workspace", str(tmp_path / "broken.yaml"), "--out", str(tmp_path / "p")],
         "broken.yaml: while parsing a flow sequence"),
        (["fit", "--features", str(tmp_path / "feat.csv"), "--labels", str(tmp_path / "empty.csv"), "--out",
          str(tmp_path / "m.pt")], "empty.csv is not a labels CSV (EmptyDataError"),
        (["fit", "--features", str(tmp_path / "feat.csv"), "--labels", str(tmp_path / "binary.csv"), "--out",
          str(tmp_path / "m.pt")], "binary.csv is not a labels CSV (UnicodeDecodeError"),
    ] + [
        (["features", "--images", str(tmp_path / "empty"), "--out", str(tmp_path / "f.csv")], "holds no .png"),
        (["features", "--images", str(tmp_path / "missing"), "--out", str(tmp_path / "f.csv")], "is not a folder"),
        (["plan", "--uniform", "--workspace", str(tmp_path / "ws.yaml"), "--out", str(tmp_path / "p"), "--trials",
          "0"], "--trials (0)"),
        (["plan", "--uniform", "--workspace", str(tmp_path / "ws.yaml"), "--out", str(tmp_path / "p")], "no_such_field"),
    ] + [(["plan", "--uniform", "--workspace", str(tmp_path / "ws.yaml"), "--out", str(tmp_path / "p"), "--epsilon",
           eps], "must lie in (0, 1]") for eps in ("2", "0", "nan")]
    for argv, says in cases:
        try:
            status = crit_trials(argv)
        except SystemExit as stop:  # argparse's own usage errors
            status = stop.code
        err = capsys.readouterr().err
        assert status == 2 and says in err and "Traceback" not in err, (argv, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad", "binary.csv", "broken.yaml", "empty", "empty.csv",
                                                          "feat.csv", "ws.yaml"]


def test_labels_naming_a_frame_twice_are_refused_and_a_damaged_plan_json_names_its_path(tmp_path, capsys):
    """Issue #51: fit refuses a frame labelled both success and failure (or twice); a plan.json that is no
    JSON object is an error naming the file (exit 2, nothing written)."""
    import pandas as pd

    from lerobot_ext.trials.criticality import fit_trial_criticality
    from lerobot_ext.trials.features import FEATURE_NAMES

    features = pd.DataFrame({"frame": [f"f{i}" for i in range(8)], "found": True,
                             **{name: np.linspace(0, 1, 8) for name in FEATURE_NAMES}})
    both = pd.DataFrame({"frame": ["f0", "f0", *[f"f{i}" for i in range(1, 8)]],
                         "outcome": ["success", "failure", *["success", "failure"] * 3, "success"]})
    with pytest.raises(ValueError, match=r"labels that name a frame more than once: \['f0'\] labelled both"):
        fit_trial_criticality(features, both, key="frame")
    with pytest.raises(ValueError, match=r"\['f0'\] repeated"):
        fit_trial_criticality(features, pd.concat([both.iloc[1:], both.iloc[1:2]]), key="frame")
    plan = draw_plan(DistanceModel(), WORKSPACE, num_trials=5, num_candidates=1_000, seed=4)
    write_plan(plan, tmp_path / "plan")
    for damaged in ("{not json", "[1, 2]"):
        (tmp_path / "plan" / "plan.json").write_text(damaged)
        before = sorted(p.name for p in tmp_path.rglob("*"))
        status = crit_trials(["estimate", "--plan", str(tmp_path / "plan"), "--outcomes", str(tmp_path / "o.csv"),
                              "--out", str(tmp_path / "report")])
        err = capsys.readouterr().err
        assert status == 2 and f"{tmp_path / 'plan' / 'plan.json'} is not a plan's settings" in err, err
        assert "Traceback" not in err and sorted(p.name for p in tmp_path.rglob("*")) == before
