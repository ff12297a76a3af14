"""Agreement between two motion estimates (block matcher against the codec) in pixel units."""

from __future__ import annotations

import numpy as np


def motion_agreement(
    reference_px: np.ndarray, estimate_px: np.ndarray, moving_px: float = 0.5
) -> dict[str, float]:
    """End-point error and cosine similarity of `estimate_px` against `reference_px`.

    Both are raw pixel grids ``[..., 2, Gh, Gw]`` (``normalize=False``). "Moving" blocks are those
    where the reference moves at least `moving_px`; cosine is only meaningful there (a static
    block has no direction). An estimate of exactly zero on a moving block counts as cosine 0.
    Returns ``epe_all_px``, ``epe_moving_px``, ``cos_moving``, ``moving_fraction``, ``blocks``.
    """
    ref = np.moveaxis(np.asarray(reference_px, np.float64), -3, -1).reshape(-1, 2)
    est = np.moveaxis(np.asarray(estimate_px, np.float64), -3, -1).reshape(-1, 2)
    if ref.shape != est.shape:
        raise ValueError(f"shapes differ: {np.shape(reference_px)} vs {np.shape(estimate_px)}")
    epe = np.linalg.norm(est - ref, axis=1)
    ref_norm, est_norm = np.linalg.norm(ref, axis=1), np.linalg.norm(est, axis=1)
    moving = ref_norm >= moving_px
    cos = (ref * est).sum(1)[moving] / np.maximum(ref_norm[moving] * est_norm[moving], 1e-12)
    nan = float("nan")
    return {
        "epe_all_px": float(epe.mean()),
        "epe_moving_px": float(epe[moving].mean()) if moving.any() else nan,
        "cos_moving": float(cos.mean()) if moving.any() else nan,
        "moving_fraction": float(moving.mean()),
        "blocks": float(len(ref)),
    }
