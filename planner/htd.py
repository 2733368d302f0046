"""The Hierarchical Trajectory Decoder (the paper's section 3.5 and its appendix's Algorithm 2).

A two-layer conditional variational decoder:

- coarse layer: ``mu^c, log sigma^c = DistributionEncoder_theta([f_ego; g_reactive])``, ``z^c ~ N(mu^c, sigma^c)``;
- fine layer: ``mu^f, log sigma^f = DistributionEncoder_phi([f_ego; z^c; g_regulatory])``, ``z^f ~ N(mu^f, sigma^f)``;
- two streams, ``h = GRU(repeat(z, T), f_ego)`` and ``pred = MLP(h)``, give the coarse and the fine trajectory
  (per-step offsets, as VAD's ``ego_fut_preds``), extending GenAD's temporal decoding.

What the paper leaves open follows GenAD (``GenAD_head.py``: ``distribution_forward``,
``future_states_predict``; ``generator/distributions.py``), each a constructor argument:

- two distributions per level, as GenAD's ``present_distribution`` / ``future_distribution``: the "current"
  one reads the layer's inputs; the "future" one reads them concatenated with the flattened ground-truth
  future (GenAD: the GT future trajectories, ``T * 2`` values). The fine layer's future distribution reads the
  ground truth, the coarse layer's the Bezier coarse ground truth its stream is trained on
  (``coarse_posterior="coarse_gt"``; ``"gt"`` feeds it the fine ground truth);
- in training (``module.training`` and a ground truth given) ``z`` is drawn from the future distribution,
  ``mu + sigma * eps`` (GenAD); otherwise from the current one, and ``inference="mean"`` takes its mean
  (deterministic) where GenAD draws ``mu + sigma * eps`` there too (``inference="sample"``);
- latent width ``L = 32`` and ``log sigma`` clamped to ``[-5, 5]`` (GenAD's ``latent_dim``, ``min/max_log_sigma``);
- the GRU has 4 layers (GenAD's ``layer_dim``) of ``ego_dim / 4`` units, and its initial state is ``f_ego``
  split into 4 chunks, one per layer (``gru_init="split"``: GenAD reshapes its state features into the GRU's
  hidden state; we split per sample); ``gru_init="linear"`` maps ``f_ego`` to the state by a learned layer,
  for any width. The GRU's input is ``z`` repeated ``T`` times (GenAD and the paper:
  ``stream_inputs="latent"``); ``"latent+commands"`` feeds each stream its layer's command feature
  too, ``[z^c; g_reactive]`` and ``[z^f; g_regulatory]``, so the commands reach the trajectory directly
  and not only through the latent (which a small HTD learns to ignore: docs/benchmarks.md, bench.planner);
- the waypoint MLP is GenAD's ``PredictModel`` head: ``hidden -> 2 hidden -> 4 hidden -> 2`` (x num_modes);
- the coarse and the fine stream have their own GRU and MLP (``share_streams=False``; the paper writes one
  equation for both).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from planner.errors import PlannerError
from planner.losses import coarse_trajectory_gt

GRU_INITS = ("split", "linear")
STREAM_INPUTS = ("latent", "latent+commands")
INFERENCE = ("mean", "sample")
COARSE_POSTERIORS = ("coarse_gt", "gt")


class DistributionEncoder(nn.Module):
    """Algorithm 2: ``(B, S, D)`` (or ``(B, D)``) -> ``mu, log_sigma`` of shape ``(B, L)``.

    Three 1x1 convolutions ``D -> 2D -> 2D -> D/2`` (ReLU after the first two), adaptive average pooling
    over the ``S`` positions, a 1x1 convolution to ``2L``; ``log_sigma`` clamped to ``[min, max]``.
    """

    def __init__(self, in_dim: int, latent_dim: int = 32, min_log_sigma: float = -5.0, max_log_sigma: float = 5.0):
        super().__init__()
        if in_dim < 2:
            raise PlannerError(f"the distribution encoder needs an input width of at least 2, got {in_dim}")
        if min_log_sigma > max_log_sigma:
            raise PlannerError(f"min_log_sigma ({min_log_sigma}) is above max_log_sigma ({max_log_sigma})")
        compress = in_dim // 2
        self.in_dim, self.latent_dim = in_dim, latent_dim
        self.min_log_sigma, self.max_log_sigma = min_log_sigma, max_log_sigma
        self.encoder = nn.Sequential(
            nn.Conv1d(in_dim, 2 * in_dim, 1), nn.ReLU(),
            nn.Conv1d(2 * in_dim, 2 * in_dim, 1), nn.ReLU(),
            nn.Conv1d(2 * in_dim, compress, 1),
        )
        self.last = nn.Sequential(nn.AdaptiveAvgPool1d(1), nn.Conv1d(compress, 2 * latent_dim, 1))

    def forward(self, s_t: Tensor) -> tuple[Tensor, Tensor]:
        if s_t.dim() == 2:
            s_t = s_t[:, None, :]
        if s_t.dim() != 3 or s_t.shape[-1] != self.in_dim:
            raise PlannerError(f"the distribution encoder takes (B, S, {self.in_dim}), got {tuple(s_t.shape)}")
        out = self.last(self.encoder(s_t.transpose(1, 2)))[..., 0]  # (B, 2L)
        mu, log_sigma = out[:, : self.latent_dim], out[:, self.latent_dim:]
        return mu, log_sigma.clamp(self.min_log_sigma, self.max_log_sigma)


def waypoint_mlp(hidden: int, out_dim: int) -> nn.Sequential:
    """GenAD's ``PredictModel`` head: ``hidden -> 2 hidden -> 4 hidden -> out_dim``, ReLU between."""
    return nn.Sequential(nn.Linear(hidden, 2 * hidden), nn.ReLU(), nn.Linear(2 * hidden, 4 * hidden), nn.ReLU(),
                         nn.Linear(4 * hidden, out_dim))


