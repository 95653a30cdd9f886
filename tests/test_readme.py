"""Every ```python block of README.md runs, in order, in one namespace (as a reader would paste them).

What a block needs from the reader's own session is provided: the LeRobot block gets a small
local ``dataset`` and an untrained ``model``, and the hub upload is recorded instead of sent
(no network here). Nothing else is changed: a block that raises fails this test.
"""

import re
from pathlib import Path

import pytest
import torch

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"^```python\n(.*?)^```", README.read_text(), flags=re.S | re.M)


def test_the_readme_has_python_blocks():
    assert len(BLOCKS) >= 4


@pytest.mark.slow
def test_every_readme_python_block_runs(tmp_path, monkeypatch):
    pytest.importorskip("lerobot")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from test_lerobot_ext import build_dataset

    import torchrl_crit as tc

    monkeypatch.chdir(tmp_path)  # blocks write relative paths (out/curated)
    monkeypatch.setenv("HF_TOKEN", "hf_readme_test_token")
    pushed = []
    monkeypatch.setattr(LeRobotDataset, "push_to_hub", lambda self, **kwargs: pushed.append((self.repo_id, kwargs)))
    namespace = {
        "__name__": "__readme__",
        "dataset": build_dataset(tmp_path / "toy", episodes=12, image=False),  # the reader's LeRobotDataset
        "model": tc.make_criticality_model("libero").eval(),  # the reader's criticality model
        "torch": torch,
    }
    for number, block in enumerate(BLOCKS, 1):
        try:
            exec(compile(block, f"README.md python block {number}", "exec"), namespace)  # noqa: S102
        except Exception as err:  # noqa: BLE001 - report which block broke
            pytest.fail(f"README python block {number} raised {type(err).__name__}: {err}\n{block}")
    assert pushed and pushed[0][0] == "me/libero_crit"  # the LeRobot block's upload was attempted
    assert (tmp_path / "out" / "curated" / "meta" / "crit_manifest.json").exists()
    assert 0.0 <= namespace["result"].estimate.rate <= 1.0  # the evaluator block ran to its estimate
