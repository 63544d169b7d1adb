"""Messages and Zenoh key expressions shared by edge and ground.

This package imports neither ``edge`` nor ``ground``: both sides depend on it.
"""
