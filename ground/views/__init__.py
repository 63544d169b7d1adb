"""Views of a mission: Foxglove channels, the live server, matplotlib figures, reports, terminal
output and the outputs (log, live view, summary, figures) a mission writes."""
