"""Views of a mission: Foxglove channels, the live server, matplotlib figures and reports."""
