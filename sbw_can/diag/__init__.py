"""The monitor side: the frame-driven engine around the core, its sampling of the inputs,
the daemon, candump replay and the supervisor. Imports `bus` and `firmware_model`, never `sim`."""
