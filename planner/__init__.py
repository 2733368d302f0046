"""ReAL-AD's planner half: the SRI, TRI and HTD as torch modules, their losses, and the head assembling them.

``planner.ReALADHead`` is the public entry point (``planner.ReALADConfig`` its settings); the modules are in
``planner.sri``, ``planner.tri`` and ``planner.htd``, the losses in ``planner.losses``. See docs/planner.md.
``planner.transforms.LoadRealADAnnotations`` is the mmdet3d pipeline step that adds a frame's stored annotations to
VAD's and Bench2DriveZoo's ``results`` dicts (imported on its own, e.g. by a config's ``custom_imports``).
Imports torch and the lower layers (``schemas``, ``store``), never ``annotate``.
"""
from planner.errors import PlannerError
from planner.head import PlannerOutput, ReALADConfig, ReALADHead
from planner.htd import DistributionEncoder, HierarchicalTrajectoryDecoder, MLPTrajectoryDecoder
from planner.sri import GTTrajectoryEncoder, StrategicReasoningInjector, StrategyAdapter
from planner.tri import TacticalReasoningIntegrator

__all__ = ["DistributionEncoder", "GTTrajectoryEncoder", "HierarchicalTrajectoryDecoder", "MLPTrajectoryDecoder",
           "PlannerError", "PlannerOutput", "ReALADConfig", "ReALADHead", "StrategicReasoningInjector",
           "StrategyAdapter", "TacticalReasoningIntegrator"]
