"""Per-sample stages: numba kernels plus stage objects that own their state.

Each stage validates and allocates once, then ``process(x, out)`` runs one kernel call
per block; the block result equals sample-by-sample processing.
"""

from .pi import PIStage

__all__ = ["PIStage"]
from .limiter import LimiterStage  # noqa: E402

__all__ += ["LimiterStage"]
from .shaper import ShaperStage  # noqa: E402

__all__ += ["ShaperStage"]
