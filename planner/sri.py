"""The Strategic Reasoning Injector (the paper's section 3.3 and its appendix's Algorithm 1).

- :class:`StrategyAdapter`: ``F_strategy = MLP(E_text(T_strategy))``, from the stored strategy embedding
  (``strategy_embedding``, 384-d for the default MiniLM encoder) to the ego query's width.
- :class:`GTTrajectoryEncoder`: ``F_gt = E_gt(gt_traj)``, Algorithm 1's subgraph layers (per-point MLP,
  max-pool over time, expand, concatenate), then a final max-pool.
- :class:`StrategicReasoningInjector`: the two, with the residual update ``Q_ego <- Q_ego + F_strategy``.
  ``L_sim = 1 - cos(F_strategy, F_gt)`` is :func:`planner.losses.similarity_loss`.

Open choices, each a constructor argument:

- the adapter is ``Linear(text_dim, hidden) -> ReLU -> Linear(hidden, query_dim)`` with ``hidden = query_dim``
  (the paper says "a lightweight MLP" and finds self-attention no better);
- the subgraph layer is GenAD's (``LaneNet``'s ``MLP``: ``Linear -> LayerNorm -> ReLU``), 3 layers as GenAD's
  ego-history and lane encoders, of width ``query_dim // 2`` so that the concatenation gives ``query_dim``;
- the encoder reads the ground truth as the host stores it (VAD: per-step offsets).
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from planner.errors import PlannerError


class StrategyAdapter(nn.Module):
    """``F_strategy = MLP(e)``: ``(..., text_dim)`` -> ``(..., query_dim)``.

    Args:
        text_dim: width of the stored strategy embedding (384 for all-MiniLM-L6-v2).
        query_dim: width of the host planner's ego query.
        hidden_dim: the MLP's hidden width; ``None``: ``query_dim``.
    """

    def __init__(self, text_dim: int = 384, query_dim: int = 256, hidden_dim: int | None = None):
        super().__init__()
        hidden_dim = query_dim if hidden_dim is None else hidden_dim
        self.text_dim, self.query_dim = text_dim, query_dim
        self.mlp = nn.Sequential(nn.Linear(text_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, query_dim))

    def forward(self, strategy_emb: Tensor) -> Tensor:
        if strategy_emb.shape[-1] != self.text_dim:
            raise PlannerError(f"the strategy embedding must be (..., {self.text_dim}), got "
                               f"{tuple(strategy_emb.shape)} (set text_dim to the store's embedding width)")
        return self.mlp(strategy_emb.to(self.mlp[0].weight.dtype))


class SubgraphLayer(nn.Module):
    """One layer of Algorithm 1: per-point ``MLP``, max over time, expanded back and concatenated: width x2."""

    def __init__(self, in_dim: int, hidden_dim: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(in_dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.ReLU())

    def forward(self, x: Tensor) -> Tensor:
        x = self.mlp(x)
        pooled = x.amax(dim=-2, keepdim=True).expand_as(x)
        return torch.cat([x, pooled], dim=-1)


class GTTrajectoryEncoder(nn.Module):
    """Algorithm 1: ``(..., T, point_dim)`` trajectories -> ``(..., out_dim)`` features ``F_gt``.

    ``L`` subgraph layers of hidden width ``out_dim // 2`` (each doubles it by the concatenation), then a
    max-pool over the ``T`` points. Leading dimensions are free: ``(B, T, 2)`` or Algorithm 1's ``(B, N, T, 2)``.

    Args:
        out_dim: feature width (the ego query's, to compare with ``F_strategy``); even.
        num_layers: ``L``, the number of subgraph layers (GenAD: 3).
        point_dim: coordinates per point (2: x, y).
    """

    def __init__(self, out_dim: int = 256, num_layers: int = 3, point_dim: int = 2):
        super().__init__()
        if out_dim % 2 or out_dim < 2:
            raise PlannerError(f"the GT trajectory encoder's out_dim must be even (2 x its hidden width), "
                               f"got {out_dim}")
        if num_layers < 1:
            raise PlannerError(f"the GT trajectory encoder needs at least one subgraph layer, got {num_layers}")
        hidden = out_dim // 2
        self.point_dim, self.out_dim = point_dim, out_dim
        self.layers = nn.Sequential(*(SubgraphLayer(point_dim if i == 0 else out_dim, hidden)
                                      for i in range(num_layers)))

    def forward(self, traj: Tensor) -> Tensor:
        if traj.dim() < 2 or traj.shape[-1] != self.point_dim:
            raise PlannerError(f"the GT trajectory must be (..., T, {self.point_dim}), got {tuple(traj.shape)}")
        first = self.layers[0].mlp[0].weight
        return self.layers(traj.to(first.dtype)).amax(dim=-2)


class StrategicReasoningInjector(nn.Module):
    """SRI: the adapter, the residual injection into the ego query and the GT trajectory encoder.

    Args:
        text_dim, query_dim, adapter_hidden: see :class:`StrategyAdapter`.
        gt_encoder_layers: ``L`` of :class:`GTTrajectoryEncoder`.
    """

    def __init__(self, text_dim: int = 384, query_dim: int = 256, adapter_hidden: int | None = None,
                 gt_encoder_layers: int = 3):
        super().__init__()
        self.adapter = StrategyAdapter(text_dim, query_dim, adapter_hidden)
        self.gt_encoder = GTTrajectoryEncoder(query_dim, gt_encoder_layers)

    def forward(self, ego_query: Tensor, strategy_emb: Tensor, present: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``Q_ego + F_strategy``, and ``F_strategy`` itself ``(B, query_dim)``.

        ``ego_query``: ``(B, query_dim)`` or ``(B, ..., query_dim)`` (VAD: ``(B, 1, D)``); ``strategy_emb``:
        ``(B, text_dim)``; ``present``: ``(B,)`` flags, ``False`` where the frame has no annotation, whose
        ``F_strategy`` is then zero (its query goes through unchanged).
        """
        f_strategy = self.adapter(strategy_emb)
        if f_strategy.dim() != 2 or f_strategy.shape[0] != ego_query.shape[0]:
            raise PlannerError(f"the strategy embedding must be (B, text_dim) with the ego query's B = "
                               f"{ego_query.shape[0]}, got {tuple(strategy_emb.shape)}")
        if ego_query.shape[-1] != f_strategy.shape[-1]:
            raise PlannerError(f"the ego query must be (B, ..., {f_strategy.shape[-1]}), got {tuple(ego_query.shape)}")
        if present is not None:
            f_strategy = f_strategy * present.reshape(-1, 1).to(f_strategy.dtype)
        expand = f_strategy.reshape(f_strategy.shape[0], *([1] * (ego_query.dim() - 2)), f_strategy.shape[-1])
        return ego_query + expand, f_strategy

    def encode_gt(self, gt_traj: Tensor) -> Tensor:
        """``F_gt``: ``(B, T, 2)`` -> ``(B, query_dim)``."""
        return self.gt_encoder(gt_traj)


__all__ = ["GTTrajectoryEncoder", "StrategicReasoningInjector", "StrategyAdapter", "SubgraphLayer"]
