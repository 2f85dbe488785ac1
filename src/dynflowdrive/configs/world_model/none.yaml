# No world model: the vanilla planner.
kind: none
