"""The diffusion head's compiled U-Net (models.unet_compiled): the same function as the torch
modules, the sampler's outputs with it, its weights re-read when they change, and the policy's
attention without torch's fused path."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from models import unet_compiled
from models.diffusion import ConditionalUnet1D, DiffusionHead, timestep_embedding
from models.policy import CoAPolicy, standard_attention
from models.config import PolicyConfig
from tests.test_models import SMALL, _batch, HEAD_STATE_DIM


def _randomized(net: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Every parameter drawn at random, the weights at 1.5 / sqrt(fan-in), the vectors (biases, the
    norms' scales and shifts) at 0.5: the norms' scales away from 1 and their shifts from 0."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * (1.5 / p[0].numel() ** 0.5 if p.dim() > 1 else 0.5))
    return net.eval()


@pytest.mark.parametrize("channels, batch, horizon", [((64, 128), 16, 8), ((16, 32, 64), 3, 16), ((32,), 1, 4)])
def test_the_compiled_unet_computes_the_torch_modules_function(channels, batch, horizon):
    net = _randomized(ConditionalUnet1D(8, 24, channels), 0)
    g = torch.Generator().manual_seed(1)
    x, cond = torch.randn(batch, horizon, 8, generator=g) * 2, torch.randn(batch, 24, generator=g)
    ts = torch.tensor([99, 50, 0])
    by_cond, by_step = unet_compiled.film_terms(net, cond, net.t_mlp(timestep_embedding(ts, net.t_dim)))
    packed = unet_compiled.pack(net)
    with torch.no_grad():
        for i, t in enumerate(ts):
            want = net(x, t.repeat(batch), cond)
            got = unet_compiled.forward(packed, x.numpy(), by_cond, by_step, i)
            assert got.shape == want.shape
            np.testing.assert_allclose(got, want.numpy(), rtol=1e-4, atol=2e-4 * float(want.abs().max()))


def test_a_nan_in_the_weights_or_the_condition_comes_out_as_nan_not_as_a_number():
    """As from torch: the checkpoint check counts non-finite predictions, so none may turn finite."""
    head = DiffusionHead(8, 8, 24, steps=100, inference_steps=10, channels=(32, 64))
    _randomized(head.net, 4)
    cond = torch.randn(3, 24)
    bad = cond.clone()
    bad[1, 5] = float("nan")
    out = head.sample(bad, torch.Generator().manual_seed(0))
    assert torch.isnan(out[1]).all() and torch.isfinite(out[[0, 2]]).all()
    with torch.no_grad():
        head.net.mid.conv1[0].weight[0, 0, 0] = float("nan")
    assert torch.isnan(head.sample(cond, torch.Generator().manual_seed(0))).all()
    x = np.full(7, np.nan, np.float32)
    unet_compiled._mish(x)
    assert np.isnan(x).all()


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-200.0, 200.0, width=32), min_size=1, max_size=300))
def test_the_compiled_mish_is_torchs_to_float32_rounding(xs):
    x = np.array(xs, np.float32)
    got = x.copy()
    unet_compiled._mish(got)
    want = torch.nn.functional.mish(torch.from_numpy(x)).numpy()
    assert np.all(np.abs(got - want) <= 2e-6 * np.maximum(1.0, np.abs(want)))


def test_sampling_with_the_compiled_unet_matches_the_modules_and_follows_weight_changes():
    """The same samples to rounding: DDIM's first step divides the noise estimate by sqrt(alpha_bar)
    (about 60 at t = 99), so 1e-6 apart in one call is up to a few 1e-3 apart after ten."""
    torch.manual_seed(0)
    head = DiffusionHead(8, 8, 24, steps=100, inference_steps=10, channels=(32, 64))
    _randomized(head.net, 2)
    cond = torch.randn(1, 24).repeat_interleave(16, 0)

    def both():
        return [head.sample(cond, torch.Generator().manual_seed(5), compiled=c) for c in (True, False)]

    fast, ref = both()
    assert fast.shape == (16, 8, 8) and float((fast - ref).abs().max()) < 1e-2
    # an optimizer step changes the weights in place: the compiled path reads them again
    opt = torch.optim.SGD(head.parameters(), lr=0.05)
    head.train()
    head.loss(torch.rand(4, 8, 8) * 2 - 1, torch.randn(4, 24)).backward()
    opt.step()
    head.eval()
    fast2, ref2 = both()
    assert float((ref2 - ref).abs().max()) > 0.1 and float((fast2 - ref2).abs().max()) < 1e-2
    head.load_state_dict(_randomized(DiffusionHead(8, 8, 24, 100, 10, (32, 64)), 3).state_dict())
    fast3, ref3 = both()
    assert float((fast3 - ref3).abs().max()) < 1e-2 and float((ref3 - ref2).abs().max()) > 0.1


def test_the_policy_predicts_the_same_without_torchs_fused_attention_and_restores_it():
    torch.manual_seed(0)
    cfg = PolicyConfig(**SMALL, head_condition="chain")
    policy = CoAPolicy(cfg).eval()
    batch = {k: v[:1] for k, v in _batch(cfg, b=2).items()}
    batch["words_pad"][0, -3:] = True  # padded words: the masked softmax
    state = torch.randn(1, HEAD_STATE_DIM)
    overlay = torch.rand(1, 3, 48, 48)
    kw = dict(draw=lambda c: overlay, head_state=lambda c: state)
    assert torch.backends.mha.get_fastpath_enabled()
    a1, c1 = policy.predict(batch, generator=torch.Generator().manual_seed(1), **kw)
    assert torch.backends.mha.get_fastpath_enabled()  # restored after the call
    with torch.no_grad():
        fused = policy.encode(batch["rgb"], batch["proprio"], batch["words"], batch["words_pad"])
        with standard_attention():
            assert not torch.backends.mha.get_fastpath_enabled()
            plain = policy.encode(batch["rgb"], batch["proprio"], batch["words"], batch["words_pad"])
    assert torch.allclose(fused.vector, plain.vector, atol=1e-5)
    a2, c2 = policy.predict(batch, generator=torch.Generator().manual_seed(1), **kw)
    assert torch.equal(a1, a2) and torch.equal(c1.box, c2.box)
    policy.compiled_inference = False  # the torch reference: its U-Net modules, its fused attention
    a3, c3 = policy.predict(batch, generator=torch.Generator().manual_seed(1), samples=4, **kw)
    policy.compiled_inference = True
    a4, c4 = policy.predict(batch, generator=torch.Generator().manual_seed(1), samples=4, **kw)
    assert a3.shape == (4, cfg.horizon, cfg.action_dim) and float((a3 - a4).abs().max()) < 1e-3
    assert torch.allclose(c3.box, c4.box, atol=1e-5) and torch.equal(c3.select, c4.select)
    with pytest.raises(RuntimeError, match="inside"):
        with standard_attention():
            raise RuntimeError("inside")
    assert torch.backends.mha.get_fastpath_enabled()
