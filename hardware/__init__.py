"""LCM bridges, camera capture, the force-sensor publisher and the LCM hardware emulator."""
