"""Closed-loop driving in the built-in world: the planner drives, the traffic reacts (issue 17)."""
