"""A LEGO MINDSTORMS NXT brick emulator that unmodified ``nxt-python`` talks to.

* :mod:`sim.nxt.firmware` -- the brick: direct and system telegrams in, replies out, with the
  status bytes of the LEGO firmware; its output module (motor run states, tacho limits,
  counters) and input module (sensor types and modes, raw / normalized / scaled values);
* :mod:`sim.nxt.world` -- what the brick is wired to: three geared motors of the arm (power-
  dependent speed, load, braking and coasting), the light sensor over the simulated scene at the
  point the arm's forward kinematics puts it, and the battery;
* :mod:`sim.nxt.server` -- the TCP server speaking what ``nxt-server`` relays (nxt-python's
  ``socket`` backend), plus a line-based control port for fault injection;
* ``python -m sim.nxt`` -- the emulator process.
"""
