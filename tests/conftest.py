"""Test-wide settings: quiet pymmcore-plus logging, fixed torch threads."""

from __future__ import annotations

import os

os.environ.setdefault("PYMM_LOG_FILE", "0")
os.environ.setdefault("QT_API", "pyqt6")

import pytest


@pytest.fixture(autouse=True, scope="session")
def _torch_threads():
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a dependency
        yield
        return
    torch.set_num_threads(2)
    yield

