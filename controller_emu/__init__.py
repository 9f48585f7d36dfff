"""Ethernet-style robot-controller emulator (UDP) and the independent cell monitor."""