class TrajectoryStream(nn.Module):
    """``h = GRU(repeat(z, T), f_ego)``, ``pred = MLP(h)``: ``(B, L), (B, ego_dim)`` -> ``(B, M, T, 2)``.

    ``context_dim`` > 0: ``forward`` takes a ``(B, context_dim)`` context too, and the GRU reads
    ``repeat([z; context], T)``.
    """

    def __init__(self, latent_dim: int, ego_dim: int, horizon: int, num_modes: int = 1, hidden_dim: int | None = None,
                 num_layers: int = 4, init: str = "split", context_dim: int = 0):
        super().__init__()
        if init not in GRU_INITS:
            raise PlannerError(f"gru_init must be one of {GRU_INITS}, got {init!r}")
        if hidden_dim is None:
            if ego_dim % num_layers:
                raise PlannerError(f"gru_hidden defaults to ego_dim / gru_layers, but {ego_dim} is not divisible "
                                   f"by {num_layers}; set gru_hidden (with gru_init='linear')")
            hidden_dim = ego_dim // num_layers
        if init == "split" and hidden_dim * num_layers != ego_dim:
            raise PlannerError(f"gru_init='split' cuts f_ego ({ego_dim}) into {num_layers} states of {hidden_dim}: "
                               f"{num_layers} x {hidden_dim} != {ego_dim}; use gru_init='linear'")
        self.horizon, self.num_modes, self.hidden_dim, self.num_layers = horizon, num_modes, hidden_dim, num_layers
        self.context_dim = context_dim
        self.init_proj = nn.Linear(ego_dim, num_layers * hidden_dim) if init == "linear" else None
        self.gru = nn.GRU(latent_dim + context_dim, hidden_dim, num_layers, batch_first=True)
        self.mlp = waypoint_mlp(hidden_dim, 2 * num_modes)

    def forward(self, z: Tensor, f_ego: Tensor, context: Tensor | None = None) -> Tensor:
        b = z.shape[0]
        if self.context_dim:
            if context is None or tuple(context.shape) != (b, self.context_dim):
                got = None if context is None else tuple(context.shape)
                raise PlannerError(f"the stream reads a context of shape ({b}, {self.context_dim}), got {got}")
            z = torch.cat([z, context.to(z.dtype)], dim=-1)
        h0 = f_ego if self.init_proj is None else self.init_proj(f_ego)
        h0 = h0.reshape(b, self.num_layers, self.hidden_dim).transpose(0, 1).contiguous()
        h, _ = self.gru(z[:, None, :].expand(b, self.horizon, z.shape[-1]), h0)
        out = self.mlp(h)  # (B, T, 2M)
        return out.reshape(b, self.horizon, self.num_modes, 2).transpose(1, 2)


