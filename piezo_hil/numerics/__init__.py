"""Models and numerics: numpy and scipy only (the PI model, second-order dynamics, shaper design)."""
