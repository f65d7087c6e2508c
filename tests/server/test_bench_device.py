"""`--device auto|cpu|cuda`: resolved once, to a device torch can use; CPU stays the default."""

from __future__ import annotations

import pytest
import torch

from server.models import build_untrained, resolve_device
from server.settings import Settings


def test_auto_is_cuda_only_when_a_gpu_is_visible() -> None:
    want = "cuda" if torch.cuda.is_available() else "cpu"
    assert str(resolve_device("auto")) == want
    assert Settings(device="auto").device == want
    assert Settings().device == "cpu"


def test_cuda_without_a_gpu_fails_at_once(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # what a CPU-only machine says
    with pytest.raises(ValueError, match="no CUDA GPU"):
        resolve_device("cuda")
    assert str(resolve_device("auto")) == "cpu"


def test_a_cuda_index_the_machine_lacks_fails_at_once(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # a one-GPU machine
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert str(resolve_device("cuda:0")) == "cuda:0"
    with pytest.raises(ValueError, match="torch sees 1 CUDA GPU"):
        resolve_device("cuda:1")


def test_untrained_build_at_another_resolution_on_a_device() -> None:
    model = build_untrained("pssnet", "cpu", resolution=32, device="cpu")
    assert model.resolution == 32 and model.device.type == "cpu"
    assert model.decode(torch.zeros(1, model.latent_size)).shape == (1, 32, 32, 32)
