"""The Tactical Reasoning Integrator (the paper's section 3.4).

The stored 12-slot ``command_onehot`` (layout: :data:`schemas.commands.ONEHOT_SLOTS`, four categories of
three options) goes through one learnable embedding matrix per category, ``e_k = E_k(c_k)``, and the four
embeddings are fused by control level:

- ``g_reactive = e_dir (+) e_emerg`` (the coarse layer of the HTD reads it),
- ``g_regulatory = e_lane (+) e_speed`` (the fine layer reads it),

each of ``command_dim = 16`` dimensions as in the paper. ``(+)`` (the paper's ``\\oplus``) is read as
concatenation: the paper writes ``g in R^16`` and says, for its Setting 2, that it "concatenates the embedded
command features"; each ``e_k`` is then ``command_dim / 2 = 8``-d. ``fusion="sum"`` is the other reading
(each ``e_k`` 16-d, added).

The embedding is the one-hot times the matrix, which is the row lookup for a valid one-hot and a zero vector
for the all-zero one-hot of a frame without a command.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from planner.errors import PlannerError
from schemas.commands import CATEGORIES, ONEHOT_SIZE, ONEHOT_SLOTS

#: (reactive, regulatory): which categories feed which control level.
LEVELS: dict[str, tuple[str, str]] = {"reactive": ("direction", "emergency"), "regulatory": ("lane", "speed")}
FUSIONS = ("concat", "sum")


def _category_slices() -> dict[str, slice]:
    out = {}
    for cat in CATEGORIES:
        idx = [i for i, (c, _) in enumerate(ONEHOT_SLOTS) if c == cat]
        out[cat] = slice(idx[0], idx[-1] + 1)
    return out


class TacticalReasoningIntegrator(nn.Module):
    """TRI: ``(..., 12)`` one-hot -> ``(g_reactive, g_regulatory)``, each ``(..., command_dim)``.

    Args:
        command_dim: width of each of ``g_reactive`` and ``g_regulatory`` (the paper: 16).
        fusion: ``"concat"`` (default; each category embedding ``command_dim / 2``) or ``"sum"``.
    """

    def __init__(self, command_dim: int = 16, fusion: str = "concat"):
        super().__init__()
        if fusion not in FUSIONS:
            raise PlannerError(f"command fusion must be one of {FUSIONS}, got {fusion!r}")
        if fusion == "concat" and command_dim % 2:
            raise PlannerError(f"command_dim must be even to concatenate two embeddings, got {command_dim}")
        self.command_dim, self.fusion = command_dim, fusion
        width = command_dim // 2 if fusion == "concat" else command_dim
        self.slices = _category_slices()
        # nn.Embedding's initialisation (N(0, 1)), as the rows of a lookup table
        self.embeddings = nn.ParameterDict({
            cat: nn.Parameter(torch.randn(s.stop - s.start, width)) for cat, s in self.slices.items()
        })

    def embed(self, command_onehot: Tensor) -> dict[str, Tensor]:
        """The per-category embeddings ``e_k``: ``{category: (..., width)}``."""
        if command_onehot.shape[-1] != ONEHOT_SIZE:
            raise PlannerError(f"the command one-hot must be (..., {ONEHOT_SIZE}) in the layout of "
                               f"schemas.commands.ONEHOT_SLOTS, got {tuple(command_onehot.shape)}")
        dtype = self.embeddings[CATEGORIES[0]].dtype
        onehot = command_onehot.to(dtype)
        return {cat: onehot[..., s] @ self.embeddings[cat] for cat, s in self.slices.items()}

    def forward(self, command_onehot: Tensor) -> tuple[Tensor, Tensor]:
        e = self.embed(command_onehot)
        fuse = (lambda a, b: torch.cat([a, b], dim=-1)) if self.fusion == "concat" else torch.add
        return tuple(fuse(e[a], e[b]) for a, b in LEVELS.values())  # type: ignore[return-value]


__all__ = ["FUSIONS", "LEVELS", "TacticalReasoningIntegrator"]
