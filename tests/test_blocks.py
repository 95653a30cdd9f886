"""run_blocks: finished blocks are saved, workers stopped and the status 143 / 130 on SIGTERM / Ctrl-C (#51)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from torchrl_crit.core.blocks import run_blocks

_SCRIPT = """
import json, os, sys, time
from pathlib import Path
from torchrl_crit.core.blocks import run_blocks
from torchrl_crit.core.io import atomic_write_json

def block(index, folder):
    Path(folder, f"pid_{index}").write_text(str(os.getpid()))
    time.sleep(0.2 if index < 2 else 600)  # two quick blocks, then blocks that outlast the test
    return {"block": index}

if __name__ == "__main__":
    out, done = Path(sys.argv[1]), []
    def keep(result):
        done.append(result)
        atomic_write_json(out / "blocks.json", {"blocks": done})
    run_blocks(block, [(i, str(out)) for i in range(6)], workers=2, on_result=keep, resume_hint="rerun it")
"""


def _square(x):
    return x * x


def test_run_blocks_hands_every_result_over():
    results = []
    run_blocks(_square, [(i,) for i in range(5)], workers=2, on_result=results.append)
    assert sorted(results) == [0, 1, 4, 9, 16]
    with pytest.raises(ValueError, match="workers must be >= 1"):
        run_blocks(_square, [(1,)], workers=0, on_result=results.append)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return not Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] == "Z"


@pytest.mark.parametrize("signum, status, says", [(signal.SIGTERM, 143, "terminated"), (signal.SIGINT, 130,
                                                                                          "interrupted")])
def test_a_stop_keeps_the_finished_blocks_stops_the_workers_and_says_how_to_resume(tmp_path, signum, status, says):
    (tmp_path / "script.py").write_text(_SCRIPT)
    child = subprocess.Popen([sys.executable, str(tmp_path / "script.py"), str(tmp_path)], stderr=subprocess.PIPE,
                             text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # the two quick blocks saved, two slow ones running
            saved = tmp_path / "blocks.json"
            if saved.exists() and len(json.loads(saved.read_text())["blocks"]) == 2 and len(
                    list(tmp_path.glob("pid_*"))) >= 4:
                break
            time.sleep(0.2)
        else:
            pytest.fail("the quick blocks did not finish")
        child.send_signal(signum)
        _, err = child.communicate(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == status, err
    assert f"{says}: 2 of 6 blocks done and saved; rerun it" in err and "Traceback" not in err, err
    assert sorted(b["block"] for b in json.loads((tmp_path / "blocks.json").read_text())["blocks"]) == [0, 1]
    assert not list(tmp_path.glob("*.tmp*")) and not list(tmp_path.glob(".*"))  # no half-written file
    workers = {int(p.read_text()) for p in tmp_path.glob("pid_*")}
    time.sleep(0.5)
    assert not any(_alive(pid) for pid in workers), "a worker outlived the stop"
