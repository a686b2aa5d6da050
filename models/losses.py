"""The training objectives of the CoA policy: the whole model, the chain alone, the action head
alone, dynamic selection alone, and the head's few-step distillation (each returns its terms and
"total")."""

from __future__ import annotations

import torch
from torch import nn

from models.diffusion import DiffusionHead
from models.policy import LOCATE_WEIGHT, ChainTensors, CoAPolicy, pattern_index


def selection_loss(policy: CoAPolicy, logits: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
    """Against the labels' (B, 4) bool selection: "select", the BCE of the bits or the
    cross-entropy of the pattern; "select_error", the share of bits the selection gets wrong."""
    if policy.cfg.select_patterns:
        loss = nn.functional.cross_entropy(logits, pattern_index(target))
    else:
        loss = nn.functional.binary_cross_entropy_with_logits(logits, target.float())
    return {"select": loss, "select_error": (policy.selection(logits) != target).float().mean()}


def policy_loss(policy: CoAPolicy, batch: dict, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """Diffusion loss on the action chunk plus, with affordances, the chain loss (selection BCE,
    L1 on the geometry that is present, the locator's cross-entropy on each point's cell, BCE
    on which placement points exist). The action head is conditioned on the
    ground-truth chain and overlay (teacher forcing)."""
    context = policy.encode(batch["rgb"], batch["proprio"], batch["words"], batch["words_pad"])
    out, chain = {}, None
    if policy.cfg.uses_affordances:
        pred = policy.predict_chain(context)
        out.update(chain_terms(policy, pred, batch))
        chain = ChainTensors(batch["select_mask"].bool(), batch["box"], batch["grasp"], batch["spatial"],
                             batch["movement"], embedding=pred.embedding)
    cond = policy.condition(context, chain, batch.get("overlay"), batch.get("head_state"))
    out["diffusion"] = policy.head.loss(batch["actions"], cond, generator, batch.get("rows"))
    out["total"] = out["diffusion"] + sum(out.get(k, 0.0) for k in ("select", "geometry", "locate", "spatial_valid"))
    return out


def chain_terms(policy: CoAPolicy, pred: ChainTensors, batch: dict) -> dict[str, torch.Tensor]:
    """The chain loss against the labels: selection BCE, L1 on the geometry that is present,
    the locator's cross-entropy on each point's cell, BCE on which placement points exist."""
    sel, sp_valid = batch["select_mask"].bool(), batch["spatial_valid"]
    out = {"select": selection_loss(policy, pred.select_logits, sel)["select"]}
    geo = 0.0
    for p, g, valid in [
            (pred.box, batch["box"], sel[:, 0:1]),
            (pred.grasp.flatten(1), batch["grasp"].flatten(1), sel[:, 1:2]),
            (pred.spatial.flatten(1), batch["spatial"].flatten(1), sp_valid.repeat_interleave(2, 1)),
            (pred.movement.flatten(1), batch["movement"].flatten(1), sel[:, 3:4])]:
        w = valid.float().expand_as(p)
        geo = geo + (torch.abs(p - g) * w).sum() / w.sum().clamp(min=1.0)
    out["geometry"] = geo
    # the locator's cells: each point's ground-truth cell, where that point exists
    box = batch["box"]
    gt_points = torch.cat([(0.5 * (box[:, :2] + box[:, 2:])).unsqueeze(1), batch["grasp"], batch["spatial"],
                           batch["movement"]], dim=1)
    exists = torch.cat([sel[:, 0:1], sel[:, 1:2].expand(-1, policy.cfg.n_grasp), sp_valid,
                        sel[:, 3:4].expand(-1, policy.cfg.n_movement)], dim=1).float()
    ce = nn.functional.cross_entropy(pred.point_logits.flatten(0, 1), policy.locator.cell_index(gt_points).flatten(),
                                     reduction="none").view_as(exists)
    out["locate"] = LOCATE_WEIGHT * (ce * exists).sum() / exists.sum().clamp(min=1.0)
    out["spatial_valid"] = nn.functional.binary_cross_entropy_with_logits(pred.spatial_logits, sp_valid.float())
    return out


def chain_loss(policy: CoAPolicy, batch: dict) -> dict[str, torch.Tensor]:
    """The chain loss alone, for `train --stage chain`: the backbone and chain head trained on
    the chain labels (of states the first stage never saw: DAgger demos, another expert's
    margin) without the action head, which the checkpoint keeps as it is."""
    if not policy.cfg.uses_affordances:
        raise ValueError(f"a {policy.cfg.variant!r} policy predicts no chain")
    out = chain_terms(policy, policy.predict_chain(policy.encode(batch["rgb"], batch["proprio"], batch["words"],
                                                           batch["words_pad"])), batch)
    out["total"] = sum(out.values())
    return out


def _head_condition(policy: CoAPolicy, batch: dict) -> torch.Tensor:
    """The head's condition (B, C) from the batch's ground-truth chain, its overlay and `head_state`
    (head_condition "chain": the backbone is not run)."""
    if policy.cfg.head_condition != "chain":
        raise ValueError("the head stages train a head that does not see the scene (head_condition 'chain')")
    chain = ChainTensors(batch["select_mask"].bool(), batch["box"], batch["grasp"], batch["spatial"],
                         batch["movement"], batch["spatial_valid"].bool())
    return policy.condition(None, chain, batch.get("overlay"), batch["head_state"])


def head_loss(policy: CoAPolicy, batch: dict, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """The diffusion loss alone, for head_condition "chain": the head conditioned on the
    ground-truth chain, its overlay and `head_state`, without running the backbone (which
    the head does not see)."""
    diffusion = policy.head.loss(batch["actions"], _head_condition(policy, batch), generator, batch.get("rows"))
    return {"diffusion": diffusion, "total": diffusion}


def distill_loss(policy: CoAPolicy, batch: dict, generator: torch.Generator | None = None, *,
                 teacher: DiffusionHead, teacher_steps: int) -> dict[str, torch.Tensor]:
    """Distillation of a head's DDIM (`train --stage distill`): from the same noise and condition,
    the mean squared distance between the chunks the policy's head gives in its own
    `inference_steps` and those `teacher` gives in `teacher_steps`. The condition is the batch's
    "cond" (B, C) where it has one (recorded in closed loop), else the head's from the batch's
    chain (its encoders stay as they are: only the U-Net learns); the noise is drawn as
    `head.loss` draws it (a batch's share of `rows` under DDP)."""
    with torch.no_grad():
        cond = batch["cond"] if "cond" in batch else _head_condition(policy, batch)
    head = policy.head
    b = cond.shape[0]
    start, stop, total = batch.get("rows") or (0, b, b)
    if stop - start != b:
        raise ValueError(f"rows {start}..{stop} do not match the {b} conditions")
    noise = torch.randn((total, head.horizon, head.action_dim), generator=generator)[start:stop]
    with torch.no_grad():
        target = teacher.denoise(noise, cond, teacher_steps, compiled=True)
    distill = nn.functional.mse_loss(head.denoise(noise, cond), target)
    return {"distill": distill, "total": distill}


def select_loss(policy: CoAPolicy, batch: dict) -> dict[str, torch.Tensor]:
    """Dynamic affordance selection alone, for `train --stage select`: the selection BCE on the
    backbone's context (encoded without gradients: only the selection MLP learns), and the
    share of selection bits it gets wrong (reported, not trained on)."""
    with torch.no_grad():
        context = policy.encode(batch["rgb"], batch["proprio"], batch["words"], batch["words_pad"])
    out = selection_loss(policy, policy.select_logits(context), batch["select_mask"].bool())
    out["total"] = out["select"]
    return out

