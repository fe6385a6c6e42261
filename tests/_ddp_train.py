"""Worker of the two-process DDP test (run by ``torchrun`` from tests/test_training.py).

Trains a tiny network on synthetic data under DistributedDataParallel and writes this rank's
final weights to ``OUT/rank<r>.safetensors``.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import torch
from safetensors.torch import save_file

from napari_reflao.training import ArraySource, TrainConfig, TrainingDone, train


def main(out: str) -> None:
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    n, j = 48, 4
    coefficients = np.zeros((n, 2, j), np.float32)
    coefficients[:, 1, 1:] = rng.uniform(-1, 1, (n, j - 1))
    images = rng.integers(0, 255, (n, 3, 32, 32), dtype=np.uint8)
    images[:, 1, :4, :4] = (127 * (1 + coefficients[:, 1, 3]))[:, None, None].astype(np.uint8)
    data = ArraySource(images, coefficients, "detection", val_fraction=0.25, seed=0)
    config = TrainConfig(
        preset="network3", arch_options={"padding": "same", "dense": 32}, epochs=2,
        batch_size=6, lr=1e-3, patience=None, device="cpu",
    )
    done = None
    for event in train(config, data, os.path.join(out, "run")):
        if isinstance(event, TrainingDone):
            done = event
    assert done is not None and done.model is not None
    rank = int(os.environ["RANK"])
    state = {k: v.contiguous() for k, v in done.model.state_dict().items()}
    save_file(state, os.path.join(out, f"rank{rank}.safetensors"))


if __name__ == "__main__":
    main(sys.argv[1])
