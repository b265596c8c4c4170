"""Evidential segmenters, α-Nets, discounting, losses, calibration and training."""
