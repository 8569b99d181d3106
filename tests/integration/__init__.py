"""Integration tests: daemon, virtual plant and CAN over real SocketCAN (`vcan`-marked)."""
