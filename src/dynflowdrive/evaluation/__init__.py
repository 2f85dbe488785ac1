"""Scoring a planner: open- and closed-loop evaluation of a split (``evaluate``, ``distributed``), the
world model's mechanism metrics (``world_health``, ``flow_world``) and the NavSim agent (``navsim_agent``)."""
