"""The losses ReAL-AD adds to a host planner's own (the paper's section 3.5 and its appendix).

``L_overall = L_baseline + lambda_0 L_sim + lambda_1 L_gt_recon + lambda_2 L_coarse + lambda_3 L_hier_kl``;
:class:`planner.head.ReALADHead` weighs and names them, these functions compute them unweighted:

- :func:`similarity_loss`: ``L_sim = 1 - cos(F_strategy, F_gt)``.
- :func:`displacement_loss`: ``L_gt_recon = ||Dec(F_gt) - gt_traj||_2``, read as the Euclidean distance per
  waypoint, averaged (the L2 error the paper reports, so its scale does not grow with the horizon).
- :func:`trajectory_l1`: ``L_coarse = L_baseline(pred_coarse, gt_coarse)`` with VAD's planning regression,
  an L1 loss, as the baseline objective (a host with another objective applies its own to the coarse output).
- :func:`coarse_trajectory_gt`: the appendix's Bezier coarse ground truth.
- :func:`gaussian_kl` and :func:`hier_kl`: the two-level KL, in the direction the paper writes,
  ``D_KL(N(mu_curr, sigma_curr) || N(mu_fut, sigma_fut))``. GenAD's code (``ProbabilisticLoss``) computes the
  reverse, ``KL(future || present)``; both vanish exactly when the two distributions agree.

Every loss reduces to a scalar: a mean over samples (and waypoints), a sum over latent dimensions (as GenAD).
Weights (``weight``) are 0/1 or soft masks broadcast against the per-item loss; a mean over no weight is 0.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from planner.errors import PlannerError

#: The Bezier coarse ground truth is defined for 6 waypoints (3 s at 2 Hz): P1, P3, P4, P6 are its controls.
COARSE_STEPS = 6
_CONTROL_INDEX = (0, 2, 3, 5)


def _weighted_mean(values: Tensor, weight: Tensor | None) -> Tensor:
    """Mean of ``values``; with ``weight`` (broadcast to it), ``sum(w * v) / sum(w)``, 0 where ``sum(w) == 0``."""
    if weight is None:
        return values.mean()
    weight = weight.to(values.dtype).expand_as(values)
    return (values * weight).sum() / weight.sum().clamp(min=1e-12)


def similarity_loss(f_strategy: Tensor, f_gt: Tensor, weight: Tensor | None = None) -> Tensor:
    """``L_sim = 1 - cos(F_strategy, F_gt)`` over the last dimension, averaged over the rest.

    ``f_strategy``, ``f_gt``: ``(..., D)`` of the same shape; ``weight``: ``(...)``, e.g. the present flags.
    """
    if f_strategy.shape != f_gt.shape:
        raise PlannerError(f"L_sim needs F_strategy and F_gt of one shape, got {tuple(f_strategy.shape)} "
                           f"and {tuple(f_gt.shape)}")
    return _weighted_mean(1.0 - F.cosine_similarity(f_strategy, f_gt, dim=-1), weight)


def _check_traj(pred: Tensor, gt: Tensor, name: str) -> None:
    if pred.shape != gt.shape or pred.shape[-1] != 2:
        raise PlannerError(f"{name} needs a prediction and a ground truth of one shape (..., T, 2), got "
                           f"{tuple(pred.shape)} and {tuple(gt.shape)}")


def displacement_loss(pred: Tensor, gt: Tensor, weight: Tensor | None = None) -> Tensor:
    """Mean Euclidean distance per waypoint, ``||pred - gt||_2`` over the 2 coordinates (``L_gt_recon``).

    ``pred``, ``gt``: ``(..., T, 2)``; ``weight``: broadcastable to ``(..., T)`` (e.g. VAD's ``ego_fut_masks``).
    """
    _check_traj(pred, gt, "L_gt_recon")
    return _weighted_mean(torch.linalg.vector_norm(pred - gt, dim=-1), weight)


def trajectory_l1(pred: Tensor, gt: Tensor, weight: Tensor | None = None) -> Tensor:
    """Mean absolute error per coordinate (VAD's planning regression ``loss_plan_reg`` without its weight).

    ``pred``, ``gt``: ``(..., T, 2)``; ``weight``: broadcastable to ``(..., T)``.
    """
    _check_traj(pred, gt, "the L1 trajectory loss")
    per_step = (pred - gt).abs().mean(dim=-1)
    return _weighted_mean(per_step, weight)


def bezier_basis(num: int = COARSE_STEPS, *, dtype: torch.dtype = torch.float32,
                 device: torch.device | str | None = None) -> Tensor:
    """Cubic Bernstein weights ``C(3,k) t^k (1-t)^(3-k)`` at ``t = 0, 1/(num-1), ..., 1``: ``(num, 4)``."""
    t = torch.linspace(0.0, 1.0, num, dtype=dtype, device=device)[:, None]
    k = torch.arange(4, dtype=dtype, device=device)
    binom = torch.tensor([1.0, 3.0, 3.0, 1.0], dtype=dtype, device=device)
    return binom * t**k * (1.0 - t) ** (3 - k)


def coarse_trajectory_gt(offsets: Tensor) -> Tensor:
    """The appendix's coarse trajectory ground truth: ``(..., 6, 2)`` offsets -> ``(..., 6, 2)`` offsets.

    Offsets -> absolute points by a cumulative sum -> control points ``P1, P3, P4, P6`` -> the cubic Bezier
    curve sampled at ``t = 0, 0.2, ..., 1`` -> offsets again (the first point is its own offset from the
    origin). The first and last absolute points are kept; the four in between are smoothed.
    """
    if offsets.dim() < 2 or tuple(offsets.shape[-2:]) != (COARSE_STEPS, 2):
        raise PlannerError(f"coarse_trajectory_gt takes offsets of shape (..., {COARSE_STEPS}, 2), "
                           f"got {tuple(offsets.shape)}")
    if not offsets.is_floating_point():
        raise PlannerError(f"coarse_trajectory_gt takes floating-point offsets, got {offsets.dtype}")
    absolute = offsets.cumsum(dim=-2)
    controls = absolute[..., list(_CONTROL_INDEX), :]
    # the basis in float64 whatever the input: t = 0.2 k is then exact to the input's precision
    basis = bezier_basis(dtype=torch.float64, device=offsets.device).to(offsets.dtype)
    curve = basis @ controls
    return torch.diff(curve, dim=-2, prepend=torch.zeros_like(curve[..., :1, :]))


def gaussian_kl(mu_p: Tensor, log_sigma_p: Tensor, mu_q: Tensor, log_sigma_q: Tensor) -> Tensor:
    """``KL(N(mu_p, sigma_p) || N(mu_q, sigma_q))`` of diagonal Gaussians, summed over the last dimension.

    Per dimension: ``log(sigma_q / sigma_p) + (sigma_p^2 + (mu_p - mu_q)^2) / (2 sigma_q^2) - 1/2``, the paper's
    ``1/2 (log sigma_fut^2 / sigma_curr^2 - 1 + (sigma_curr^2 + (mu_curr - mu_fut)^2) / sigma_fut^2)``
    with ``p = curr`` and ``q = fut``. Returns shape ``(...)``.
    """
    shapes = {tuple(t.shape) for t in (mu_p, log_sigma_p, mu_q, log_sigma_q)}
    if len(shapes) != 1:
        raise PlannerError(f"gaussian_kl needs four tensors of one shape, got {sorted(shapes)}")
    var_ratio = torch.exp(2.0 * (log_sigma_p - log_sigma_q))
    mean_term = (mu_p - mu_q) ** 2 * torch.exp(-2.0 * log_sigma_q)
    return (log_sigma_q - log_sigma_p + 0.5 * (var_ratio + mean_term) - 0.5).sum(dim=-1)


def hier_kl(mu_curr: Sequence[Tensor], log_sigma_curr: Sequence[Tensor], mu_fut: Sequence[Tensor],
            log_sigma_fut: Sequence[Tensor], beta_c: float = 0.5, beta_f: float = 1.0) -> Tensor:
    """``L_hier_kl = beta_c D_KL(z^c_curr || z^c_fut) + beta_f D_KL(z^f_curr || z^f_fut)``.

    Each argument is the pair ``(coarse, fine)`` of ``(..., L)`` tensors: the "current" distributions (from
    the present inputs, used at inference) and the "future" ones (also fed the ground-truth future, used in
    training). Each level's KL is summed over the latent dimensions and averaged over samples; the paper's
    defaults are ``beta_c = 0.5``, ``beta_f = 1.0``.
    """
    pairs = (mu_curr, log_sigma_curr, mu_fut, log_sigma_fut)
    if any(len(p) != 2 for p in pairs):
        raise PlannerError("hier_kl takes (coarse, fine) pairs for mu_curr, log_sigma_curr, mu_fut and "
                           f"log_sigma_fut, got lengths {[len(p) for p in pairs]}")
    kl_c = gaussian_kl(mu_curr[0], log_sigma_curr[0], mu_fut[0], log_sigma_fut[0]).mean()
    kl_f = gaussian_kl(mu_curr[1], log_sigma_curr[1], mu_fut[1], log_sigma_fut[1]).mean()
    return beta_c * kl_c + beta_f * kl_f


__all__ = ["COARSE_STEPS", "bezier_basis", "coarse_trajectory_gt", "displacement_loss", "gaussian_kl",
           "hier_kl", "similarity_loss", "trajectory_l1"]
