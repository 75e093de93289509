"""The hand-vectorised C loop that the simulator kernel's speed is measured against (issue 21, item 1)."""
