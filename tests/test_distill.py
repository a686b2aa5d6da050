"""`train --stage distill`: a head that samples in a few DDIM steps what its init samples in many."""

import numpy as np
import pytest
import torch

from coa_hybrid.cli import main
from models.diffusion import DiffusionHead


def test_denoise_is_the_sample_of_its_noise_and_differentiable():
    torch.manual_seed(0)
    head = DiffusionHead(8, 8, 16, 100, 5, (32, 64))
    cond = torch.randn(3, 16)
    x = head.sample(cond, torch.Generator().manual_seed(7), compiled=False)
    noise = torch.randn((3, 8, 8), generator=torch.Generator().manual_seed(7))
    assert torch.equal(head.denoise(noise, cond), x)  # sample draws the noise, denoise maps it
    assert torch.allclose(head.denoise(noise, cond, compiled=True), x, atol=1e-4)
    assert not torch.allclose(head.denoise(noise, cond, 2), x, atol=1e-3)  # the steps matter
    y = head.denoise(noise, cond, 3)
    y.square().sum().backward()
    assert sum(float(p.grad.abs().sum()) for p in head.net.parameters() if p.grad is not None) > 0
    with pytest.raises(ValueError, match=r"DDIM steps must be in 1\.\.100"):
        head.denoise(noise, cond, 0)


def test_distill_loss_is_zero_against_itself_and_its_gradient_descends():
    """The loss of a head against itself at its own steps is 0 (to float32); against its 10 steps a
    small step along minus its gradient, which reaches the U-Net only, lowers it on the same noise."""
    import copy
    from types import SimpleNamespace

    from models.losses import distill_loss

    torch.manual_seed(0)
    head = DiffusionHead(8, 8, 16, 100, 3, (32, 64))
    teacher = copy.deepcopy(head).requires_grad_(False)
    student = SimpleNamespace(head=head)
    batch = {"cond": torch.randn(6, 16)}

    def loss(steps: int) -> torch.Tensor:
        return distill_loss(student, batch, torch.Generator().manual_seed(3), teacher=teacher,
                            teacher_steps=steps)["total"]

    assert float(loss(3).detach()) < 1e-8
    before = loss(10)
    before.backward()
    grads = [p.grad for p in head.net.parameters()]
    assert all(g is not None for g in grads) and float(before.detach()) > 1e-4
    norm = torch.sqrt(sum((g ** 2).sum() for g in grads))
    with torch.no_grad():
        for p in head.net.parameters():
            p -= 1e-3 * p.grad / norm
        assert float(loss(10)) < float(before.detach())


def _gap(student, teacher_head, teacher_steps, batches) -> float:
    """The distillation loss of `student` against the teacher on fixed batches and noise."""
    from models import losses

    with torch.no_grad():
        return float(np.mean([float(losses.distill_loss(student, b, torch.Generator().manual_seed(i),
                                                        teacher=teacher_head, teacher_steps=teacher_steps)["total"])
                              for i, b in enumerate(batches)]))


