"""MCAP mission logs: writer, reader, recovery and replay."""
