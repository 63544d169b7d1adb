"""The simulated world: scene and sensor, robotic arm, and network link emulation."""
