"""dbsope: reproducible companion to Gao et al., "Offline Policy Evaluation for Learning-based Deep Brain
Stimulation Controllers" (ICCPS 2022)."""

__version__ = "0.1.0"
