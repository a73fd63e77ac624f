"""MC dropout: samples really differ, seeding, state restore, BatchNorm/DropPath stay off, chunking, filter rule."""
import pytest
import torch
from torch import nn

from flashsr.models import create_model
from flashsr.models.mc_dropout import mc_filter, mc_predict


class _Skip(nn.Module):
    """Stand-in for DropPath: must NOT be switched on by mc_predict."""

    def forward(self, x):
        return x * 0 if self.training else x


def _toy(p: float = 0.5) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(1, 4, 3, padding=1), nn.BatchNorm2d(4), nn.Dropout(p), _Skip(), nn.Conv2d(4, 1, 1))


def _x(b=2):
    return torch.rand(b, 1, 8, 16, generator=torch.Generator().manual_seed(0))


def test_samples_differ_and_seed_reproduces():
    model = create_model("lidarsr_tiny")
    x = _x()
    mean, std = mc_predict(model, x, samples=5, batch=2, seed=3)
    assert mean.shape == std.shape == (2, 1, 32, 16)
    assert (std > 0).any() and torch.isfinite(std).all()
    mean2, std2 = mc_predict(model, x, samples=5, batch=2, seed=3)
    assert torch.equal(mean, mean2) and torch.equal(std, std2)
    mean3, _ = mc_predict(model, x, samples=5, batch=2, seed=4)
    assert not torch.equal(mean, mean3)


def test_seed_does_not_disturb_global_rng():
    model, x = _toy(), _x()
    torch.manual_seed(0)
    expected = torch.rand(3)
    torch.manual_seed(0)
    mc_predict(model, x, samples=3, seed=1)
    assert torch.equal(torch.rand(3), expected)


@pytest.mark.parametrize("samples,batch", [(7, 3), (5, 8), (1, 1)])
def test_chunking_matches_direct_statistics(samples, batch):
    """Statistics over chunks (remainder included) equal torch.mean/std over the same passes."""
    model, x = _toy(), _x()
    mean, std = mc_predict(model, x, samples=samples, batch=batch, seed=11)
    torch.manual_seed(11)
    model.eval()
    model[2].train()
    with torch.no_grad():
        chunks = []
        for start in range(0, samples, batch):
            k = min(batch, samples - start)
            chunks.append(model(x.repeat(k, 1, 1, 1)).unflatten(0, (k, 2)))
    ys = torch.cat(chunks)
    torch.testing.assert_close(mean, ys.mean(0), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(std, ys.std(0, correction=0), rtol=1e-4, atol=1e-6)


def test_only_dropout_switched_on_and_state_restored():
    model = _toy().train()
    model[1].eval()  # a mixed state must come back unchanged
    before = [m.training for m in model.modules()]
    bn_stats = model[1].running_mean.clone()
    seen = {}
    model[4].register_forward_pre_hook(lambda m, a: seen.update({n: s.training for n, s in model.named_children()}))
    mc_predict(model, _x(), samples=2)
    assert seen == {"0": False, "1": False, "2": True, "3": False, "4": False}
    assert [m.training for m in model.modules()] == before
    assert torch.equal(model[1].running_mean, bn_stats)


def test_state_restored_on_error():
    model = _toy().train()
    with pytest.raises(RuntimeError):
        mc_predict(model, torch.rand(1, 3, 8, 8))  # wrong channel count
    assert all(m.training for m in model.modules())


def test_no_dropout_is_an_error():
    with pytest.raises(ValueError, match="no dropout"):
        mc_predict(_toy(p=0.0), _x())
    with pytest.raises(ValueError, match="no dropout"):
        mc_predict(create_model("bilinear"), _x())


def test_transform_and_filter():
    model, x = _toy(), _x()
    mean, std = mc_predict(model, x, samples=4, seed=0, transform=lambda y: 80 * torch.expm1(y))
    ref, _ = mc_predict(model, x, samples=4, seed=0)
    assert not torch.allclose(mean, ref)
    m = torch.tensor([10.0, 10.0, 0.0, 5.0])
    s = torch.tensor([0.2, 0.4, 0.0, 0.1])
    assert mc_filter(m, s).tolist() == [10.0, 0.0, 0.0, 5.0]


class _Whole(nn.Module):
    """The same model without ``forward_features``: mc_predict must run it whole for every pass."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, x):
        return self.model(x)


def _count_calls(module: nn.Module) -> list:
    calls = []
    module.register_forward_hook(lambda m, args, out: calls.append(args[0].shape[0]))
    return calls


@pytest.mark.parametrize("name,front,shape", [
    ("tulip_tiny", "patch_embed", (2, 1, 16, 256)),
    ("flash_tiny", "patch_embed", (2, 1, 16, 256)),
    ("lidarsr_tiny", "head", (2, 1, 16, 64)),
    ("swinir_range_tiny", "conv_first", (2, 1, 12, 60)),  # padded input: the crop size travels with the features
])
def test_split_forward_runs_the_front_once_and_equals_whole_passes(name, front, shape):
    torch.manual_seed(0)
    model = create_model(name, dropout=0.3)
    x = torch.rand(shape)
    calls = _count_calls(getattr(model, front))
    mean, std = mc_predict(model, x, samples=5, batch=2, seed=7)
    assert calls == [2]  # the deterministic front ran once, on the 2 frames, not once per chunk of passes
    calls.clear()
    ref_mean, ref_std = mc_predict(_Whole(model), x, samples=5, batch=2, seed=7)
    assert calls == [4, 4, 2]
    assert (std > 0).any()
    torch.testing.assert_close(mean, ref_mean, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(std, ref_std, rtol=1e-4, atol=1e-5)


def test_dropout_in_the_front_falls_back_to_whole_passes():
    """The official ``drop_rate`` puts dropout in the encoder too: then every pass must run the encoder."""
    model = create_model("tulip_tiny", drop_rate=0.2)
    x = torch.rand(1, 1, 16, 256)
    calls = _count_calls(model.patch_embed)
    mean, std = mc_predict(model, x, samples=3, batch=2, seed=0)
    assert calls == [1, 2, 1]  # the rejected check, then one per chunk
    ref_mean, ref_std = mc_predict(_Whole(model), x, samples=3, batch=2, seed=0)
    assert (std > 0).any() and not torch.equal(mean, ref_mean)  # the check drew masks: another stream, same law