def test_the_distill_stage_trains_the_unet_alone_to_the_teachers_steps(data, ck, tmp_path, capsys):
    from coa_hybrid.data.windows import HeadSamples, Normalizer
    from coa_hybrid.policy.decoding import load_decoding
    from coa_hybrid.training.stages import TrainConfig, train
    from coa_hybrid.training.config import DistillOptions
    from models.checkpoint import load_checkpoint, weights_sha256
    from tests.test_dataset import _ran_as_trained

    head_ck = tmp_path / "head"
    assert main(["train", "--stage", "head", "--init-from", str(ck), "--data", str(data), "--out", str(head_ck),
                 "--steps", "3", "--batch-size", "8", "--quiet"]) == 0
    # the teacher's steps: its decoding's (kept with the checkpoint) unless named
    assert main(["checkpoint", str(head_ck), "--samples", "4", "--in-range", "--ddim-steps", "6"]) == 0
    out = tmp_path / "distilled"
    assert main(["train", "--stage", "distill", "--init-from", str(head_ck), "--data", str(data), "--out", str(out),
                 "--steps", "200", "--batch-size", "8", "--lr", "2e-3", "--ema-decay", "0", "--val-every", "100",
                 "--distill-steps", "3", "--quiet"]) == 0
    policy, state, _ = load_checkpoint(out)
    teacher, teacher_state, _ = load_checkpoint(head_ck)
    assert policy.cfg.inference_steps == 3 and state["stage"] == "distill" and state["teacher_steps"] == 6
    assert state["init_from"] == str(head_ck) and state["init_sha256"] == weights_sha256(head_ck)
    assert state["normalizer"] == teacher_state["normalizer"]
    trained, before = policy.state_dict(), teacher.state_dict()
    moved = [k for k in before if not torch.equal(before[k], trained[k])]
    assert moved and all(k.startswith("head.net.") for k in moved)  # the U-Net alone; its condition as it was
    # it runs with the teacher's decoding in its own steps
    kept = load_decoding(out)
    assert (kept.samples, kept.in_range, kept.ddim_steps) == (4, True, 0)
    # closer to the teacher's six steps than the teacher's own three steps are, on the demos' conditions
    samples = HeadSamples([data], Normalizer.from_json(state["normalizer"]), horizon=policy.cfg.horizon,
                          keep_action_range=True, quiet=True, overlay_size=policy.cfg.image_size,
                          cameras=tuple(state["cameras"]), head_features=policy.cfg.head_features)
    batches = [samples.batch(np.arange(i, len(samples.demo_index), 5)[:16]) for i in range(3)]
    three_step_teacher = load_checkpoint(head_ck)[0]
    three_step_teacher.head.inference_steps = 3
    # (a barely trained teacher's six steps are a rough function of the noise, mostly clamped: 0.55 ->
    # 0.45-0.51 in 200 steps here, by the threads torch runs; test_distill_loss_descends pins the gradient)
    assert _gap(policy, teacher.head, 6, batches) < _gap(three_step_teacher, teacher.head, 6, batches)
    # resumable: 20 + 20 steps give the weights of 40
    kw = dict(data=data, batch_size=8, val_every=20, lr=1e-3, quiet=True, stage="distill",
              distill=DistillOptions(distill_steps=3))
    train(TrainConfig(out=tmp_path / "a", steps=40, init_from=head_ck, **kw))
    train(TrainConfig(out=tmp_path / "b", steps=20, init_from=head_ck, **kw))
    train(TrainConfig(out=tmp_path / "b", steps=40, resume=True, **kw))
    whole = load_checkpoint(tmp_path / "a")[0].state_dict()
    for k, v in load_checkpoint(tmp_path / "b")[0].state_dict().items():
        assert torch.equal(v, whole[k]), k
    # the learned mode runs it
    run = tmp_path / "run"
    assert main(["run", "--task", "CleanTrash", "--obstacles", "--mode", "learned", "--checkpoint", str(out),
                 "--seed", "4", "--time-limit", "1.0", "--out", str(run), "--quiet"]) == 0
    _ran_as_trained(run, out)
    # what it refuses, in one line each
    capsys.readouterr()
    bad = [(["--init-from", str(ck)], "reads the backbone's scene features"),
           (["--init-from", str(head_ck), "--distill-steps", "6"], "must be fewer than the teacher's 6"),
           (["--init-from", str(head_ck), "--teacher-steps", "101"], "at most 100")]
    for extra, message in bad:
        assert main(["train", "--stage", "distill", "--data", str(data), "--out", str(tmp_path / "x"), "--quiet",
                     *extra]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err
    assert main(["train", "--stage", "head", "--distill-steps", "2", "--init-from", str(ck), "--data", str(data),
                 "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert "--distill-steps is for --stage distill" in capsys.readouterr().err


def test_the_distill_stage_can_learn_on_the_teachers_own_closed_loop_conditions(data, ck, tmp_path, capsys):
    """`--rollouts N`: the conditions are the init's head inputs in N learned-mode episodes (seeded:
    the same whichever process ran them), the first of them the condition of the first decision."""
    from coa_hybrid.agents.learned import PolicyAgent
    from coa_hybrid.policy.decoding import Decoding
    from coa_hybrid.policy.loading import load_policy
    from coa_hybrid.report import SafetyReport
    from coa_hybrid.sim.cell import Cell, object_word
    from coa_hybrid.sim.env import Environment
    from coa_hybrid.tasks import make_task
    from coa_hybrid.training.rollouts import ROLLOUT_SEED, rollout_conditions
    from models.checkpoint import load_checkpoint

    head_ck = tmp_path / "head"
    assert main(["train", "--stage", "head", "--init-from", str(ck), "--data", str(data), "--out", str(head_ck),
                 "--steps", "3", "--batch-size", "8", "--quiet"]) == 0
    one = rollout_conditions(head_ck, "CleanTrash", True, "default", 2, quiet=True, time_limit=2.0)
    two = rollout_conditions(head_ck, "CleanTrash", True, "default", 2, workers=2, quiet=True, time_limit=2.0)
    net = load_checkpoint(head_ck)[0].head.net
    # a decision each 0.4 s until the time is up (or a command is refused)
    assert all(1 <= len(c) <= 5 and c.shape[1] == net.down[0].film[1].in_features - net.t_dim for c in one)
    assert all(np.array_equal(a, b) for a, b in zip(one, two)) and not np.array_equal(one[0], one[1])
    lp = load_policy(head_ck)
    env = Environment(make_task("CleanTrash", obstacles=True))
    env.reset(ROLLOUT_SEED)
    lp.policy.recorded_conditions = []
    PolicyAgent(Cell(env, env.success), SafetyReport(run={}), lp, instruction=env.instruction, label=object_word(env),
                time_limit=2.0, decoding=Decoding()).decide()
    env.close()
    assert np.array_equal(lp.policy.recorded_conditions[0].numpy()[0], one[0][0])
    # the stage learns on them (the last episode validating)
    out = tmp_path / "distilled"
    capsys.readouterr()
    assert main(["train", "--stage", "distill", "--init-from", str(head_ck), "--data", str(data), "--out", str(out),
                 "--rollouts", "2", "--rollout-time", "2", "--steps", "3", "--batch-size", "4",
                 "--quiet"]) == 0
    assert "(1 train / 1 validation episodes)" in capsys.readouterr().out
    state = load_checkpoint(out)[1]
    assert state["rollouts"] == {"task": "CleanTrash", "obstacles": True, "variant": "default", "episodes": 2,
                                 "first_seed": ROLLOUT_SEED, "decisions": len(one[0]) + len(one[1])}
    assert state["log"][-1]["val"]["distill"] > 0

