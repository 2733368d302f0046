"""``ReALADHead``: the SRI, the TRI and the HTD assembled, with the losses ReAL-AD adds to a host planner.

Two ways to call it:

- as one module, ``head(ego, strategy_emb, command_onehot, gt_traj)``: the ego query gets ``F_strategy`` and,
  with no scene interaction in between, is itself the ego feature ``f_ego`` the decoder reads
  (``query_dim == ego_dim``); what a small planner or a benchmark uses;
- inside a host planner (VAD), in two steps around the host's own attention layers:
  ``ego_query, f_strategy = head.inject(ego_query, strategy_emb)`` before the ego query meets the scene, and
  ``out = head.decode(ego_feat, command_onehot, gt_traj, f_strategy=f_strategy)`` in place of the host's
  trajectory decoder (VAD: ``ego_fut_decoder``).

``out.fine`` is the planned trajectory, ``out.coarse`` the coarse one (``None`` without the HTD), both
per-step offsets ``(B, T, 2)`` (``(B, M, T, 2)`` with ``num_modes = M > 1``); with a ground truth,
``out.losses`` holds the weighted losses (``loss_plan``, ``loss_sim``, ``loss_gt_recon``, ``loss_coarse``,
``loss_hier_kl``, those the modules switched on use and whose weight is not 0) and ``out.loss`` their sum.

Choices the paper leaves open (each an attribute of :class:`ReALADConfig`; the modules' docstrings give the
rest: ``planner.sri``, ``planner.tri``, ``planner.htd``):

- ``Dec(F_gt)`` of ``L_gt_recon`` is the active decoder (the HTD, or the MLP of the HTD ablation) run on
  ``F_gt`` in place of ``f_ego``, with the sample's commands and the current distributions (no ground truth,
  so as at inference: the means by default); a linear map takes ``F_gt`` from ``query_dim`` to ``ego_dim``
  where the two differ;
- ``loss_plan`` (L1 of the fine trajectory, VAD's planning regression) stands in for the host's
  ``L_baseline`` when the head is the whole planner; a host that supervises ``out.fine`` with its own loss
  sets ``lambda_plan=0``; ``L_coarse`` uses the same L1 (the "baseline objective");
- ablations (the paper's Table 3): ``use_sri=False`` drops the adapter, the GT encoder, ``L_sim`` and
  ``L_gt_recon``; ``use_tri=False`` conditions the decoder on ``f_ego`` alone; ``use_htd=False`` puts VAD's
  MLP decoder on ``[f_ego; g_reactive; g_regulatory]`` (the paper's Setting 2 concatenates the command
  features with the ego features), or on ``f_ego`` alone without the TRI. Inputs of a module switched off
  are accepted and ignored, so every row of the table is called the same way;
- frames without an annotation (``present`` False): their ``F_strategy`` and command features are zero and
  they are left out of ``L_sim``.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import torch
from torch import Tensor, nn

from planner.errors import PlannerError
from planner.htd import (
    COARSE_POSTERIORS,
    GRU_INITS,
    INFERENCE,
    STREAM_INPUTS,
    HierarchicalTrajectoryDecoder,
    HTDOutput,
    MLPTrajectoryDecoder,
)
from planner.losses import (
    COARSE_STEPS,
    coarse_trajectory_gt,
    displacement_loss,
    hier_kl,
    similarity_loss,
    trajectory_l1,
)
from planner.sri import StrategicReasoningInjector
from planner.tri import FUSIONS, TacticalReasoningIntegrator


@dataclass(frozen=True)
class ReALADConfig:
    """Every size, switch and weight of :class:`ReALADHead`; defaults follow the paper, else GenAD, else VAD.

    Attributes:
        query_dim: width of the host's ego query (VAD: ``embed_dims`` = 256); ``F_strategy`` and ``F_gt`` have it.
        ego_dim: width of the ego feature the decoder reads; ``None``: ``query_dim``.
        text_dim: width of the stored strategy embedding (384: all-MiniLM-L6-v2, the store's default).
        horizon: ``T``, future steps (6: 3 s at 2 Hz; the Bezier coarse ground truth needs 6).
        num_modes: trajectories per sample; with more than 1 the losses need ``mode_mask`` (VAD's
            ``ego_fut_cmd``, one-hot over its 3 navigation commands) and train the masked mode only.
        use_sri, use_tri, use_htd: the three modules, for the paper's ablation.
        adapter_hidden: hidden width of the strategy adapter MLP; ``None``: ``query_dim``.
        gt_encoder_layers: ``L``, subgraph layers of the GT trajectory encoder (GenAD: 3).
        command_dim: width of ``g_reactive`` and of ``g_regulatory`` (the paper: 16).
        command_fusion: ``"concat"`` (the paper's ``(+)`` read as concatenation) or ``"sum"``.
        latent_dim: ``L`` of each latent code (GenAD: 32).
        min_log_sigma, max_log_sigma: the clamp of ``log sigma`` (GenAD: -5, 5).
        gru_layers: GRU layers of each stream (GenAD: 4).
        gru_hidden: GRU width; ``None``: ``ego_dim / gru_layers``, so that ``f_ego`` splits into the initial state.
        gru_init: ``"split"`` (``f_ego`` cut into one initial state per layer, GenAD) or ``"linear"``.
        share_streams: one GRU + MLP for both streams instead of one each.
        coarse_posterior: what the coarse future distribution reads with the layer's inputs: ``"coarse_gt"``
            (the Bezier coarse ground truth) or ``"gt"``.
        inference: the latent outside training: ``"mean"`` of the current distribution, or ``"sample"`` (GenAD).
        stream_inputs: what the HTD's GRU streams read: ``"latent"`` (GenAD, the paper) or
            ``"latent+commands"`` (their layer's command feature too, so the TRI reaches the trajectory
            directly: docs/planner.md).
        mlp_hidden, mlp_layers: the MLP decoder of ``use_htd=False`` (VAD: the input's width, 2 layers).
        lambda_plan: weight of ``loss_plan``, the L1 of the fine trajectory (0 when the host has its own).
        lambda_sim, lambda_gt_recon, lambda_coarse, lambda_kl: the paper's ``lambda_0..lambda_3``
            (1.0, 0.5, 0.5, 1.0).
        beta_c, beta_f: the coarse and fine weights inside ``L_hier_kl`` (0.5, 1.0).
    """

    query_dim: int = 256
    ego_dim: int | None = None
    text_dim: int = 384
    horizon: int = COARSE_STEPS
    num_modes: int = 1
    use_sri: bool = True
    use_tri: bool = True
    use_htd: bool = True
    adapter_hidden: int | None = None
    gt_encoder_layers: int = 3
    command_dim: int = 16
    command_fusion: str = "concat"
    latent_dim: int = 32
    min_log_sigma: float = -5.0
    max_log_sigma: float = 5.0
    gru_layers: int = 4
    gru_hidden: int | None = None
    gru_init: str = "split"
    share_streams: bool = False
    coarse_posterior: str = "coarse_gt"
    inference: str = "mean"
    stream_inputs: str = "latent"
    mlp_hidden: int | None = None
    mlp_layers: int = 2
    lambda_plan: float = 1.0
    lambda_sim: float = 1.0
    lambda_gt_recon: float = 0.5
    lambda_coarse: float = 0.5
    lambda_kl: float = 1.0
    beta_c: float = 0.5
    beta_f: float = 1.0

    def __post_init__(self) -> None:
        positive = ["query_dim", "text_dim", "horizon", "num_modes", "gt_encoder_layers", "command_dim",
                    "latent_dim", "gru_layers"]
        optional = ["ego_dim", "adapter_hidden", "gru_hidden", "mlp_hidden"]
        for name in positive + optional:
            value = getattr(self, name)
            if (value is not None or name in positive) and not (isinstance(value, int) and value > 0):
                raise PlannerError(f"ReALADConfig.{name} must be a positive integer, got {value!r}")
        if not (isinstance(self.mlp_layers, int) and self.mlp_layers >= 0):
            raise PlannerError(f"ReALADConfig.mlp_layers must be an integer >= 0, got {self.mlp_layers!r}")
        for name, allowed in (("command_fusion", FUSIONS), ("gru_init", GRU_INITS),
                              ("coarse_posterior", COARSE_POSTERIORS), ("inference", INFERENCE),
                              ("stream_inputs", STREAM_INPUTS)):
            if getattr(self, name) not in allowed:
                raise PlannerError(f"ReALADConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name in ("lambda_plan", "lambda_sim", "lambda_gt_recon", "lambda_coarse", "lambda_kl", "beta_c", "beta_f"):
            if getattr(self, name) < 0:
                raise PlannerError(f"ReALADConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.use_htd and self.horizon != COARSE_STEPS:
            raise PlannerError(f"the HTD's Bezier coarse ground truth is defined for {COARSE_STEPS} steps, got "
                               f"horizon={self.horizon}")
        if self.use_sri and self.query_dim % 2:
            raise PlannerError(f"ReALADConfig.query_dim must be even for the GT trajectory encoder, "
                               f"got {self.query_dim}")

    @property
    def ego_width(self) -> int:
        """``ego_dim``, or ``query_dim`` where it is ``None``."""
        return self.query_dim if self.ego_dim is None else self.ego_dim


@dataclass
class PlannerOutput:
    """What :class:`ReALADHead` returns.

    Attributes:
        fine: the planned trajectory, per-step offsets ``(B, T, 2)`` (``(B, M, T, 2)`` with ``num_modes > 1``).
        coarse: the coarse trajectory, same shape; ``None`` without the HTD.
        losses: weighted losses by name (empty without a ground truth).
        ego_query: the ego query after ``Q_ego + F_strategy`` (``forward`` only).
        f_strategy: ``F_strategy`` ``(B, query_dim)``; ``None`` without the SRI.
        htd: the HTD's distributions and latent codes; ``None`` without the HTD.
    """

    fine: Tensor
    coarse: Tensor | None = None
    losses: dict[str, Tensor] = field(default_factory=dict)
    ego_query: Tensor | None = None
    f_strategy: Tensor | None = None
    htd: HTDOutput | None = None

    @property
    def loss(self) -> Tensor:
        """The sum of :attr:`losses`."""
        if not self.losses:
            raise PlannerError("no losses: pass the ground-truth future (gt_traj) to get them")
        return torch.stack(list(self.losses.values())).sum()


class ReALADHead(nn.Module):
    """ReAL-AD's planner additions as one module (see the module docstring).

    ``ReALADHead()`` has the defaults of :class:`ReALADConfig`; ``ReALADHead(config, **changes)`` or
    ``ReALADHead(**changes)`` changes fields (``ReALADHead(query_dim=64, use_htd=False)``).
    """

    def __init__(self, config: ReALADConfig | None = None, **changes):
        super().__init__()
        unknown = sorted(set(changes) - {f.name for f in fields(ReALADConfig)})
        if unknown:
            raise PlannerError(f"ReALADHead got unknown settings {unknown}; see planner.ReALADConfig")
        cfg = replace(config or ReALADConfig(), **changes)
        self.config = cfg
        ego_dim, cond = cfg.ego_width, (cfg.command_dim if cfg.use_tri else 0)
        self.sri = (StrategicReasoningInjector(cfg.text_dim, cfg.query_dim, cfg.adapter_hidden, cfg.gt_encoder_layers)
                    if cfg.use_sri else None)
        self.tri = TacticalReasoningIntegrator(cfg.command_dim, cfg.command_fusion) if cfg.use_tri else None
        if cfg.use_htd:
            self.decoder: nn.Module = HierarchicalTrajectoryDecoder(
                ego_dim, cond, cfg.horizon, cfg.num_modes, cfg.latent_dim, cfg.min_log_sigma, cfg.max_log_sigma,
                cfg.gru_layers, cfg.gru_hidden, cfg.gru_init, cfg.share_streams, cfg.coarse_posterior, cfg.inference,
                cfg.stream_inputs)
        else:
            self.decoder = MLPTrajectoryDecoder(ego_dim + 2 * cond, cfg.horizon, cfg.num_modes, cfg.mlp_hidden,
                                                cfg.mlp_layers)
        self.gt_to_ego = nn.Linear(cfg.query_dim, ego_dim) if cfg.use_sri and cfg.query_dim != ego_dim else None

    # -- the two steps a host planner calls ---------------------------------------------------------------
    def inject(self, ego_query: Tensor, strategy_emb: Tensor | None = None,
               present: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """SRI: ``(Q_ego + F_strategy, F_strategy)``; without the SRI, ``(ego_query, None)``.

        ``ego_query``: ``(B, query_dim)`` or ``(B, ..., query_dim)``; ``strategy_emb``: ``(B, text_dim)``, the
        stored ``strategy_embedding``; ``present``: ``(B,)`` flags (False: no annotation, nothing injected).
        """
        if self.sri is None:
            return ego_query, None
        if strategy_emb is None:
            raise PlannerError("the SRI needs the strategy embedding (strategy_emb); use_sri=False drops it")
        return self.sri(ego_query, strategy_emb, present)

    def decode(self, ego_feat: Tensor, command_onehot: Tensor | None = None, gt_traj: Tensor | None = None, *,
               f_strategy: Tensor | None = None, gt_mask: Tensor | None = None, mode_mask: Tensor | None = None,
               present: Tensor | None = None) -> PlannerOutput:
        """TRI + decoder (+ the losses, given ``gt_traj``), in place of the host's trajectory decoder.

        Args:
            ego_feat: ``(B, ego_dim)`` or ``(B, 1, ego_dim)``, the ego feature after the host's interactions.
            command_onehot: ``(B, 12)``, the stored ``command_onehot`` (any integer or float dtype).
            gt_traj: ``(B, T, 2)`` ground-truth future, per-step offsets (VAD's ``ego_fut_trajs``).
            f_strategy: what :meth:`inject` returned; needed for ``L_sim`` when a ground truth is given.
            gt_mask: ``(B, T)`` valid steps (VAD's ``ego_fut_masks``).
            mode_mask: ``(B, M)`` the mode each sample trains (VAD's ``ego_fut_cmd``); needed when ``M > 1``.
            present: ``(B,)`` annotation flags (the transform's present flag).
        """
        cfg = self.config
        f_ego = self._ego_vector(ego_feat)
        b = f_ego.shape[0]
        commands = self._commands(command_onehot, present, b)
        gt = None if gt_traj is None else self._check_gt(gt_traj, b).to(f_ego.dtype)
        coarse_gt = coarse_trajectory_gt(gt) if gt is not None and cfg.use_htd else None
        fine, coarse, htd = self._run_decoder(f_ego, commands, gt, coarse_gt)
        out = PlannerOutput(fine=self._modes_out(fine), coarse=None if coarse is None else self._modes_out(coarse),
                            f_strategy=f_strategy, htd=htd)
        if gt is None:
            return out
        weight = self._loss_weight(gt_mask, mode_mask, b, f_ego.dtype)
        expand = (b, cfg.num_modes, cfg.horizon, 2)
        gt_modes = gt[:, None].expand(expand)
        if cfg.lambda_plan:
            out.losses["loss_plan"] = cfg.lambda_plan * trajectory_l1(fine, gt_modes, weight)
        if self.sri is not None:
            if f_strategy is None:
                raise PlannerError("with the SRI and a ground truth, decode needs f_strategy (what inject returned) "
                                   "for L_sim")
            f_gt = self.sri.encode_gt(gt)
            if cfg.lambda_sim:
                sim_weight = None if present is None else present.reshape(b).to(f_ego.dtype)
                out.losses["loss_sim"] = cfg.lambda_sim * similarity_loss(f_strategy, f_gt, sim_weight)
            if cfg.lambda_gt_recon:
                f_rec = f_gt if self.gt_to_ego is None else self.gt_to_ego(f_gt)
                recon, _, _ = self._run_decoder(f_rec, commands, None, None)
                out.losses["loss_gt_recon"] = cfg.lambda_gt_recon * displacement_loss(recon, gt_modes, weight)
        if htd is not None:
            if cfg.lambda_coarse:
                out.losses["loss_coarse"] = cfg.lambda_coarse * trajectory_l1(
                    coarse, coarse_gt[:, None].expand(expand), weight)
            if cfg.lambda_kl:
                cur, fut = htd.current, htd.future
                out.losses["loss_hier_kl"] = cfg.lambda_kl * hier_kl(
                    (cur["coarse"][0], cur["fine"][0]), (cur["coarse"][1], cur["fine"][1]),
                    (fut["coarse"][0], fut["fine"][0]), (fut["coarse"][1], fut["fine"][1]),
                    beta_c=cfg.beta_c, beta_f=cfg.beta_f)
        return out

    # -- the whole head as one module ------------------------------------------------------------------------
    def forward(self, ego: Tensor, strategy_emb: Tensor | None = None, command_onehot: Tensor | None = None,
                gt_traj: Tensor | None = None, *, gt_mask: Tensor | None = None, mode_mask: Tensor | None = None,
                present: Tensor | None = None) -> PlannerOutput:
        """:meth:`inject`, then :meth:`decode` on the injected query; ``ego``: ``(B[, 1], query_dim)``.

        Needs ``ego_dim == query_dim`` (nothing maps one to the other between the two steps).
        """
        if self.config.ego_width != self.config.query_dim:
            raise PlannerError(f"forward reads the injected query as f_ego, so ego_dim ({self.config.ego_width}) "
                               f"must equal query_dim ({self.config.query_dim}); call inject and decode around "
                               "your own layers instead")
        ego_query, f_strategy = self.inject(ego, strategy_emb, present)
        out = self.decode(ego_query, command_onehot, gt_traj, f_strategy=f_strategy, gt_mask=gt_mask,
                          mode_mask=mode_mask, present=present)
        out.ego_query = ego_query
        return out

    # -- helpers ---------------------------------------------------------------------------------------------
    def _ego_vector(self, ego_feat: Tensor) -> Tensor:
        width = self.config.ego_width
        if ego_feat.dim() == 3 and ego_feat.shape[1] == 1:
            ego_feat = ego_feat[:, 0]
        if ego_feat.dim() != 2 or ego_feat.shape[-1] != width:
            raise PlannerError(f"the ego feature must be (B, {width}) or (B, 1, {width}), got {tuple(ego_feat.shape)}")
        return ego_feat

    def _commands(self, command_onehot: Tensor | None, present: Tensor | None, b: int) -> tuple[Tensor, Tensor] | None:
        if self.tri is None:
            return None
        if command_onehot is None:
            raise PlannerError("the TRI needs the command one-hot (command_onehot); use_tri=False drops it")
        if command_onehot.dim() != 2 or command_onehot.shape[0] != b:
            raise PlannerError(f"the command one-hot must be ({b}, 12), got {tuple(command_onehot.shape)}")
        g_reactive, g_regulatory = self.tri(command_onehot)
        if present is not None:
            keep = present.reshape(b, 1).to(g_reactive.dtype)
            g_reactive, g_regulatory = g_reactive * keep, g_regulatory * keep
        return g_reactive, g_regulatory

    def _run_decoder(self, f_ego: Tensor, commands: tuple[Tensor, Tensor] | None, gt: Tensor | None,
                     coarse_gt: Tensor | None) -> tuple[Tensor, Tensor | None, HTDOutput | None]:
        if isinstance(self.decoder, HierarchicalTrajectoryDecoder):
            g_reactive, g_regulatory = commands if commands is not None else (None, None)
            res = self.decoder(f_ego, g_reactive, g_regulatory, gt=gt, gt_coarse=coarse_gt)
            return res.fine, res.coarse, res
        x = f_ego if commands is None else torch.cat([f_ego, *commands], dim=-1)
        return self.decoder(x), None, None

    def _check_gt(self, gt: Tensor, b: int) -> Tensor:
        want = (b, self.config.horizon, 2)
        if tuple(gt.shape) != want:
            raise PlannerError(f"the ground-truth future must be {want} (per-step offsets), got {tuple(gt.shape)}")
        return gt

    def _loss_weight(self, gt_mask: Tensor | None, mode_mask: Tensor | None, b: int,
                     dtype: torch.dtype) -> Tensor | None:
        cfg = self.config
        if cfg.num_modes > 1 and mode_mask is None:
            raise PlannerError(f"with num_modes={cfg.num_modes} the losses need mode_mask ({b}, {cfg.num_modes}): "
                               "the mode each sample trains (VAD: ego_fut_cmd)")
        weight = None
        if gt_mask is not None:
            if tuple(gt_mask.shape) != (b, cfg.horizon):
                raise PlannerError(f"gt_mask must be ({b}, {cfg.horizon}), got {tuple(gt_mask.shape)}")
            weight = gt_mask.to(dtype)[:, None, :]
        if mode_mask is not None:
            if tuple(mode_mask.shape) != (b, cfg.num_modes):
                raise PlannerError(f"mode_mask must be ({b}, {cfg.num_modes}), got {tuple(mode_mask.shape)}")
            modes = mode_mask.to(dtype)[:, :, None]
            weight = modes if weight is None else weight * modes
        return weight

    def _modes_out(self, traj: Tensor) -> Tensor:
        return traj[:, 0] if self.config.num_modes == 1 else traj


__all__ = ["PlannerOutput", "ReALADConfig", "ReALADHead"]
