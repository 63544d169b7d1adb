"""The userspace link emulator: network namespaces, a frame forwarder with delay, jitter, loss,
rate and outages, probes and its CLI.
"""