@dataclass
class HTDOutput:
    """What :class:`HierarchicalTrajectoryDecoder` returns.

    Attributes:
        fine, coarse: ``(B, M, T, 2)`` per-step offsets.
        current: ``{"coarse": (mu, log_sigma), "fine": (mu, log_sigma)}``, each ``(B, L)``.
        future: the same for the future distributions; ``None`` without a ground truth.
        z: the latent codes used, ``{"coarse": (B, L), "fine": (B, L)}``.
    """

    fine: Tensor
    coarse: Tensor
    current: dict[str, tuple[Tensor, Tensor]]
    future: dict[str, tuple[Tensor, Tensor]] | None
    z: dict[str, Tensor]


class HierarchicalTrajectoryDecoder(nn.Module):
    """HTD: ``f_ego (B, ego_dim)``, ``g_reactive``, ``g_regulatory`` ``(B, command_dim)`` -> :class:`HTDOutput`.

    Args:
        ego_dim: width of ``f_ego``.
        command_dim: width of each command feature; 0 conditions on ``f_ego`` alone (the TRI ablated).
        horizon: ``T`` future steps.
        num_modes: trajectories per sample (VAD predicts one per navigation command: 3).
        latent_dim, min_log_sigma, max_log_sigma: of each :class:`DistributionEncoder`.
        gru_layers, gru_hidden, gru_init, share_streams: of the streams (see the module docstring).
        coarse_posterior: what the coarse future distribution reads: ``"coarse_gt"`` or ``"gt"``.
        inference: ``"mean"`` or ``"sample"``: the latent taken outside training.
        stream_inputs: what the streams' GRUs read: ``"latent"`` (GenAD, the paper) or
            ``"latent+commands"`` (each stream its layer's command feature too; the same as
            ``"latent"`` when ``command_dim`` is 0).
    """

    def __init__(self, ego_dim: int = 256, command_dim: int = 16, horizon: int = 6, num_modes: int = 1,
                 latent_dim: int = 32, min_log_sigma: float = -5.0, max_log_sigma: float = 5.0, gru_layers: int = 4,
                 gru_hidden: int | None = None, gru_init: str = "split", share_streams: bool = False,
                 coarse_posterior: str = "coarse_gt", inference: str = "mean", stream_inputs: str = "latent"):
        super().__init__()
        if stream_inputs not in STREAM_INPUTS:
            raise PlannerError(f"stream_inputs must be one of {STREAM_INPUTS}, got {stream_inputs!r}")
        if share_streams and stream_inputs != "latent" and command_dim:
            raise PlannerError("share_streams with stream_inputs='latent+commands': the two streams read different "
                               "command features, so each needs its own GRU")
        if inference not in INFERENCE:
            raise PlannerError(f"inference must be one of {INFERENCE}, got {inference!r}")
        if coarse_posterior not in COARSE_POSTERIORS:
            raise PlannerError(f"coarse_posterior must be one of {COARSE_POSTERIORS}, got {coarse_posterior!r}")
        self.ego_dim, self.command_dim, self.horizon, self.latent_dim = ego_dim, command_dim, horizon, latent_dim
        self.inference, self.coarse_posterior = inference, coarse_posterior
        self.stream_context = stream_inputs == "latent+commands" and command_dim > 0
        dist = dict(latent_dim=latent_dim, min_log_sigma=min_log_sigma, max_log_sigma=max_log_sigma)
        coarse_in, fine_in, future = ego_dim + command_dim, ego_dim + latent_dim + command_dim, 2 * horizon
        self.coarse_current = DistributionEncoder(coarse_in, **dist)
        self.coarse_future = DistributionEncoder(coarse_in + future, **dist)
        self.fine_current = DistributionEncoder(fine_in, **dist)
        self.fine_future = DistributionEncoder(fine_in + future, **dist)
        stream = dict(latent_dim=latent_dim, ego_dim=ego_dim, horizon=horizon, num_modes=num_modes,
                      hidden_dim=gru_hidden, num_layers=gru_layers, init=gru_init,
                      context_dim=command_dim if self.stream_context else 0)
        self.coarse_stream = TrajectoryStream(**stream)
        self.fine_stream = self.coarse_stream if share_streams else TrajectoryStream(**stream)

    def _condition(self, name: str, g: Tensor | None, b: int) -> list[Tensor]:
        if self.command_dim == 0:
            return []
        if g is None or g.shape != (b, self.command_dim):
            got = None if g is None else tuple(g.shape)
            raise PlannerError(f"the HTD needs {name} of shape ({b}, {self.command_dim}), got {got}")
        return [g]

    def _draw(self, current: tuple[Tensor, Tensor], future: tuple[Tensor, Tensor] | None) -> Tensor:
        if self.training and future is not None:
            mu, log_sigma = future
        else:
            mu, log_sigma = current
            if self.inference == "mean":
                return mu
        return mu + torch.exp(log_sigma) * torch.randn_like(mu)

    def forward(self, f_ego: Tensor, g_reactive: Tensor | None = None, g_regulatory: Tensor | None = None,
                gt: Tensor | None = None, gt_coarse: Tensor | None = None) -> HTDOutput:
        """Decode; ``gt`` ``(B, T, 2)`` (and optionally its ``gt_coarse``) adds the future distributions."""
        if f_ego.dim() != 2 or f_ego.shape[-1] != self.ego_dim:
            raise PlannerError(f"the HTD takes f_ego of shape (B, {self.ego_dim}), got {tuple(f_ego.shape)}")
        b = f_ego.shape[0]
        reactive = [f_ego, *self._condition("g_reactive", g_reactive, b)]
        future_c = future_f = None
        if gt is not None:
            if tuple(gt.shape) != (b, self.horizon, 2):
                raise PlannerError(f"the ground truth must be ({b}, {self.horizon}, 2), got {tuple(gt.shape)}")
            if self.coarse_posterior == "coarse_gt" and gt_coarse is None:
                gt_coarse = coarse_trajectory_gt(gt)
            seen_c = gt_coarse if self.coarse_posterior == "coarse_gt" else gt
            future_c = self.coarse_future(torch.cat([*reactive, seen_c.to(f_ego.dtype).flatten(1)], dim=-1))
        current_c = self.coarse_current(torch.cat(reactive, dim=-1))
        z_c = self._draw(current_c, future_c)
        regulatory = [f_ego, z_c, *self._condition("g_regulatory", g_regulatory, b)]
        if gt is not None:
            future_f = self.fine_future(torch.cat([*regulatory, gt.to(f_ego.dtype).flatten(1)], dim=-1))
        current_f = self.fine_current(torch.cat(regulatory, dim=-1))
        z_f = self._draw(current_f, future_f)
        future = None if gt is None else {"coarse": future_c, "fine": future_f}
        ctx_c, ctx_f = (g_reactive, g_regulatory) if self.stream_context else (None, None)
        return HTDOutput(fine=self.fine_stream(z_f, f_ego, ctx_f), coarse=self.coarse_stream(z_c, f_ego, ctx_c),
                         current={"coarse": current_c, "fine": current_f}, future=future,
                         z={"coarse": z_c, "fine": z_f})


