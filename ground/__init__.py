"""The thinking side: hypotheses (models), inference (nested sampling), inquiry, mission control."""

__version__ = "0.1.0"
