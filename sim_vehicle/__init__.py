"""Simulated VTOL vehicle speaking MAVLink 2 over UDP (stand-in for real hardware)."""
