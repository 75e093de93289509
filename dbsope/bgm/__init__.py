"""The basal-ganglia network of So, Kent & Grill (2012) with DBS (paper Appendix B; spec docs/bgm.md).

``BrainBatch`` advances B independent brains in lockstep, one window at a time, on the compiled kernel
(``impl="kernel"``, the default) or the plain-numpy oracle (``impl="reference"``).
"""

from dbsope.bgm.batch import BrainBatch, Recording, SimulationError
from dbsope.bgm.params import CONDITIONS, DT_MS, N_CELLS, NUCLEI

__all__ = ["BrainBatch", "Recording", "SimulationError", "CONDITIONS", "DT_MS", "N_CELLS", "NUCLEI"]
