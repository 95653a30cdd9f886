import os

os.environ.setdefault("MPLBACKEND", "Agg")

import pytest
import torch


@pytest.fixture
def generator():
    return torch.Generator().manual_seed(1234)
