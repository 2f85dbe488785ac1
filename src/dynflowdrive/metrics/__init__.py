"""Planning metrics (docs/metrics.md): open-loop L2 and collision rate."""

from dynflowdrive.metrics.open_loop import PROTOCOLS, OpenLoopAccumulator, format_metrics_table, planning_metrics

__all__ = ["PROTOCOLS", "OpenLoopAccumulator", "format_metrics_table", "planning_metrics"]
