"""napas_gpt: learned disturbance feedforward for magnetically levitated planar motors.

Data flows one way: twin (or the real machine) -> files -> gp -> export -> sim -> gap.
All interfaces use SI units (m, rad, N, s) and float64 for GP algebra.
"""

from napas_gpt.errors import NapasError

__version__ = "0.1.0"

__all__ = ["NapasError", "__version__"]
