"""Applications built on the service and the analysis: the paper demo, calibration and the identification it runs."""
