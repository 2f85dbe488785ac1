"""The planner (docs/design.md sections 3.1-3.2): backbone, positional embeddings, scene encoder, trajectory decoder.

Entry points: :func:`dynflowdrive.model.planner.build_planner`,
and :mod:`dynflowdrive.model.anchors` for the k-means anchor file.
"""

from dynflowdrive.model.planner import Planner, PlannerOutput, build_planner

__all__ = ["Planner", "PlannerOutput", "build_planner"]
