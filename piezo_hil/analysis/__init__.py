"""Offline analysis of step responses and runs; step metrics re-exported from ``metrics``."""

from piezo_hil.analysis.metrics import StepMetrics, step_metrics

__all__ = ["StepMetrics", "step_metrics"]
