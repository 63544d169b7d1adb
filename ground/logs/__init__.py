"""MCAP mission logs: writer, reader, recovery, replay and what a log holds (info)."""
