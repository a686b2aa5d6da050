"""Chains as the policy's tensors (`models.policy.ChainTensors`, in [0, 1] of the label camera's
image) and as `AffordanceChain`s in pixels, both ways; and a dataset's stored labels as tensors."""

from __future__ import annotations

import h5py
import numpy as np
import torch

from coa_hybrid.affordances.types import (AffordanceChain, GraspAffordance, MovementAffordance, ObjectAffordance,
                                          SpatialAffordance)
from models.policy import ChainTensors


def chain_to_pixels(chain: ChainTensors, i: int, wh: tuple[int, int], camera: str, label: str) -> AffordanceChain:
    """Row i of a predicted chain as an AffordanceChain in pixels, selected affordances only."""
    w, h = wh
    scale = np.array([w, h], dtype=float)
    sel = chain.select[i].tolist()
    box = chain.box[i].numpy() * np.array([w, h, w, h])
    obj = None
    if sel[0] and box[2] > box[0] and box[3] > box[1]:
        obj = ObjectAffordance(label, tuple(box))
    grasp = GraspAffordance(tuple(map(tuple, chain.grasp[i].numpy() * scale))) if sel[1] else None
    sp_valid = chain.spatial_valid[i].numpy() if chain.spatial_valid is not None else np.ones(len(chain.spatial[i]), bool)
    sp = chain.spatial[i].numpy()[sp_valid] * scale
    spatial = SpatialAffordance(tuple(map(tuple, sp))) if sel[2] and len(sp) else None
    movement = MovementAffordance(tuple(map(tuple, chain.movement[i].numpy() * scale))) if sel[3] else None
    return AffordanceChain(camera, obj, grasp, spatial, movement)

def _fixed_rows(points: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """points (k, 2) as exactly n rows (extra dropped, missing zero) and which rows are real."""
    out, valid = np.zeros((n, 2)), np.zeros(n, bool)
    k = min(n, len(points))
    out[:k], valid[:k] = points[:k], True
    return out, valid

def pixels_to_chain(chain: AffordanceChain, template: ChainTensors, wh: tuple[int, int]) -> ChainTensors:
    """The inverse of `chain_to_pixels` for one chain: what conditions the action head. Geometry of
    an affordance the chain does not have stays as in `template` (it is masked out by the
    selection); the chain embedding is the template's."""
    w, h = wh
    scale = np.array([w, h], dtype=float)
    sel = torch.tensor([chain.select_mask], dtype=torch.bool)
    box = template.box.clone()
    if chain.object is not None:
        box[0] = torch.tensor(np.array(chain.object.box) / np.array([w, h, w, h]), dtype=box.dtype)
    parts = {}
    for kind in ("grasp", "spatial", "movement"):
        t = getattr(template, kind).clone()
        a = getattr(chain, kind)
        valid = None
        if a is not None:
            rows, valid = _fixed_rows(a.uv / scale, t.shape[1])
            if kind == "movement" or kind == "grasp":
                rows[~valid] = rows[valid][-1]  # a shorter polyline holds its last point
            t[0] = torch.tensor(rows, dtype=t.dtype)
        parts[kind] = (t, valid)
    sp_valid = template.spatial_valid.clone() if template.spatial_valid is not None else None
    if parts["spatial"][1] is not None:
        sp_valid = torch.tensor(parts["spatial"][1][None])
    return ChainTensors(sel, box, parts["grasp"][0], parts["spatial"][0], parts["movement"][0], sp_valid,
                        template.select_logits, template.embedding)


def chain_fields(aff: h5py.Group, t, wh: np.ndarray) -> dict[str, np.ndarray]:
    """The chain's geometry at step(s) t of a demo's affordance group, normalized to [0, 1] of
    the label camera's image (0 where absent): box, grasp, spatial, movement, spatial_valid."""
    box = aff["object_bbox"][t] / np.concatenate([wh, wh])
    spatial = aff["spatial_points"][t] / wh
    out = {"spatial_valid": ~np.isnan(spatial[..., 0])}
    for field, value in (("box", box), ("grasp", aff["grasp_points"][t] / wh), ("spatial", spatial),
                         ("movement", aff["movement_points"][t] / wh)):
        out[field] = np.nan_to_num(value.astype(np.float32), nan=0.0)
    return out
