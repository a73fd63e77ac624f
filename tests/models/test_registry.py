"""Every registered model honours the registry contract ``(B, 1, H, W) -> (B, 1, 4H, W)``.

One test, parametrised over ``list_models()``, so each new family is covered as soon as it registers.

* Small models (``*_tiny`` and the parameter-free baselines): batch 1 and 3 at 16x512 in eval mode (shape, finite,
  two passes bit-identical), then for learned ones a train-mode forward/backward of an L1 loss at batch 3 in
  which every parameter must get a finite, non-None gradient.
* Full-size models: one eval forward at batch 1, 16x128, shape and finiteness only. Their gradient flow is
  the same code as their ``*_tiny`` variant (same class, smaller widths), so a full backward would add
  minutes of CI time and no coverage.
"""
import pytest
import torch

from flashsr.models import create_model, list_models

ROWS, WIDTH = 16, 512
FULL_WIDTH = 128  # full-size models: the smallest width every family accepts, to keep CI fast


def _is_small(name: str, model: torch.nn.Module) -> bool:
    return name.endswith("_tiny") or not any(True for _ in model.parameters())


@pytest.mark.parametrize("name", list_models())
def test_registered_model_contract(name):
    torch.manual_seed(0)
    model = create_model(name).eval()
    x = torch.rand(3, 1, ROWS, WIDTH)
    with torch.no_grad():
        if not _is_small(name, model):
            y = model(x[:1, :, :, :FULL_WIDTH])
            assert y.shape == (1, 1, 4 * ROWS, FULL_WIDTH)
            assert torch.isfinite(y).all()
            return
        for b in (1, 3):
            y = model(x[:b])
            assert y.shape == (b, 1, 4 * ROWS, WIDTH)
            assert torch.isfinite(y).all()
            assert torch.equal(model(x[:b]), y), "eval mode must be deterministic"

    params = list(model.parameters())
    if not params:
        return
    model.train()
    loss = (model(x) - torch.rand(3, 1, 4 * ROWS, WIDTH)).abs().mean()
    assert torch.isfinite(loss)
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing, f"parameters without gradient: {missing}"
    bad = [n for n, p in model.named_parameters() if not torch.isfinite(p.grad).all()]
    assert not bad, f"non-finite gradients: {bad}"
