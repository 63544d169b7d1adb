"""The science: hypotheses (shape models), nested sampling, the oracle, entropy and the design of
the next reading.
"""
