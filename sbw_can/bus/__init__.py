"""What both sides of the bus share: the DBC contract, its compiled layouts and E2E codec,
frame blocks and their sources and sinks (SocketCAN, python-can, candump logs)."""
