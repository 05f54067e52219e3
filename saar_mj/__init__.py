"""saar-mj: safety-aware and attack-resilient (SAAR) containment control on MuJoCo bodies."""

__version__ = "0.1.0"
