"""fitting: recover material coefficients (Ci, Cs, Es) from images with optimistix."""

__version__ = "0.1.0"
