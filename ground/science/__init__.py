"""The science: hypotheses (shape models), nested sampling and its bounds, the oracle, entropy
and the design of the next reading.
"""
