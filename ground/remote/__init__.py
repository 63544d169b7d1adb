"""The remote side: the Zenoh reading source, the router and the launcher of local processes."""
