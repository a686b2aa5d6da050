"""The CoA policy: shapes, a training step, checkpoints, ablation switches, selection."""

import json

import numpy as np
import pytest
import torch

from models import losses
from hypothesis import given
from hypothesis import strategies as st

from models.checkpoint import CheckpointError, load_checkpoint, restore_optimizer, save_checkpoint
from models.config import HEAD_STATE_DIMS, PolicyConfig
from models.diffusion import DiffusionHead, cosine_alphas_cumprod
from models.policy import ChainTensors, CoAPolicy, Context
from models.tokenizer import Tokenizer, build_vocab

HEAD_STATE_DIM = HEAD_STATE_DIMS[1]  # the default feature set

VOCAB = build_vocab(["put the trash in the bin", "clean the table"])
SMALL = dict(vocab=VOCAB, d_model=32, n_heads=2, n_layers=1, overlay_layers=1, fusion_layers=2, image_size=32,
             patch_size=8, unet_channels=(32, 64), diffusion_steps=20, inference_steps=4, locator_size=32,
             locator_channels=(8, 16))


def _batch(cfg: PolicyConfig, b: int = 4, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    tok = Tokenizer(cfg.vocab, cfg.max_text_len)
    words, pad = tok.encode(["put the trash in the bin", "clean the table"] * (b // 2))
    select = torch.tensor([[1, 1, 1, 1], [0, 0, 1, 1]] * (b // 2), dtype=torch.bool)
    return {
        "rgb": torch.rand(b, cfg.n_obs, cfg.n_cameras, 3, 48, 48, generator=g),
        "proprio": torch.randn(b, cfg.n_obs, cfg.proprio_dim, generator=g),
        "words": words, "words_pad": pad,
        "actions": torch.rand(b, cfg.horizon, cfg.action_dim, generator=g) * 2 - 1,
        "select_mask": select,
        "box": torch.rand(b, 4, generator=g), "grasp": torch.rand(b, cfg.n_grasp, 2, generator=g),
        "spatial": torch.rand(b, cfg.n_spatial, 2, generator=g), "spatial_valid": torch.ones(b, cfg.n_spatial, dtype=torch.bool),
        "movement": torch.rand(b, cfg.n_movement, 2, generator=g),
        "overlay": torch.rand(b, 3, 48, 48, generator=g),
    }


@pytest.mark.parametrize("variant", ["coa", "dp", "text", "visual"])
def test_shapes_through_every_variant(variant):
    cfg = PolicyConfig(variant=variant, **SMALL)
    policy = CoAPolicy(cfg).eval()
    batch = _batch(cfg)
    ctx = policy.encode(batch["rgb"], batch["proprio"], batch["words"], batch["words_pad"])
    assert ctx.vector.shape == (4, 2 * cfg.d_model)
    assert ctx.label_frame.shape == (4, 3, 48, 48) and ctx.label_tokens.shape == (4, (32 // 8) ** 2, cfg.d_model)
    draw = lambda chain: torch.rand(4, 3, 48, 48)  # noqa: E731
    actions, chain = policy.predict(batch, draw=draw, generator=torch.Generator().manual_seed(0))
    assert actions.shape == (4, cfg.horizon, cfg.action_dim)
    assert float(actions.abs().max()) <= 1.0 + 1e-6
    if variant == "dp":
        assert chain is None
    else:
        assert chain.select.shape == (4, 4) and chain.box.shape == (4, 4)
        assert chain.movement.shape == (4, cfg.n_movement, 2)
        assert torch.all((chain.box[:, 0] <= chain.box[:, 2]) & (chain.box[:, 1] <= chain.box[:, 3]))
        assert float(chain.grasp.min()) >= 0 and float(chain.grasp.max()) <= 1


def test_one_training_step_lowers_the_loss_on_a_fixed_batch():
    torch.manual_seed(0)
    cfg = PolicyConfig(**SMALL)
    policy = CoAPolicy(cfg)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    batch = _batch(cfg)

    def loss():
        return losses.policy_loss(policy, batch, torch.Generator().manual_seed(7))["total"]

    before = float(loss().detach())
    for _ in range(5):
        opt.zero_grad()
        loss().backward()
        opt.step()
    assert float(loss().detach()) < before


def test_checkpoint_round_trip_gives_identical_outputs(tmp_path):
    torch.manual_seed(1)
    cfg = PolicyConfig(**SMALL)
    policy = CoAPolicy(cfg).eval()
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    losses.policy_loss(policy, _batch(cfg))["total"].backward()
    opt.step()
    save_checkpoint(tmp_path / "ck", policy, optimizer=opt, extra={"step": 1})
    loaded, state, optim = load_checkpoint(tmp_path / "ck")
    assert state["step"] == 1 and loaded.cfg == cfg
    batch = _batch(cfg)
    draw = lambda chain: torch.full((4, 3, 48, 48), 0.5)  # noqa: E731
    a1, c1 = policy.predict(batch, draw=draw, generator=torch.Generator().manual_seed(3))
    a2, c2 = loaded.predict(batch, draw=draw, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a1, a2) and torch.equal(c1.movement, c2.movement)
    opt2 = torch.optim.AdamW(loaded.parameters(), lr=1e-3)
    restore_optimizer(opt2, optim)
    assert opt2.state_dict()["state"].keys() == opt.state_dict()["state"].keys()
    assert not any(p.suffix == ".pkl" or p.suffix == ".pt" for p in (tmp_path / "ck").iterdir())
    from safetensors.torch import load_file
    assert not any(k.startswith("__optim__") for k in load_file(str(tmp_path / "ck" / "model.safetensors")))
    assert (tmp_path / "ck" / "optimizer.safetensors").is_file()


def test_corrupted_or_missing_checkpoints_are_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint folder"):
        load_checkpoint(tmp_path / "nope")
    folder = tmp_path / "bad"
    save_checkpoint(folder, CoAPolicy(PolicyConfig(**SMALL)))
    (folder / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="not a readable safetensors"):
        load_checkpoint(folder)
    (folder / "config.json").write_text('{"variant": "magic"}')
    with pytest.raises(CheckpointError, match="not a valid policy config"):
        load_checkpoint(folder)


def _condition(policy, batch, overlay=None, select=None):
    ctx = policy.encode(batch["rgb"], batch["proprio"], batch["words"], batch["words_pad"])
    chain = policy.predict_chain(ctx) if policy.cfg.uses_affordances else None
    if chain is not None and select is not None:
        chain.select = select
    return policy.condition(ctx, chain, overlay)


def test_ablation_switches_remove_their_input():
    torch.manual_seed(2)
    batch = _batch(PolicyConfig(**SMALL))
    a, b = torch.zeros(4, 3, 48, 48), torch.ones(4, 3, 48, 48)
    text_only = CoAPolicy(PolicyConfig(variant="text", **SMALL)).eval()
    assert not hasattr(text_only, "overlay_vision")
    assert torch.equal(_condition(text_only, batch, a), _condition(text_only, batch, b))  # the overlay is ignored
    full = CoAPolicy(PolicyConfig(variant="coa", **SMALL)).eval()
    assert not torch.allclose(_condition(full, batch, a), _condition(full, batch, b))  # ...and used when on
    dp = CoAPolicy(PolicyConfig(variant="dp", **SMALL)).eval()
    assert not hasattr(dp, "select_head") and not hasattr(dp, "fusion")
    assert _condition(dp, batch).shape[1] == dp.cfg.d_model
    visual = CoAPolicy(PolicyConfig(variant="visual", **SMALL)).eval()
    assert not hasattr(visual, "text_tokens")
    with pytest.raises(ValueError, match="overlay"):
        _condition(visual, batch, None)


def test_selection_suppresses_object_and_grasp_tokens_when_holding():
    torch.manual_seed(3)
    policy = CoAPolicy(PolicyConfig(variant="text", **SMALL)).eval()
    batch = _batch(policy.cfg)
    holding = torch.tensor([[0, 0, 1, 1]] * 4, dtype=torch.bool)
    ctx = policy.encode(batch["rgb"], batch["proprio"], batch["words"], batch["words_pad"])
    chain = policy.predict_chain(ctx)
    chain.select = holding
    base = policy.condition(ctx, chain, None)
    # moving the (unselected) object box and grasp points changes nothing
    chain.box = torch.rand_like(chain.box)
    chain.grasp = torch.rand_like(chain.grasp)
    assert torch.allclose(policy.condition(ctx, chain, None), base, atol=1e-6)
    # while moving the (selected) movement does
    chain.movement = torch.rand_like(chain.movement)
    assert not torch.allclose(policy.condition(ctx, chain, None), base, atol=1e-6)
    # with dynamic selection off, every affordance is used even when the head says otherwise
    off = CoAPolicy(PolicyConfig(variant="text", dynamic_selection=False, **SMALL)).eval()
    off.load_state_dict(policy.state_dict())
    ctx = off.encode(batch["rgb"], batch["proprio"], batch["words"], batch["words_pad"])
    c = off.predict_chain(ctx)
    assert bool(c.select.all())


def test_ddim_sampling_denoises_a_known_chunk():
    """A head trained briefly on one constant chunk samples near it (the schedule and the
    sampler agree)."""
    torch.manual_seed(4)
    head = DiffusionHead(2, 4, 8, steps=20, inference_steps=5, channels=(16, 32))
    target = torch.tensor([[0.5, -0.5]]).repeat(4, 1)[None].repeat(8, 1, 1)
    cond = torch.zeros(8, 8)
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    for _ in range(300):
        opt.zero_grad()
        head.loss(target, cond).backward()
        opt.step()
    sample = head.sample(cond[:2], torch.Generator().manual_seed(0))
    assert float((sample - target[:2]).abs().mean()) < 0.15
    # fewer DDIM steps at sampling time: from the same noise another path, nearer the target than the noise
    fewer = head.sample(cond[:2], torch.Generator().manual_seed(0), steps=3)
    noise = torch.randn(fewer.shape, generator=torch.Generator().manual_seed(0))
    assert not torch.equal(fewer, sample) and float((fewer - target[:2]).abs().mean()) < float((noise - target[:2]).abs().mean())
    assert torch.equal(head.sample(cond[:2], torch.Generator().manual_seed(0), steps=5), sample)  # its own count
    for bad in (0, 21):
        with pytest.raises(ValueError, match=r"DDIM steps must be in 1\.\.20"):
            head.sample(cond[:2], steps=bad)
    ab = cosine_alphas_cumprod(100)
    assert torch.all(ab[1:] < ab[:-1]) and 0 < float(ab[-1]) < 0.01


def test_config_validates():
    with pytest.raises(ValueError, match="variant must be one of"):
        PolicyConfig(variant="gpt")
    with pytest.raises(ValueError, match="multiple of patch_size"):
        PolicyConfig(image_size=60, patch_size=8)
    assert PolicyConfig.from_json(PolicyConfig(**SMALL).to_json()) == PolicyConfig(**SMALL)
    with pytest.raises(ValueError, match="head_condition must be one of"):
        PolicyConfig(head_condition="images")
    with pytest.raises(ValueError, match="dp variant"):
        PolicyConfig(variant="dp", head_condition="chain")


def test_tokenizer_pads_and_maps_unknown_words():
    tok = Tokenizer(VOCAB, 6)
    ids, pad = tok.encode(["clean the table", "wipe the table please now and then"])
    assert ids.shape == (2, 6) and pad[0].tolist() == [False, False, False, True, True, True]
    assert ids[1, 0] == 1 and not pad[1].any()  # "wipe" is unknown; the sentence is cut at 6
    np.testing.assert_array_equal(ids[0, :3].numpy(), [VOCAB.index(w) for w in ("clean", "the", "table")])


def test_dropping_unselected_tokens_at_inference_equals_masking_them():
    torch.manual_seed(5)
    policy = CoAPolicy(PolicyConfig(variant="coa", **SMALL)).eval()
    batch = _batch(policy.cfg, b=2)
    overlay = batch["overlay"]
    with torch.no_grad():
        ctx = policy.encode(batch["rgb"], batch["proprio"], batch["words"], batch["words_pad"])
        chain = policy.predict_chain(ctx)
        chain.select = torch.tensor([[0, 0, 1, 1], [0, 0, 1, 1]], dtype=torch.bool)
        both = policy.condition(ctx, chain, overlay)  # batch of 2: the masked path
        one = ChainTensors(chain.select[:1], chain.box[:1], chain.grasp[:1], chain.spatial[:1], chain.movement[:1],
                           embedding=chain.embedding[:1])
        single = policy.condition(Context(ctx.vector[:1], ctx.label_frame[:1], ctx.label_tokens[:1]), one, overlay[:1])  # batch of 1: the dropped path
    torch.testing.assert_close(single, both[:1], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("variant", ["coa", "text", "visual"])
def test_a_chain_conditioned_head_does_not_see_the_scene(variant):
    """head_condition "chain": the condition depends on the chain, the overlay and the robot's
    state, never on the backbone's context; the head trains without images or backbone."""
    torch.manual_seed(6)
    policy = CoAPolicy(PolicyConfig(variant=variant, head_condition="chain", **SMALL)).eval()
    batch = _batch(policy.cfg)
    state = torch.randn(4, HEAD_STATE_DIM)
    chain = ChainTensors(batch["select_mask"], batch["box"], batch["grasp"], batch["spatial"], batch["movement"],
                         batch["spatial_valid"])
    with torch.no_grad():
        ctx = policy.encode(batch["rgb"], batch["proprio"], batch["words"], batch["words_pad"])
        other = policy.encode(torch.rand_like(batch["rgb"]), -batch["proprio"], batch["words"], batch["words_pad"])
        cond = policy.condition(ctx, chain, batch["overlay"], state)
        assert torch.equal(cond, policy.condition(other, chain, batch["overlay"], state))
        assert torch.equal(cond, policy.condition(None, chain, batch["overlay"], state))
        assert not torch.allclose(cond, policy.condition(None, chain, batch["overlay"], state + 1))
        moved = ChainTensors(chain.select, chain.box, chain.grasp, chain.spatial, chain.movement.flip(1),
                             chain.spatial_valid)
        if variant != "visual":  # the visual variant sees the chain only as drawn
            assert not torch.allclose(cond, policy.condition(None, moved, batch["overlay"], state))
        with pytest.raises(ValueError, match="head_state"):
            policy.predict(batch, draw=lambda c: batch["overlay"])
        actions, _ = policy.predict(batch, draw=lambda c: batch["overlay"], head_state=lambda c: state)
        assert actions.shape == (4, policy.cfg.horizon, policy.cfg.action_dim)
    # the head alone: no images in the batch, only head parameters get gradients
    head_batch = {k: v for k, v in batch.items() if k not in ("rgb", "proprio", "words", "words_pad")}
    head_batch["head_state"] = state
    policy.train()
    loss = losses.head_loss(policy, head_batch, torch.Generator().manual_seed(0))["total"]
    loss.backward()
    for name, p in policy.named_parameters():
        assert p.grad is None or policy.is_head_parameter(name), name
    assert any(p.grad is not None for n, p in policy.named_parameters() if n.startswith("state_encoder"))
    assert not any(p.grad is not None for n, p in policy.named_parameters() if n.startswith(("vision", "backbone",
                                                                                            "locator")))
    with pytest.raises(ValueError, match="does not see the scene"):
        losses.head_loss(CoAPolicy(PolicyConfig(**SMALL)), head_batch)


def test_a_chain_conditioned_head_drops_unselected_tokens_like_it_masks_them():
    torch.manual_seed(7)
    policy = CoAPolicy(PolicyConfig(variant="coa", head_condition="chain", **SMALL)).eval()
    batch = _batch(policy.cfg, b=2)
    state = torch.randn(2, HEAD_STATE_DIM)
    chain = ChainTensors(torch.tensor([[0, 0, 1, 1], [0, 0, 1, 1]], dtype=torch.bool), batch["box"], batch["grasp"],
                         batch["spatial"], batch["movement"], batch["spatial_valid"])
    one = ChainTensors(chain.select[:1], chain.box[:1], chain.grasp[:1], chain.spatial[:1], chain.movement[:1],
                       chain.spatial_valid[:1])
    with torch.no_grad():
        both = policy.condition(None, chain, batch["overlay"], state)  # batch of 2: the masked path
        single = policy.condition(None, one, batch["overlay"][:1], state[:1])  # batch of 1: the dropped path
    torch.testing.assert_close(single, both[:1], atol=1e-5, rtol=1e-5)


def test_the_selection_loss_trains_the_selection_alone_and_learns_a_fixed_batch():
    torch.manual_seed(0)
    policy = CoAPolicy(PolicyConfig(**SMALL))
    batch = _batch(policy.cfg)
    trainable = [p for n, p in policy.named_parameters() if policy.is_select_parameter(n)]
    assert trainable and all(n.startswith("select_head.") for n, _ in policy.named_parameters()
                             if policy.is_select_parameter(n))
    out = losses.select_loss(policy, batch)
    out["total"].backward()
    # the backbone is encoded without gradients: nothing but the selection MLP gets one
    assert all(p.grad is None for n, p in policy.named_parameters() if not policy.is_select_parameter(n))
    opt = torch.optim.AdamW(trainable, lr=1e-2)
    before = float(out["select"].detach())
    for _ in range(30):
        opt.zero_grad()
        losses.select_loss(policy, batch)["total"].backward()
        opt.step()
    after = losses.select_loss(policy, batch)
    assert float(after["select"].detach()) < 0.5 * before and float(after["select_error"]) == 0.0


def test_the_chain_loss_trains_backbone_and_chain_head_not_the_action_head():
    torch.manual_seed(0)
    policy = CoAPolicy(PolicyConfig(head_condition="chain", **SMALL))
    batch = _batch(policy.cfg)
    out = losses.chain_loss(policy, batch)
    assert set(out) == {"select", "geometry", "locate", "spatial_valid", "total"}
    out["total"].backward()
    for n, p in policy.named_parameters():
        if policy.is_head_parameter(n):  # the head is neither run nor given a gradient
            assert p.grad is None, n
    assert all(policy.is_chain_parameter(n) for n in ("vision.patchify.weight", "locator.queries.weight", "select_head.0.weight"))
    assert policy.vision.patchify.weight.grad.abs().sum() > 0 and policy.select_head[0].weight.grad.abs().sum() > 0
    trainable = [p for n, p in policy.named_parameters() if policy.is_chain_parameter(n)]
    opt = torch.optim.AdamW(trainable, lr=3e-3)
    before = {k: float(v.detach()) for k, v in out.items()}
    for _ in range(40):
        opt.zero_grad()
        losses.chain_loss(policy, batch)["total"].backward()
        opt.step()
    after = losses.chain_loss(policy, batch)
    assert float(after["total"].detach()) < 0.5 * before["total"]
    assert float(after["geometry"].detach()) < before["geometry"]
    # the full loss is the same chain terms plus the diffusion loss
    full = losses.policy_loss(policy, {**batch, "head_state": torch.randn(4, HEAD_STATE_DIM)}, torch.Generator().manual_seed(0))
    for k in ("select", "geometry", "locate", "spatial_valid"):
        torch.testing.assert_close(full[k], after[k])
    with pytest.raises(ValueError, match="predicts no chain"):
        losses.chain_loss(CoAPolicy(PolicyConfig(variant="dp", **SMALL)), batch)


@given(st.lists(st.floats(0.0, 1.0, allow_nan=False, width=32), min_size=12, max_size=12))
def test_unordered_pads_are_the_same_for_a_grasp_and_its_half_turn(xs):
    from models.policy import unordered_pads

    g = torch.tensor(xs, dtype=torch.float32).view(2, 3, 2)
    u = unordered_pads(g)
    torch.testing.assert_close(u, unordered_pads(g[:, [0, 2, 1]]), rtol=0, atol=0)
    torch.testing.assert_close(u[:, 0], g[:, 0], rtol=0, atol=0)  # the TCP stays first
    for b in range(2):  # the same two pads, the one further left first
        assert sorted(map(tuple, u[b, 1:].tolist())) == sorted(map(tuple, g[b, 1:].tolist()))
        assert u[b, 1, 0] <= u[b, 2, 0]


def test_a_symmetric_grasp_head_cannot_tell_swapped_pads_apart():
    torch.manual_seed(0)
    batch = _batch(PolicyConfig(**SMALL))
    state = torch.randn(4, HEAD_STATE_DIM)
    out = {}
    for sym in (False, True):
        policy = CoAPolicy(PolicyConfig(head_condition="chain", symmetric_grasp=sym, **SMALL)).eval()
        chains = [ChainTensors(batch["select_mask"], batch["box"], g, batch["spatial"], batch["movement"])
                  for g in (batch["grasp"], batch["grasp"][:, [0, 2, 1]])]
        with torch.no_grad():
            out[sym] = [policy.condition(None, c, batch["overlay"], state) for c in chains]
    torch.testing.assert_close(out[True][0], out[True][1])
    assert not torch.allclose(out[False][0], out[False][1])
    with pytest.raises(ValueError, match="n_grasp 3"):
        PolicyConfig(symmetric_grasp=True, n_grasp=2)


def test_the_head_feature_set_sizes_the_state_encoder_and_older_configs_read_set_1():
    cfg = PolicyConfig(head_condition="chain", head_features=2, **SMALL)
    policy = CoAPolicy(cfg).eval()
    assert policy.state_encoder[0].in_features == HEAD_STATE_DIMS[2] == 31
    batch = _batch(cfg)
    chain = ChainTensors(batch["select_mask"], batch["box"], batch["grasp"], batch["spatial"], batch["movement"])
    with torch.no_grad():
        assert policy.condition(None, chain, batch["overlay"], torch.randn(4, 31)).shape[0] == 4
    saved = json.loads(cfg.to_json())
    del saved["head_features"]  # a config written before the feature sets existed
    assert PolicyConfig.from_json(json.dumps(saved)).head_features == 1
    with pytest.raises(ValueError, match=r"head_features must be one of \[1, 2, 3\]"):
        PolicyConfig(head_features=4)


def test_a_head_widened_to_a_larger_feature_set_computes_what_it_did():
    small = CoAPolicy(PolicyConfig(head_condition="chain", head_features=1, **SMALL)).eval()
    wide = CoAPolicy(PolicyConfig(head_condition="chain", head_features=3, **SMALL)).eval()
    wide.load_state_dict(wide.widened_state(small.state_dict()))
    batch = _batch(small.cfg)
    chain = ChainTensors(batch["select_mask"], batch["box"], batch["grasp"], batch["spatial"], batch["movement"])
    state = torch.randn(4, HEAD_STATE_DIMS[1])
    extended = torch.cat([state, torch.randn(4, HEAD_STATE_DIMS[3] - HEAD_STATE_DIMS[1])], dim=1)  # any new features
    with torch.no_grad():
        torch.testing.assert_close(wide.condition(None, chain, batch["overlay"], extended),
                                   small.condition(None, chain, batch["overlay"], state))
    assert wide.state_encoder[0].weight[:, HEAD_STATE_DIMS[1]:].abs().sum() == 0
    with pytest.raises(ValueError, match="cannot narrow"):
        small.widened_state(wide.state_dict())


def test_a_selection_that_reads_the_fingers_starts_as_it_was_and_reads_the_last_steps_widths():
    """`select_fingers`: the selection MLP reads the last observation step's two finger widths
    beside the context. Widened from a selection without them (zero weights), it gives the same
    logits whatever the fingers; once they have weight, the logits follow the last step's widths
    (proprio 7-8) and nothing else of the proprioception."""
    from models.config import FINGERS

    torch.manual_seed(0)
    plain = CoAPolicy(PolicyConfig(**SMALL)).eval()
    reads = CoAPolicy(PolicyConfig(select_fingers=True, **SMALL)).eval()
    assert reads.select_head[0].in_features == plain.select_head[0].in_features + 2
    reads.load_state_dict(reads.widened_state(plain.state_dict()))
    batch = _batch(plain.cfg)
    with torch.no_grad():
        ctx = reads.encode(batch["rgb"], batch["proprio"], batch["words"], batch["words_pad"])
        torch.testing.assert_close(ctx.fingers, batch["proprio"][:, -1, FINGERS])
        torch.testing.assert_close(reads.select_logits(ctx), plain.select_logits(ctx))
        reads.select_head[0].weight[:, -2:].normal_()
        moved = Context(ctx.vector, ctx.label_frame, ctx.label_tokens, ctx.fingers + 1.0)
        assert not torch.allclose(reads.select_logits(moved), reads.select_logits(ctx))
        earlier = batch["proprio"].clone()
        earlier[:, 0, FINGERS] += 1.0  # an earlier step's fingers: only through the context
        ctx2 = reads.encode(batch["rgb"], earlier, batch["words"], batch["words_pad"])
        torch.testing.assert_close(ctx2.fingers, ctx.fingers)
    with pytest.raises(ValueError, match="select_fingers needs a selection"):
        PolicyConfig(select_fingers=True, variant="dp")
    saved = json.loads(PolicyConfig(**SMALL).to_json())
    del saved["select_fingers"]  # a config written before the option existed
    assert PolicyConfig.from_json(json.dumps(saved)).select_fingers is False


def test_a_selection_over_patterns_starts_as_the_bits_and_learns_whole_patterns():
    """`select_patterns`: the selection is the most likely of the 16 patterns. Widened from four
    independent bits, each pattern scores half its bits' signed logits, so the selection is the
    same and the cross-entropy of a pattern is the sum of its bits' BCE. Trained on labels whose
    bits are not independent, it fits them exactly, and its selection is always a pattern row."""
    from models.policy import SELECT_PATTERNS, pattern_index

    torch.manual_seed(0)
    bits = CoAPolicy(PolicyConfig(**SMALL)).eval()
    patterns = CoAPolicy(PolicyConfig(select_patterns=True, **SMALL))
    assert patterns.select_head[-1].out_features == 16
    patterns.load_state_dict(patterns.widened_state(bits.state_dict()))
    patterns.eval()
    v = 3.0 * torch.randn(500, bits.select_head[0].in_features)
    with torch.no_grad():
        lb, lp = bits.select_head(v), patterns.select_head(v)
    assert torch.equal(bits.selection(lb), patterns.selection(lp))
    target = torch.rand(500, 4) > 0.5
    torch.testing.assert_close(losses.selection_loss(patterns, lp, target)["select"], 4 * losses.selection_loss(bits, lb, target)["select"])
    assert torch.equal(SELECT_PATTERNS[pattern_index(target)], target)
    # labels from the three common patterns (all, holding, placing): learned as patterns
    batch = _batch(patterns.cfg, b=6)
    n = 6
    batch["select_mask"] = SELECT_PATTERNS[torch.tensor([15, 3, 1, 15, 3, 1])]
    opt = torch.optim.AdamW([p for k, p in patterns.named_parameters() if patterns.is_select_parameter(k)], lr=1e-2)
    patterns.train()
    for _ in range(40):
        opt.zero_grad()
        losses.select_loss(patterns, batch)["total"].backward()
        opt.step()
    patterns.eval()
    out = losses.select_loss(patterns, batch)
    assert float(out["select_error"]) == 0.0 and float(out["select"].detach()) < 0.1
    with torch.no_grad():
        chain = patterns.predict_chain(patterns.encode(batch["rgb"], batch["proprio"], batch["words"],
                                                       batch["words_pad"]))
    assert torch.equal(chain.select, batch["select_mask"]) and chain.select_logits.shape == (n, 16)
    # with dynamic selection off, a pattern selection selects every affordance, as the bits do
    off = CoAPolicy(PolicyConfig(select_patterns=True, dynamic_selection=False, **SMALL)).eval()
    with torch.no_grad():
        everything = off.predict_chain(off.encode(batch["rgb"], batch["proprio"], batch["words"], batch["words_pad"]))
    assert everything.select.shape == (n, 4) and bool(everything.select.all())
    with pytest.raises(ValueError, match="select_patterns needs a selection"):
        PolicyConfig(select_patterns=True, variant="dp")
    saved = json.loads(PolicyConfig(**SMALL).to_json())
    del saved["select_patterns"]  # a config written before the option existed
    assert PolicyConfig.from_json(json.dumps(saved)).select_patterns is False
