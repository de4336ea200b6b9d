"""znsac: a reproducibility study of Z-score Normalized SAC plus Behavioural Cloning (ZNSAC-BC)."""

__version__ = "0.1.0"
