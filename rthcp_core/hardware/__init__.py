"""The robot's side: the serial protocol, the bridge's backends and the firmware emulator."""