class MLPTrajectoryDecoder(nn.Module):
    """The plain decoder of the HTD ablation: VAD's ``ego_fut_decoder``, ``(B, in_dim)`` -> ``(B, M, T, 2)``.

    ``num_layers`` blocks ``Linear(in, hidden) -> ReLU`` (VAD: 2, of the input's width) and a last
    ``Linear`` to ``M * T * 2``.
    """

    def __init__(self, in_dim: int, horizon: int = 6, num_modes: int = 1, hidden_dim: int | None = None,
                 num_layers: int = 2):
        super().__init__()
        hidden_dim = in_dim if hidden_dim is None else hidden_dim
        layers: list[nn.Module] = []
        for i in range(num_layers):
            layers += [nn.Linear(in_dim if i == 0 else hidden_dim, hidden_dim), nn.ReLU()]
        layers.append(nn.Linear(hidden_dim if num_layers else in_dim, num_modes * horizon * 2))
        self.in_dim, self.horizon, self.num_modes = in_dim, horizon, num_modes
        self.mlp = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        if x.dim() != 2 or x.shape[-1] != self.in_dim:
            raise PlannerError(f"the MLP decoder takes (B, {self.in_dim}), got {tuple(x.shape)}")
        return self.mlp(x).reshape(x.shape[0], self.num_modes, self.horizon, 2)


__all__ = ["COARSE_POSTERIORS", "GRU_INITS", "INFERENCE", "STREAM_INPUTS", "DistributionEncoder", "HTDOutput",
           "HierarchicalTrajectoryDecoder", "MLPTrajectoryDecoder", "TrajectoryStream", "waypoint_mlp"]
