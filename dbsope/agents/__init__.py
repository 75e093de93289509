"""Controllers and open-loop policies, all speaking the ``dbsope.policy`` protocol."""

from dbsope.agents.open_loop import FixedPattern, NoStimulation, PeriodicFrequency, evenly_spaced_pattern

__all__ = ["FixedPattern", "NoStimulation", "PeriodicFrequency", "evenly_spaced_pattern"]
