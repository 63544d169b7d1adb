"""The remote side: the Zenoh reading source, the ground process, the router and the launcher of
local processes."""
