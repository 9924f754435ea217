"""Per-sample stages: numba kernels plus stage objects that own their state.

Each stage validates and allocates once, then ``process(x, out)`` runs one kernel call
per block; the block result equals sample-by-sample processing.
"""

from piezo_hil.stages.pi import PIStage

__all__ = ["PIStage"]
from piezo_hil.stages.limiter import LimiterStage  # noqa: E402

__all__ += ["LimiterStage"]
from piezo_hil.stages.shaper import ShaperStage  # noqa: E402

__all__ += ["ShaperStage"]
